"""Step windows (services/domain/steps.py, proto/README.md "Step windows"): one message with a
step far from the current episode step changes nothing. The cores are driven with no network
(the planner's ControlStep, the simulator's EpisodeLoop, the episode clock itself); the last
test injects the same messages beside a running realtime episode of real processes and shows
that the real commands keep being applied."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from proto import codec, keys
from proto.schema import SCHEMA_VERSION
from services.domain.errors import Rejected
from services.domain.steps import CONFIRM, STEP_WINDOW, EpisodeClock
from services.planner.pool import plan_reply
from services.simulator.loop import EpisodeLoop
from tests.test_planner_control import H, THETA0, forecast, human_pose, make_core, model, state  # noqa: F401
from tests.test_simulator_loop import Clock, U, cmd, sim

HUGE = 2**62 - 1
W = STEP_WINDOW


def running_core(model, k_end=10):
    """A planner core that planned states 0..k_end with forecasts (the clock 0.1 s per step)."""
    core, _, clock = make_core(model)
    for k in range(k_end + 1):
        core.on_forecast(forecast(model, k))
        assert core.step(state(k)).command["step"] == k
        clock.t += 0.1
    return core, clock


def feed(core, kind, msg) -> str:
    """Hand an input to the core as the shell does; '' if taken, else the rejection reason."""
    try:
        getattr(core, f"on_{kind}")(msg)
    except Rejected as exc:
        return exc.reason
    return ""


def plans_equal(a, b):
    np.testing.assert_array_equal(a.command["u"], b.command["u"])
    assert a.command["J_star"] == b.command["J_star"]


# ---------------------------------------------------------------------------- the episode clock
def test_episode_clock_window_and_the_ways_to_a_new_episode():
    ep = EpisodeClock(dt=0.1, window=5, gap=1.0, confirm=3)
    assert ep.admit("state", 10, 1.0, now=0.0) is True  # the first state starts an episode
    assert ep.admit("state", 15, 1.5, now=0.1) is False  # +W: in
    with pytest.raises(Rejected) as e:
        ep.admit("state", 21, 2.1, now=0.2)
    assert e.value.reason == "future" and "expected step <= 20" in str(e.value) and "found step 21" in str(e.value)
    with pytest.raises(Rejected) as e:
        ep.admit("state", 14, 1.4, now=0.3)
    assert e.value.reason == "stale" and "expected step >= 15" in str(e.value)
    with pytest.raises(Rejected) as e:  # in steps, but its time is in the future
        ep.admit("state", 16, 99.0, now=0.4)
    assert e.value.reason == "future" and "t = 99.000 s" in str(e.value)
    assert ep.latest() == 15 and ep.episodes == 1
    # a run of CONFIRM consecutive states elsewhere: a restarted simulator
    for k in (0, 1):
        with pytest.raises(Rejected):
            ep.admit("state", k, 0.1 * k, now=0.5 + 0.1 * k)
    assert ep.admit("state", 2, 0.2, now=0.7) is True and ep.latest() == 2 and ep.episodes == 2
    assert ep.started == 0.5  # its inputs count from the run's first state
    # after the gap any state starts an episode
    assert ep.admit("state", 500, 50.0, now=1.8) is True and ep.latest() == 500
    # behind: a second stream may lag the first by up to W steps, without moving k back
    assert ep.admit("state", 497, 49.7, now=1.9, behind=5) is False and ep.latest() == 500
    with pytest.raises(Rejected):
        ep.admit("state", 497, 49.7, now=1.9)
    # the same step twice (a pose, then its state) counts once in a run
    for k in (0, 0, 1, 1):
        with pytest.raises(Rejected):
            ep.admit("state", k, 0.0, now=2.0)
    assert ep.admit("state", 2, 0.0, now=2.0) is True and ep.latest() == 2


def test_episode_clock_checks_inputs_only_inside_an_episode():
    ep = EpisodeClock(dt=0.1, window=5, gap=1.0)
    ep.check("forecast", HUGE, 0.0, now=0.0)  # before the first state: the store bounds it
    ep.admit("state", 10, 1.0, now=0.0)
    ep.check("forecast", 5, 0.5, now=0.1)
    ep.check("forecast", 15, 1.5, now=0.1)
    for step, t, reason in ((16, 1.6, "future"), (4, 0.4, "stale"), (HUGE, 0.0, "future"), (12, 1e9, "future")):
        with pytest.raises(Rejected) as e:
            ep.check("forecast", step, t, now=0.1)
        assert e.value.reason == reason
    ep.check("forecast", HUGE, 0.0, now=1.0)  # no state for 1 s: an episode may be starting


@pytest.mark.parametrize("kw, msg", [({"window": 0}, "window: expected an integer number of steps >= 1 but found 0"),
                                     ({"dt": 0.0}, "dt: expected a finite number of seconds > 0 but found 0.0"),
                                     ({"confirm": 0}, "confirm: expected an integer >= 1 but found 0")])
def test_episode_clock_bad_settings_are_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        EpisodeClock(**{"dt": 0.1, **kw})


# ---------------------------------------------------------------------------- the planner
def test_a_huge_step_state_is_future_and_plans_nothing(model):
    core, clock = running_core(model)
    ref, rclock = running_core(model)
    res = core.step(state(HUGE))
    assert res.command is None and res.reject[0] == "future" and f"found step {HUGE}" in res.reject[1]
    for c in (clock, rclock):
        c.t += 0.05
    for k in (11, 12):  # the real states go on, planned exactly as without the attack
        core.on_forecast(forecast(model, k))
        ref.on_forecast(forecast(model, k))
        a, b = core.step(state(k)), ref.step(state(k))
        assert a.reject is None and a.command["step"] == k
        plans_equal(a, b)
    assert core.episodes == 1


def test_a_stale_state_far_behind_does_not_move_the_episode(model):
    core, clock = running_core(model)
    res = core.step(state(0))
    assert res.reject[0] == "stale" and res.command is None
    clock.t += 0.1
    core.on_forecast(forecast(model, 11))
    assert core.step(state(11)).command["step"] == 11 and core.episodes == 1


def test_a_planner_that_fell_behind_more_than_w_steps_plans_the_newest_state(model):
    """The human poses drive the episode step too: while the planner is busy for 2W steps its
    inputs stay in the window, and the newest state after the stall is planned, not refused."""
    core, clock = running_core(model)
    for k in range(11, 11 + 2 * W):  # the simulator goes on; the planner's worker is stuck
        clock.t += 0.02
        assert feed(core, "human", human_pose(model, k)) == ""
        assert feed(core, "forecast", forecast(model, k)) == ""
    k = 10 + 2 * W
    res = core.step(state(k))
    assert res.reject is None and res.command["step"] == k and res.command["degraded"] is False
    assert core.episodes == 1
    clock.t += 0.02
    assert core.step(state(k - 5)).reject[0] == "stale"  # older than the last one planned


def test_a_restarted_simulator_takes_the_episode_by_its_poses_without_a_gap(model):
    core, clock = running_core(model, k_end=30)
    fed = []
    for k in range(CONFIRM + 1):  # step 0 again, at once: poses first, then the state, as published
        clock.t += 0.1
        fed.append(feed(core, "human", human_pose(model, k)))
        res = core.step(state(k))
    assert fed == ["stale"] * (CONFIRM - 1) + ["", ""] and core.episodes == 2
    assert res.reject is None and res.command["step"] == CONFIRM


def test_a_huge_step_forecast_never_becomes_the_latest(model):
    core, clock = running_core(model)
    before = core.latest_forecast()
    bad = forecast(model, HUGE)
    bad["poses"] = bad["poses"] + 5.0  # a reference 5 m away: J* would be huge
    with pytest.raises(Rejected) as e:
        core.on_forecast(bad)
    assert e.value.reason == "future"
    assert core.latest_forecast() is before
    req = {"theta0": THETA0, "base": np.zeros(3), "candidates": THETA0[None]}
    pc = core.planner.config
    with_attack = plan_reply(pc, req, core.latest_forecast(), generator=None)
    assert with_attack["J_star"].tolist() == plan_reply(pc, req, before, generator=None)["J_star"].tolist()
    core.on_forecast(forecast(model, 11))  # the real predictor's next one is the latest
    assert core.latest_forecast()["step"] == 11


def test_forecasts_with_descending_huge_steps_are_rejected_and_the_store_stays_bounded(model):
    core, _ = running_core(model)
    for i in range(1000):
        with pytest.raises(Rejected):
            core.on_forecast(forecast(model, HUGE - i))
    assert len(core.inputs._forecasts) <= 2 * W + 1
    assert max(core.inputs._forecasts) == 10


def test_before_the_first_state_the_store_is_bounded_and_the_first_state_evicts(model):
    core, _, _ = make_core(model)
    for i in range(1000):
        core.on_forecast(forecast(model, HUGE - i))  # no episode yet: kept, bounded by count
    assert len(core.inputs._forecasts) == 2 * W + 1
    core.on_forecast(forecast(model, 0))
    assert core.step(state(0)).command["degraded"] is False  # planned on the real forecast of step 0
    assert set(core.inputs._forecasts) == {0} and core.latest_forecast()["step"] == 0


def test_a_bogus_first_state_costs_at_most_confirm_states(model):
    """Before any state there is no window: a bogus first state is taken (its command is for a
    step no simulator published, so the simulator rejects it). The real stream takes the
    episode back after CONFIRM consecutive states, without waiting for the gap."""
    core, _, clock = make_core(model)
    core.on_human({"step": 2**40, "t": 0.1 * 2**40, "pose": model.fk(THETA0)})
    assert core.step(state(2**40)).command["step"] == 2**40
    results, fed = [], []
    for k in range(CONFIRM + 2):
        clock.t += 0.1
        fed.append(feed(core, "forecast", forecast(model, k)))
        results.append(core.step(state(k)))
    # the run's states are stale, its forecasts too; the state that ends the run starts the
    # episode with no input yet (no command); from the next one on, planning as usual
    assert fed == ["stale"] * CONFIRM + ["", ""]
    assert [r.reject[0] if r.reject else r.command["step"] for r in results] == \
        ["stale"] * (CONFIRM - 1) + ["no_reference", CONFIRM, CONFIRM + 1]
    assert core.episodes == 2 and results[-1].command["degraded"] is False


def test_a_new_episode_by_a_run_drops_the_old_inputs(model):
    core, clock = running_core(model, k_end=30)
    core.on_forecast(forecast(model, 31))  # the old episode's, for a step the new one will reach
    for k in range(CONFIRM):
        clock.t += 0.1
        res = core.step(state(k))
    assert core.episodes == 2 and res.reject[0] == "no_reference"  # nothing of the old episode planned on
    assert core.latest_forecast() is None and core.inputs.human_poses() == []


def test_a_human_pose_out_of_the_window_is_rejected(model):
    core, _ = running_core(model)
    for k, reason in ((HUGE, "future"), (10 - W - 1, "stale")):
        with pytest.raises(Rejected) as e:
            core.on_human(human_pose(model, k))
        assert e.value.reason == reason
    assert core.inputs.human_poses() == []


# ---------------------------------------------------------------------------- the simulator
def test_a_huge_step_command_is_rejected_and_the_real_commands_go_on():
    clock = Clock()
    loop = EpisodeLoop(sim(6), "realtime", period=0.1, now=clock)
    attack = cmd(2**61 + 1, 3.0)
    for k in range(6):
        loop.observe()
        loop.receive(cmd(k, 1.0), t=clock.t + 0.01)
        if k == 1:
            with pytest.raises(Rejected) as e:
                loop.receive(attack, t=clock.t + 0.02)
            assert e.value.reason == "future" and f"found step {2**61 + 1}" in str(e.value)
        clock.t += 0.1
        assert loop.advance()["step"] == k  # the real command of every step, no deadman
    np.testing.assert_array_equal(loop.sim.U, np.tile(U, (6, 1)))


@pytest.mark.parametrize("step, t, reason", [(3, 0.3, "future"),  # a state not yet published
                                             (2, 99.0, "future"),  # its time is in the future
                                             (-W - 1 + 2, 0.0, "stale")])
def test_commands_outside_the_window_are_rejected(step, t, reason):
    loop = EpisodeLoop(sim(4), "lockstep", now=Clock())
    for _ in range(2):
        loop.observe()
        loop.receive(cmd(loop.sim.t))
        loop.advance()
    loop.observe()  # step 2 published
    bad = cmd(step) | {"t": t}
    with pytest.raises(Rejected) as e:
        loop.receive(bad)
    assert e.value.reason == reason
    assert loop.latest["step"] == 1 and step not in loop.received


# ---------------------------------------------------------------------------- real processes
def test_attack_messages_beside_a_realtime_episode(tmp_path):
    """A huge-step state, forecast, human pose and command, and forecasts with descending huge
    steps, sent while a realtime episode runs: each is rejected and counted (future), the
    planner never answers a huge step, and the simulator keeps applying the real commands."""
    from services.client import PlannerClient
    from services.launcher import OFFSET
    from services.runtime.transport import TransportConfig, loopback
    from tests.test_faults import NAMES, Tokens, Watch, launch
    from tests.test_services import free_base_port, stop_all

    base = free_base_port()
    trace = tmp_path / "rt.npz"
    args = {"sampler": (), "predictor": ("--backend", "nominal"), "planner": (),
            "simulator": ("--clock", "realtime", "--rate", "20", "--steps", "100000", "--plant", "kinematic",
                          "--trace", str(trace))}
    procs = {n: launch(n, base, *args[n], log=tmp_path / f"{n}.log") for n in NAMES}
    eps = tuple(loopback(base + OFFSET[n]) for n in NAMES)
    w = Watch(base, logdir=tmp_path)
    session = zenoh.open(TransportConfig(connect=eps).to_zenoh())
    client = PlannerClient(transport=TransportConfig(connect=eps), timeout=5.0)
    tokens = Tokens(session)
    bad_u = np.full(9, 0.3)
    try:
        for n in NAMES:
            tokens.wait(n, True, 120)
        w.wait(lambda c: len(c) > 20 and not c[-1][1], 90, "normal commands")
        k_attack = w.step()
        inject(session, bad_u)
        n_before = len(w.cmds)
        w.wait(lambda c: len(c) > n_before + 60, 60, "real commands after the attack")
        health = {n: client.health(n) for n in ("planner", "simulator", "predictor")}
    finally:
        client.close()
        session.close()
        w.close()
        codes = stop_all(procs)
    assert codes == {n: 0 for n in NAMES}, codes
    assert health["simulator"]["rejected_by_reason"].get("future", 0) >= 1, health["simulator"]
    assert health["planner"]["rejected_by_reason"].get("future", 0) >= 3, health["planner"]  # state, human, forecast
    assert health["predictor"]["rejected_by_reason"].get("future", 0) >= 1, health["predictor"]
    assert "handler" not in health["planner"]["rejected_by_reason"]
    planner_steps = [s for s, *_ in w.cmds if s != 2**61 + 1]
    assert max(planner_steps) < 10**6, "the planner answered a huge step"
    u = np.load(trace)["u_commanded"]
    after = u[k_attack + 3:]
    assert len(after) >= 40
    assert not np.any(np.all(after == bad_u, axis=1)), "the attack's command was applied"
    applied = ~np.isnan(after[:, 0])
    assert applied.mean() > 0.8, f"real commands applied at only {applied.mean():.0%} of the steps after the attack"


def inject(session: zenoh.Session, bad_u: np.ndarray) -> None:
    """The attack: every message valid by the contract, with steps no episode has."""
    def put(key, kind, **fields):
        session.put(key, codec.encode({"v": SCHEMA_VERSION, "kind": kind, **fields}, kind))

    theta = np.array([0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1])
    pose = np.array([0.7, 0.0, 0.9, 0.0, 0.0, 0.0])
    put(keys.state("fetch"), "robot_state", step=HUGE, t=0.0, base=np.zeros(3), arm=theta[1:], torso=0.0, ee=pose)
    put(keys.human("fetch"), "human_pose", step=HUGE, t=0.0, pose=pose + 5.0)
    for i in range(200):
        put(keys.forecast("fetch"), "forecast", step=HUGE - i, t=0.0, observed=pose + 5.0,
            poses=np.tile(pose + 5.0, (1024, 1)), source="nominal", warm=True)
    put(keys.command("fetch"), "command", step=2**61 + 1, t=0.0, u=bad_u, theta_bar=theta, J_star=0.0, method="PO-HU")
