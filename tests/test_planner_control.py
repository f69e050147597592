"""The planner's control step (services/planner/control.py) driven state by state, with no
network: the normal step, every fallback (no forecast, no human pose, no sampler), the way
back from each, stale states and new episodes, and the health a plan query leaves behind."""

from __future__ import annotations

import functools
import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.domain.candidates import CandidateSet
from services.domain.robot import FetchModel
from services.domain.scenario import THETA_GIVEN
from services.planner.control import ControlStep, SourceHealth, window_from_forecast, window_from_poses
from services.planner.core import Planner, PlannerConfig
from services.planner.pool import plan_reply
from services.planner.prefetch import CandidatePrefetch

H = 4
THETA0 = np.array(THETA_GIVEN)
CV_NOTE = "predictor unavailable: constant-velocity extrapolation"


class FakeSampler:
    """The sampler as RemoteGenerator sees it: ``up`` answers K seeded candidates near theta0,
    down gives theta0 alone as a fallback; every draw is reported to ``report``."""

    def __init__(self, report=lambda error: None):
        self.up, self.report = True, report

    def generate(self, theta0, K, rng) -> CandidateSet:
        if not self.up:
            self.report("no sampler on the network (liveliness token absent)")
            return CandidateSet(theta0[None].copy(), np.zeros(1), True, "sampler unavailable (gone); current configuration only")
        self.report("")
        theta = theta0 + np.random.default_rng(rng).normal(0.0, 0.02, (K, len(theta0)))
        return CandidateSet(theta, np.zeros(K), False, f"{K} candidates")


class Clock:
    """A hand-driven clock (s) for the episode gaps."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def model():
    return FetchModel()


def make_core(model, method="PO-HU", **kw):
    """(core, sampler, clock): a ControlStep whose planner draws from a FakeSampler that
    reports to the core's health."""
    health, clock = SourceHealth(), Clock()
    sampler = FakeSampler(functools.partial(health.report, "sampler"))
    planner = Planner(PlannerConfig(method=method, H=H), model=model, generator=sampler, seed=7)
    kw = {"forecast_timeout": 0.0, "publish_candidates": True, "clock": clock, **kw}
    return ControlStep(planner, health=health, **kw), sampler, clock


def state(k, theta=THETA0, base_xy=(0.1, -0.2)):
    return {"step": k, "t": 0.1 * k, "base": np.array([*base_xy, theta[0]]), "arm": np.array(theta[1:]),
            "torso": 0.0, "ee": np.zeros(6)}


def human_pose(model, k, v=(0.01, 0.0, 0.0, 0.0, 0.0, 0.0)):
    """r(k) moving at ``v`` per step from f(THETA0)."""
    return {"step": k, "t": 0.1 * k, "pose": model.fk(THETA0) + k * np.array(v)}


def forecast(model, k, n=6):
    r = human_pose(model, k)["pose"]
    poses = r + np.arange(1, n + 1)[:, None] * np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0])
    return {"step": k, "t": 0.1 * k, "observed": r, "poses": poses, "source": "nominal", "warm": True}


def reference(model, k, window, sampler_up=True):
    """What Algorithm 1 gives at step k on ``window`` with the same candidate draw."""
    gen = FakeSampler()
    gen.up = sampler_up
    pl = Planner(PlannerConfig(H=H), model=model, generator=gen, seed=7)
    pl.step = k
    return pl.plan(THETA0, np.array([0.1, -0.2]), window)


def test_forecast_and_sampler_give_the_plan_of_algorithm_1(model):
    core, _, _ = make_core(model)
    core.on_forecast(forecast(model, 3))
    res = core.step(state(3))
    ref = reference(model, 3, window_from_forecast(forecast(model, 3), H))
    cmd = res.command
    assert res.reject is None and res.reasons == {} and res.notes == []
    assert cmd["step"] == 3 and cmd["t"] == pytest.approx(0.3) and cmd["method"] == "PO-HU"
    assert cmd["degraded"] is False and cmd["note"] == ""
    np.testing.assert_array_equal(cmd["u"], ref.u)
    np.testing.assert_array_equal(cmd["theta_bar"], ref.theta_bar)
    assert cmd["J_star"] == float(ref.J_star[ref.index])
    assert cmd["candidates"].shape == (21, 8) and np.array_equal(cmd["J_candidates"], ref.J_star)
    assert {"candidates", "evaluate", "control", "total", "wait_forecast", "wait_candidates"} <= set(cmd["timings"])
    assert core.status() == ""


