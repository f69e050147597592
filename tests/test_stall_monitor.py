"""The stall monitor beside ``darc bench loop`` (services/bench/stalls.py): its counts in closed
form, and a stall it is given (the process stopped by SIGSTOP) found at its length."""

import os
import signal
import time

import numpy as np
import pytest

from services.bench.stalls import stall_monitor, summarise


def test_summarise_counts_against_the_period():
    late = np.array([0.0012, 0.006, 0.011, 0.05, 0.0004])
    s = summarise(late, wakeups=1000, seconds=1.0, period_s=0.01)
    assert (s["late_1ms"], s["late_half_period"], s["late_period"]) == (4, 3, 2)
    assert s["max_ms"] == pytest.approx(50.0)
    assert s["stalled_ms"] == pytest.approx(68.6)
    assert summarise(np.zeros(0), 10, 0.01, 0.01)["max_ms"] == 0.0


def test_a_stopped_monitor_reports_the_stall_at_its_length():
    with stall_monitor(60) as mon:
        assert mon.policy.startswith(("fifo", "normal"))
        os.kill(mon.proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        time.sleep(0.25)  # the stall given to the monitor (not a wait for an event)
        os.kill(mon.proc.pid, signal.SIGCONT)
        stopped = time.monotonic() - t0
    r = mon.report
    assert r["late"] >= 1 and r["wakeups"] > 0
    longest = max(e[1] for e in r["events"])
    # it cannot have woken before SIGCONT, and its tick came at most one interval after SIGSTOP
    assert longest >= stopped - 0.002 - r["interval_s"], (longest, stopped)
    assert longest <= r["seconds"]


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="expected max_seconds"):
        with stall_monitor(0):
            pass


def test_in_windows_finds_the_longest_stall_overlapping_each_step():
    from services.bench.stalls import in_windows

    events = np.array([[1.000, 0.004], [1.0305, 0.012], [2.0, 0.002]])  # [tick, s late]
    published = np.array([0.990, 1.020, 1.045, 1.5, 1.999])  # period 10 ms
    got = in_windows(published, events, 0.01)
    # 0.990: [0.990, 1.000) ends as the first stall starts -> none; 1.020: the second starts at
    # 1.0305 > 1.030 -> none; 1.045: inside the second (1.0305..1.0425)? no, it ended -> none
    np.testing.assert_allclose(got, [0.0, 0.0, 0.0, 0.0, 0.002])
    got = in_windows(np.array([0.995, 1.025, 1.035]), events, 0.01)
    np.testing.assert_allclose(got, [0.004, 0.012, 0.012])
    assert in_windows(np.array([1.0]), np.zeros((0, 2)), 0.01).tolist() == [0.0]


def test_missed_steps_carry_their_latency_and_the_planner_timings_of_their_command():
    from services.launcher import _missed_at

    late = np.array([[4, 10.0, -1.0], [7, 10.3, 6.25]])
    got = _missed_at(late, {7: {"total": 0.9, "evaluate": 0.4}, 8: {"total": 0.5}})
    assert got == [{"step": 4, "published_s": 10.0, "latency_ms": None, "planner_ms": None},
                   {"step": 7, "published_s": 10.3, "latency_ms": 6.25, "planner_ms": {"total": 0.9, "evaluate": 0.4}}]
    assert _missed_at(None, {}) == []
