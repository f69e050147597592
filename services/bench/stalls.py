"""A stall monitor beside a benchmark: how late this machine wakes a thread that does nothing
else (``darc bench loop``'s ``stalls``), the floor under any control loop run on it.

A child process, at SCHED_FIFO above the control path when the OS permits (else the normal
policy, said in ``policy``), sleeps to absolute ticks ``interval_s`` apart, like ``cyclictest``,
and records every wake-up that comes ``threshold_s`` or more after its tick. A wake-up that late
on a thread that neither computes nor waits for anything but the clock is the machine's stall
(another task at a higher priority, the kernel, or the hypervisor not running this VM), not the
benchmark's: a control step that falls inside one misses its deadline whatever the software does.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

MONITOR_PRIORITY = 50
"""SCHED_FIFO priority of the monitor: above the realtime services' (10, docs/REALTIME.md)."""

INTERVAL_S = 0.001
THRESHOLD_S = 0.001
MAX_EVENTS = 5000
"""Late wake-ups kept (the count goes on past it)."""

_MONITOR = """
import json, os, signal, sys, time
interval, threshold, deadline, prio, cap = (float(sys.argv[1]), float(sys.argv[2]), time.monotonic() + float(sys.argv[3]),
                                            int(sys.argv[4]), int(sys.argv[5]))
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    policy = f"fifo {prio}"
except (AttributeError, OSError) as exc:
    policy = f"normal (SCHED_FIFO {prio} refused: {exc})"
stop, parent = [], os.getppid()
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
events, wakeups, late_count, tick = [], 0, 0, time.monotonic()
start = tick
print(json.dumps({"ready": True, "policy": policy}), flush=True)
while not stop and tick < deadline and os.getppid() == parent:
    tick += interval
    now = time.monotonic()
    if tick > now:
        time.sleep(tick - now)
    woke = time.monotonic()
    wakeups += 1
    if woke - tick >= threshold:
        late_count += 1
        if len(events) < cap:
            events.append((tick, woke - tick))
        tick = woke  # the ticks slept through are not counted again
print(json.dumps({"policy": policy, "interval_s": interval, "threshold_s": threshold, "start": start,
                  "seconds": time.monotonic() - start,
                  "wakeups": wakeups, "late": late_count, "events": events}), flush=True)
"""


@dataclass
class StallMonitor:
    """The running monitor; :attr:`report` is filled when its ``with`` block ends."""

    proc: subprocess.Popen
    policy: str
    report: dict = field(default_factory=dict)


def summarise(late_s: np.ndarray, wakeups: int, seconds: float, period_s: float) -> dict:
    """Counts of the late wake-ups ``late_s`` (n,) (s after their tick) against a control
    period: at least half of it, at least all of it, the longest and their total (ms)."""
    late_s = np.asarray(late_s, dtype=float)
    return {"wakeups": int(wakeups), "seconds": round(float(seconds), 3), "late_1ms": int(np.sum(late_s >= 1e-3)),
            "late_half_period": int(np.sum(late_s >= period_s / 2)), "late_period": int(np.sum(late_s >= period_s)),
            "max_ms": round(float(late_s.max()) * 1e3, 3) if late_s.size else 0.0,
            "stalled_ms": round(float(late_s.sum()) * 1e3, 3)}


def in_windows(published_s: np.ndarray, events: np.ndarray, period_s: float) -> np.ndarray:
    """The longest stall inside each step's window: published_s (m,) the times its states went
    out, events (n, 2) [tick, s late] (the stall lasts from tick to tick + late, same clock);
    -> (m,) the longest lateness of a stall overlapping [published, published + period], 0 for
    none."""
    p = np.asarray(published_s, dtype=float)[:, None]
    ev = np.asarray(events, dtype=float).reshape(-1, 2)
    start, late = ev[:, 0][None], ev[:, 1][None]
    overlap = (start < p + period_s) & (start + late > p)
    return np.where(overlap, late, 0.0).max(axis=1, initial=0.0)


@contextlib.contextmanager
def stall_monitor(max_seconds: float, priority: int = MONITOR_PRIORITY, interval_s: float = INTERVAL_S,
                  threshold_s: float = THRESHOLD_S) -> Iterator[StallMonitor]:
    """The monitor for the duration of the ``with`` block (at most ``max_seconds``); returns
    once the child runs. On exit, ``report`` holds its output: ``policy``, ``start`` and
    ``seconds`` (``time.monotonic``: the clock every process on this host shares), ``wakeups``,
    ``late`` (count), ``events`` [(tick, s late)] (the first :data:`MAX_EVENTS`)."""
    if not (max_seconds > 0 and interval_s > 0 and threshold_s > 0):
        raise ValueError(f"stall monitor: expected max_seconds, interval_s, threshold_s > 0 but found "
                         f"{max_seconds}, {interval_s}, {threshold_s}")
    env = {k: v for k, v in os.environ.items() if not k.startswith("DARC_")}
    proc = subprocess.Popen([sys.executable, "-c", _MONITOR, str(interval_s), str(threshold_s), str(max_seconds),
                             str(priority), str(MAX_EVENTS)], env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        if not first:
            raise RuntimeError(f"stall monitor: exited before it ran (code {proc.wait()})")
        mon = StallMonitor(proc, json.loads(first)["policy"])
        yield mon
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
        mon.report = json.loads(out.strip().splitlines()[-1])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