def test_no_forecast_extrapolates_the_human_at_constant_velocity(model):
    core, _, _ = make_core(model)
    core.on_human(human_pose(model, 2))
    core.on_human(human_pose(model, 3))
    res = core.step(state(3))
    r3 = human_pose(model, 3)["pose"]
    window = r3 + np.arange(H + 1)[:, None] * np.array([0.01, 0, 0, 0, 0, 0])
    ref = reference(model, 3, window)
    assert res.command["degraded"] is True and res.command["note"] == CV_NOTE and res.notes == [CV_NOTE]
    assert set(res.reasons) == {"predictor"} and "no forecast of step 3 within 0.0 s" in res.reasons["predictor"]
    np.testing.assert_allclose(res.command["u"], ref.u, rtol=0, atol=1e-12)
    assert core.status().startswith("predictor: no forecast of step 3")


def test_no_forecast_at_once_while_the_predictor_token_is_down(model):
    core, _, _ = make_core(model, forecast_timeout=600.0, predictor_alive=threading.Event())
    core.on_human(human_pose(model, 0))
    res = core.step(state(0))  # would wait 600 s if the token were not checked
    assert res.command["degraded"] is True and res.command["note"] == CV_NOTE
    assert res.reasons["predictor"] == "no forecast of step 0 (liveliness token absent)"


def test_no_forecast_and_no_human_pose_gives_no_command(model):
    core, _, _ = make_core(model)
    res = core.step(state(0))
    assert res.command is None
    assert res.reject == ("no_reference", "state 0: no forecast and no human pose yet; no command")
    assert set(res.reasons) == {"predictor"} and core.status().startswith("predictor:")


def test_predictor_back_clears_the_degraded_state(model):
    core, _, _ = make_core(model)
    core.on_human(human_pose(model, 0))
    assert core.step(state(0)).command["degraded"] is True
    core.on_forecast(forecast(model, 1))
    res = core.step(state(1))
    assert res.command["degraded"] is False and res.command["note"] == "" and res.reasons == {}
    assert core.status() == "" and core.health.reasons() == {}


def test_no_sampler_plans_on_the_current_configuration_only(model):
    core, sampler, _ = make_core(model)
    sampler.up = False
    core.on_forecast(forecast(model, 0))
    res = core.step(state(0))
    ref = reference(model, 0, window_from_forecast(forecast(model, 0), H), sampler_up=False)
    cmd = res.command
    assert cmd["degraded"] is True and cmd["note"] == "sampler unavailable (gone); current configuration only"
    assert set(res.reasons) == {"sampler"}
    np.testing.assert_array_equal(cmd["candidates"], THETA0[None])
    np.testing.assert_array_equal(cmd["theta_bar"], THETA0)
    np.testing.assert_array_equal(cmd["u"], ref.u)
    assert core.status() == "sampler: no sampler on the network (liveliness token absent)"


def test_sampler_back_resumes_pose_optimisation_and_clears_the_state(model):
    core, sampler, _ = make_core(model)
    sampler.up = False
    core.on_forecast(forecast(model, 0))
    assert core.step(state(0)).command["degraded"] is True
    sampler.up = True
    core.on_forecast(forecast(model, 1))
    res = core.step(state(1))
    assert res.command["degraded"] is False and res.command["note"] == "" and res.reasons == {}
    assert res.command["candidates"].shape == (21, 8)
    assert core.status() == ""


def test_a_real_fallback_of_a_working_sampler_is_not_degraded(model):
    """A sampler that answers 'no candidate survived' works: theta0 alone, not degraded."""
    core, sampler, _ = make_core(model)
    sampler.generate = lambda theta0, K, rng: (sampler.report(""), CandidateSet(theta0[None].copy(), np.zeros(1),
                                                                                  True, "no candidate survived"))[1]
    core.on_forecast(forecast(model, 0))
    res = core.step(state(0))
    assert res.command["candidates"].shape == (1, 8) and res.command["degraded"] is False and core.status() == ""


def test_npo_never_asks_the_sampler(model):
    core, sampler, _ = make_core(model, method="NPO-HU")
    sampler.up = False
    core.on_forecast(forecast(model, 0))
    res = core.step(state(0))
    assert res.command["degraded"] is False and res.command["candidates"].shape == (1, 8) and core.status() == ""


