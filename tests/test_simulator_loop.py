"""The simulator's episode loop (services.simulator.loop) driven step by step with no network:
an injected clock, commands fed by hand. Nothing here sleeps or reads the wall clock."""

from __future__ import annotations

import numpy as np
import pytest

from services.domain.errors import DarcValueError, Rejected
from services.domain.robot import FetchModel
from services.domain.scenario import THETA_GIVEN
from services.simulator.episode import Simulation, SimulationConfig
from services.simulator.loop import EpisodeLoop

MODEL = FetchModel()
U = np.array([0.1, 0.05, 0.02, -0.01, 0.0, 0.03, 0.0, -0.02, 0.01])  # within the limits
KEYS = {"scenario", "seed", "steps", "total_cost", "tracking_error", "saturated_steps", "missed", "degraded_steps",
        "done", "method", "latency_p50_ms", "latency_p99_ms"}


class Clock:
    """A monotonic clock that moves only when told."""

    def __init__(self, t: float = 0.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def sim(steps: int = 4) -> Simulation:
    return Simulation(SimulationConfig(scenario="A", steps=steps, seed=5), MODEL)


def cmd(step: int, scale: float = 1.0, method: str = "PO-HU", degraded: bool = False) -> dict:
    return {"step": step, "t": step * 0.1, "u": scale * U, "theta_bar": np.array(THETA_GIVEN), "J_star": 1.5,
            "method": method, "degraded": degraded}


def test_lockstep_applies_the_command_answering_the_step():
    clock = Clock()
    loop = EpisodeLoop(sim(3), "lockstep", cmd_timeout=5.0, now=clock)
    loop.observe()
    loop.receive(cmd(0, 2.0))
    assert loop.wait_answer() is True  # already in: no wait
    assert loop.advance()["step"] == 0
    np.testing.assert_array_equal(loop.sim.U[0], 2.0 * U)
    np.testing.assert_array_equal(loop.commanded[0], 2.0 * U)
    assert loop.sim.missed == 0 and loop.status() == ""
    # step 1: the newest command answers step 0, not 1 -> not applied
    loop.observe()
    assert loop.decide() is None


def test_lockstep_timeout_applies_zero_velocity_counted_missed():
    clock = Clock()
    loop = EpisodeLoop(sim(3), "lockstep", cmd_timeout=0.0, now=clock)
    loop.observe()
    assert loop.wait_answer() is False
    assert loop.advance() is None
    np.testing.assert_array_equal(loop.sim.U[0], np.zeros(9))
    assert np.all(np.isnan(loop.commanded[0]))
    assert loop.sim.missed == 1
    assert loop.status() == "no command for step 0 within 0.0 s: zero velocity"
    # the answer to step 0 comes late, while step 1 waits: not applied, step 1 missed as well
    clock.t = 1.0
    loop.observe()
    loop.receive(cmd(0), t=1.5)
    assert loop.wait_answer() is False and loop.advance() is None
    loop.observe()
    loop.receive(cmd(2, 0.5))
    assert loop.wait_answer() is True and loop.advance() is not None
    assert loop.status() == ""
    s = loop.summary()
    assert (s["missed"], s["steps"], s["done"]) == (2, 3, True)
    # step 0: published at 0.0, answered at 1.5; step 1: never answered; step 2: 1.0 -> 1.0
    assert loop.latencies_ms().tolist() == [1500.0, 0.0]
    assert s["latency_p50_ms"] == 750.0


def test_realtime_deadman_after_two_periods_and_late_answers_count_missed():
    clock = Clock()
    loop = EpisodeLoop(sim(5), "realtime", period=0.25, now=clock)
    loop.observe()  # step 0 at 0.0
    loop.receive(cmd(0, 1.0), t=0.125)
    clock.t = 0.25
    assert loop.advance()["step"] == 0  # fresh, and the answer to step 0
    loop.observe()  # step 1 at 0.25: its answer never comes
    clock.t = 0.5
    assert loop.advance()["step"] == 0  # 0.375 s old <= 2 periods: still applied
    loop.observe()  # step 2 at 0.5
    clock.t = 0.625 + 1e-9
    assert loop.decide() is None  # 0.5 s + 1 ns old: the deadman
    clock.t = 0.75
    assert loop.advance() is None
    assert loop.status() == "deadman: no command within 2 periods: zero velocity"
    loop.observe()  # step 3 at 0.75
    loop.receive(cmd(2, 0.5), t=0.8)  # the answer to step 2, late; it is the newest
    clock.t = 1.0
    assert loop.advance()["step"] == 2 and loop.status() == ""
    loop.observe()  # step 4 at 1.0
    with pytest.raises(Rejected) as e:  # an older step's answer (before k - 1): stale, never applied
        loop.receive(cmd(1, 3.0), t=1.1)
    assert e.value.reason == "stale" and 1 not in loop.received
    loop.receive(cmd(4, 0.25), t=1.2)
    clock.t = 1.25
    assert loop.advance()["step"] == 4
    u = loop.sim.U
    for k, scale in enumerate([1.0, 1.0, 0.0, 0.5, 0.25]):
        np.testing.assert_array_equal(u[k], scale * U)
    s = loop.summary()
    # missed (realtime): steps whose own answer had not arrived by their tick: 1, 2 (answered at
    # 0.8, after its tick at 0.75), 3 -> 3; the deadman's zero velocity is the plant's count
    assert (s["missed"], loop.sim.missed, s["steps"], s["done"]) == (3, 1, 5, True)
    # latencies: step 0, 2 (0.5 -> 0.8), 4; step 1's late answer was rejected, so it has none
    assert loop.latencies_ms().tolist() == pytest.approx([125.0, 300.0, 200.0], abs=1e-9)
    # the simulator's log line names them: step 2 answered 300 ms after its state, 1 and 3 never
    assert loop.late_at == [1, 2, 3]
    assert loop.describe_late() == "1 (never), 2 (300.0 ms), 3 (never)"
    # and the report carries them: [step, published, ms or -1], valid on the wire
    np.testing.assert_allclose(s["late"], [[1, 0.25, -1.0], [2, 0.5, 300.0], [3, 0.75, -1.0]])
    from proto import codec

    assert codec.decode(codec.encode({"v": 1, "kind": "episode", **s}), "episode")["late"].shape == (3, 3)


def test_latency_figures_from_injected_times():
    clock = Clock()
    loop = EpisodeLoop(sim(4), "lockstep", now=clock)
    for k, delay in enumerate([0.0625, 0.125, 0.25, 0.5]):
        clock.t = float(k)
        loop.observe()
        loop.receive(cmd(k), t=k + delay)
        loop.receive(cmd(k, 2.0), t=k + 0.75)  # a second answer: the first arrival counts
        loop.advance()
    assert loop.latencies_ms().tolist() == [62.5, 125.0, 250.0, 500.0]
    s = loop.summary()
    assert s["latency_p50_ms"] == 187.5
    assert s["latency_p99_ms"] == pytest.approx(250.0 + 0.97 * 250.0, abs=1e-9)


def test_summary_keys_and_values_equal_a_directly_driven_simulation():
    loop = EpisodeLoop(sim(4), "lockstep", now=Clock())
    s0 = loop.summary()
    assert set(s0) == KEYS - {"method", "latency_p50_ms", "latency_p99_ms"}
    assert (s0["steps"], s0["done"], s0["total_cost"], s0["missed"]) == (0, False, 0.0, 0)
    ref = sim(4)
    for k, scale in enumerate([1.0, -1.0, 0.5, 2.0]):
        loop.observe()
        loop.receive(cmd(k, scale, method="NPO-HU", degraded=k % 2 == 1))
        loop.advance()
        ref.apply(scale * U, np.array(THETA_GIVEN))
    s = loop.summary()
    assert set(s) == KEYS
    assert s["total_cost"] == ref.total_cost() and s["total_cost"] > 0
    assert s["tracking_error"] == ref.tracking_error()
    assert {k: s[k] for k in ("scenario", "seed", "steps", "saturated_steps", "missed", "degraded_steps", "done",
                              "method")} == {"scenario": "A", "seed": 5, "steps": 4, "saturated_steps": 0, "missed": 0,
                                             "degraded_steps": 2, "done": True, "method": "NPO-HU"}


def test_observations_carry_the_cost_of_the_step_before_and_end_with_state_T():
    clock = Clock()
    loop = EpisodeLoop(sim(2), "lockstep", now=clock)
    o0 = loop.observe()
    assert (o0.step, o0.t, o0.cost) == (0, 0.0, None)
    loop.receive(cmd(0))
    loop.advance()
    clock.t = 3.0
    o1 = loop.observe()
    np.testing.assert_array_equal(o1.cost, loop.sim.terms[0])
    assert o1.step == 1 and o1.cost.sum() == loop.sim.C[0] and loop.published[1] == 3.0
    loop.receive(cmd(1))
    loop.advance()
    clock.t = 4.0
    end = loop.observe()  # the end state T: no publish time, so no latency for it
    assert end.step == 2 and loop.done and sorted(loop.published) == [0, 1]
    np.testing.assert_array_equal(end.cost, loop.sim.terms[1])
    np.testing.assert_array_equal(end.state.ee, loop.sim.EE[2])
    with pytest.raises(RuntimeError, match="episode over: 2 steps already run"):
        loop.advance()


def test_bad_clock_and_period_are_named():
    with pytest.raises(DarcValueError, match=r"clock: expected one of \['lockstep', 'realtime'\] but found 'wall'"):
        EpisodeLoop(sim(1), "wall")
    with pytest.raises(DarcValueError, match="period: expected > 0 s but found 0.0"):
        EpisodeLoop(sim(1), "realtime", period=0.0)


def test_lockstep_resends_the_step_until_it_is_answered():
    """A lockstep step whose answer does not come within resend_after is published again (a peer
    that subscribed late gets it); once answered, nothing more is sent."""
    import threading

    from services.domain.robot import FetchModel
    from services.simulator.episode import Simulation, SimulationConfig
    from services.simulator.loop import EpisodeLoop

    sim = Simulation(SimulationConfig(steps=3), FetchModel())
    loop = EpisodeLoop(sim, "lockstep", 0.1, cmd_timeout=30.0)
    obs = loop.observe()
    sent = []

    def resend():
        sent.append(obs.step)
        if len(sent) == 2:  # the peer answers after the second resend
            threading.Thread(target=loop.receive, args=({"step": obs.step, "t": obs.t, "u": [0.0] * 9,
                                                         "theta_bar": list(obs.state.theta), "method": "NPO-HU"},)).start()

    assert loop.wait_answer(resend=resend, resend_after=0.01)
    assert sent == [0, 0]


def test_realtime_own_answer_lets_the_step_be_applied_before_its_tick():
    """wait_answer(until=tick), realtime: True as soon as the answer to the current step is in (the command the
    tick would apply, so applying it then changes nothing), False at ``until`` or on stopping;
    an answer to an older step does not count."""
    import threading

    clock = Clock()
    loop = EpisodeLoop(sim(3), "realtime", period=0.1, now=clock)
    loop.observe()
    assert loop.wait_answer(until=0.0) is False  # the tick has come: no wait
    assert loop.wait_answer(until=1.0, stopping=lambda: True) is False
    got = threading.Event()
    waiter = threading.Thread(target=lambda: loop.wait_answer(until=1.0) and got.set())
    waiter.start()
    loop.receive(cmd(0, 2.0))  # from another thread, as Zenoh's callback does
    waiter.join(timeout=60)
    assert got.is_set()
    assert loop.decide()["step"] == 0 and loop.advance()["step"] == 0
    np.testing.assert_array_equal(loop.sim.U[0], 2.0 * U)
    assert loop.summary()["missed"] == 0
    loop.observe()
    loop.receive(cmd(0))  # step 1: an answer to step 0 is not step 1's own
    clock.t = 0.2
    assert loop.wait_answer(until=0.2) is False
