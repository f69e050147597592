"""Closed loop in process: scenarios, human model eq. (1), kinematic plant, episode, CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.domain.robot import FetchModel
from services.planner.core import PlannerConfig
from services.domain.scenario import THETA_GIVEN, reference_window
from services.inprocess import EpisodeConfig, run_episode
from services.simulator.plant import KinematicPlant
from services.domain.scenario import HumanModel, expected_path


@pytest.fixture(scope="module")
def model():
    return FetchModel()


@pytest.mark.parametrize("name", ["A", "B"])
def test_scenarios_smooth_start_at_robot_and_move_the_base(name):
    start = np.array([1.0, 0.2, 1.1, 1.4, 0.0, -0.1])
    r = expected_path(name, start, 500, 0.1)
    assert r.shape == (500, 6) and np.allclose(r[0], start)
    v = np.diff(r[:, :3], axis=0) / 0.1
    assert np.max(np.linalg.norm(v, axis=1)) < 0.5  # walking pace, m/s
    assert np.linalg.norm(v[0]) < 1e-3 and np.linalg.norm(v[-1]) < 1e-3  # at rest at both ends
    assert np.max(np.abs(np.diff(v, axis=0))) / 0.1 < 0.5  # bounded acceleration, m/s^2
    assert np.linalg.norm(r[-1, :2] - r[0, :2]) > 3.0  # far beyond the arm's reach: base must move
    assert np.allclose(r[:, 3:], start[3:])


def test_human_model_mean_and_spread_monte_carlo():
    """eq. (1): E[r(k)] is the designed path, Var[r_i(k)] = (k + 1) Sigma_ii."""
    exp = expected_path("A", np.zeros(6), 60, 0.1)
    alpha = np.array([0.0035, 0.0055, 0.0027])
    Sigma = np.diag((0.6 * np.array([0.011, 0.02, 0.013])) ** 2)
    hm = HumanModel(exp, alpha, Sigma)
    rng = np.random.default_rng(0)
    n = 4000
    paths = np.stack([hm.realise(rng) for _ in range(n)])
    k = 59
    mean = paths[:, k, :3].mean(axis=0)
    se = np.sqrt((k + 1) * np.diag(Sigma) / n)
    assert np.all(np.abs(mean - exp[k, :3]) < 4 * se)
    var = paths[:, k, :3].var(axis=0)
    assert np.allclose(var, (k + 1) * np.diag(Sigma), rtol=0.1)
    assert np.allclose(paths[:, :, 3:], exp[None, :, 3:])  # orientation undisturbed (D = [I3 0]')


def test_reference_window_shifts_nominal_onto_observation():
    nominal = np.cumsum(np.ones((20, 6)) * 0.01, axis=0)
    obs = nominal[5] + np.array([0.1, -0.2, 0.05, 0, 0, 0])
    w = reference_window(nominal, obs, 5, 4)
    assert np.allclose(w[0], obs)
    assert np.allclose(np.diff(w, axis=0), np.diff(nominal[5:10], axis=0))
    w = reference_window(nominal, nominal[18], 18, 4)  # past the end the last pose is held
    assert np.allclose(w[2:], nominal[19])


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (9,), elements=st.floats(-1e3, 1e3)),
       st.lists(st.floats(-0.05, 0.05), min_size=7, max_size=7))
def test_plant_never_exceeds_limits(u, start_offset):
    model = FetchModel()
    plant = KinematicPlant(model, dt=0.1)
    th0 = np.array(THETA_GIVEN)
    st0 = plant.reset(np.array([0.0, 0.0, 0.0]), th0[1:] + np.array(start_offset))
    prev = st0.theta
    for _ in range(5):
        s = plant.apply(u)
        assert np.all(model.within_limits(s.theta, tol=1e-12))
        rate = (s.theta - prev) / 0.1
        assert np.all(np.abs(rate) <= model.limits.u_max[1:] + 1e-9)
        prev = s.theta


def test_plant_rejects_bad_command(model):
    plant = KinematicPlant(model)
    plant.reset(np.zeros(3), np.array(THETA_GIVEN[1:]))
    with pytest.raises(ValueError, match=r"u: expected shape \(9,\) but found \(8,\)"):
        plant.apply(np.zeros(8))
    with pytest.raises(ValueError, match="u: expected finite"):
        plant.apply(np.full(9, np.inf))


def test_base_follows_eq2(model):
    plant = KinematicPlant(model, dt=0.1)
    plant.reset(np.array([1.0, 2.0, 0.5]), np.array(THETA_GIVEN[1:]))
    s = plant.apply(np.array([0.4, 0.2, 0, 0, 0, 0, 0, 0, 0]))
    assert np.allclose(s.base, [1.0 + 0.04 * np.cos(0.5), 2.0 + 0.04 * np.sin(0.5), 0.52])
    assert s.theta[0] == pytest.approx(0.52)


def test_episode_is_deterministic_and_tracks(model):
    cfg = EpisodeConfig(scenario="A", steps=60, seed=7, planner=PlannerConfig(method="PO-HU"))
    a = run_episode(cfg, model)
    b = run_episode(cfg, model)
    assert a.total_cost == b.total_cost and np.array_equal(a.u, b.u)
    c = run_episode(EpisodeConfig(scenario="A", steps=60, seed=8), model)
    assert c.total_cost != a.total_cost
    # the robot follows the handle: mean error a few cm at most while the human moves away
    assert a.tracking_error < 0.05
    assert np.isclose(a.total_cost, a.cost.sum())
    assert np.linalg.norm(a.ee[-1, :3] - a.ee[0, :3]) > 0.1


def test_nhu_tracks_worse_than_hu_under_drift(model):
    """With the drift alpha known to HU and unknown to NHU, HU lags less (seeded, 3 trials)."""
    hu, nhu = [], []
    for seed in range(3):
        for meth, acc in (("NPO-HU", hu), ("NPO-NHU", nhu)):
            cfg = EpisodeConfig(scenario="A", steps=150, seed=seed, planner=PlannerConfig(method=meth))
            acc.append(run_episode(cfg, model).tracking_error)
    assert np.mean(hu) < np.mean(nhu)


def test_cli_run_json():
    out = subprocess.run([sys.executable, "-m", "darc.cli", "run", "--steps", "20", "--json",
                          "--method", "NPO-HU"], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout)
    assert res["steps"] == 20 and res["total_cost"] > 0 and res["tracking_error_m"] > 0


def test_cli_bad_method_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "darc.cli", "run", "--steps", "2", "--method", "XX"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "argument --method: invalid choice: 'XX'" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