def test_stale_state_is_rejected_and_a_gap_starts_a_new_episode(model):
    core, _, clock = make_core(model)
    core.on_human(human_pose(model, 4))
    core.on_forecast(forecast(model, 5))
    assert core.step(state(5)).command["step"] == 5
    clock.t += 0.05
    res = core.step(state(3))
    assert res.command is None and res.reject[0] == "stale"
    assert "expected step >= 5" in res.reject[1] and "found step 3 after 0.050 s" in res.reject[1]
    clock.t += 0.05
    assert core.step(state(6)).command["step"] == 6  # the episode goes on (constant velocity)
    assert core.episodes == 1
    clock.t += 5.0  # the simulator restarts: its step 0 after a gap; the old episode's inputs are gone
    core.on_human(human_pose(model, 0))
    clock.t += 0.01
    res = core.step(state(0))
    assert core.episodes == 2 and res.reject is None and res.command["step"] == 0
    assert res.command["note"] == CV_NOTE  # from the new pose alone: r(0) held, no velocity
    assert core.latest_forecast() is None
    clock.t += 0.05
    assert core.step(state(1)).command["step"] == 1


def test_a_duplicate_state_is_planned_again(model):
    core, _, clock = make_core(model)
    core.on_forecast(forecast(model, 2))
    a = core.step(state(2)).command
    clock.t += 0.05
    b = core.step(state(2)).command
    np.testing.assert_array_equal(a["u"], b["u"])


def test_plan_query_failure_then_success_clears_the_sampler_state(model):
    """The plan queryable's path (pool.plan_reply with the same generator): a failed draw
    marks the health degraded, the next draw that works clears it, no control step needed."""
    core, sampler, _ = make_core(model)
    req = {"theta0": THETA0, "base": np.zeros(3), "reference": np.tile(model.fk(THETA0), (H + 1, 1))}
    pc = core.planner.config
    sampler.up = False
    assert len(plan_reply(pc, req, core.latest_forecast(), sampler)["J_star"]) == 1
    assert core.status().startswith("sampler:")
    sampler.up = True
    assert len(plan_reply(pc, req, core.latest_forecast(), sampler)["J_star"]) == 21
    assert core.status() == ""


def test_publish_then_speculate_equals_drawing_at_state_time(model):
    """With a CandidatePrefetch the command comes from publish() and the next step's draw
    starts after it; following the plant, every later step hits and the commands equal a core
    that draws at state time."""
    spec, _, _ = make_core(model)
    spec.prefetch = CandidatePrefetch(spec.planner, model, spec.planner.config.dt)
    plain, _, _ = make_core(model)
    theta, sent = THETA0.copy(), []
    try:
        for k in range(3):
            for core in (spec, plain):
                core.on_forecast(forecast(model, k))
            a = spec.step(state(k, theta), publish=sent.append)
            b = plain.step(state(k, theta))
            assert sent[-1] is a.command
            np.testing.assert_array_equal(a.command["u"], b.command["u"])
            theta, _ = model.integrate(theta, a.command["u"], spec.planner.config.dt)
    finally:
        spec.prefetch.close()
    assert len(sent) == 3 and spec.prefetch.stats() == {"hits": 2, "misses": 0}


def test_unknown_health_source_names_the_choices():
    with pytest.raises(ValueError, match=r"source: expected one of \['predictor', 'sampler'\] but found 'lidar'"):
        SourceHealth().report("lidar", "gone")


@given(n=st.integers(1, 10), H=st.integers(1, 12), as_list=st.booleans(), seed=st.integers(0, 2**16))
def test_window_from_poses_is_the_observed_pose_then_the_held_forecast(n, H, as_list, seed):
    """[r(k), r~(k+1..k+H)]: the forecast's first H poses, the last one held past its end; the
    definition with np.minimum and vstack, to the value and the dtype, lists accepted."""
    rng = np.random.default_rng(seed)
    observed, poses = rng.normal(size=6), rng.normal(size=(n, 6))
    ref = np.vstack([observed[None], poses[np.minimum(np.arange(H), n - 1)]])
    got = window_from_poses(observed.tolist() if as_list else observed, poses.tolist() if as_list else poses, H)
    assert got.dtype == ref.dtype and np.array_equal(got, ref)
