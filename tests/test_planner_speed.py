"""The planner's compiled per-step terms (issue 17) against the numpy statements they replace,
bit for bit (np.array_equal, not allclose): the variant's part of c(H) and the QP's feasibility
check. The numpy path is the planner's own with ``evaluator="numpy"``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.domain.robot import NPOSE, NTHETA, NU, FetchModel
from services.domain.scenario import THETA_GIVEN
from services.planner.core import Planner, PlannerConfig

GIVEN = np.array(THETA_GIVEN, dtype=float)
CONFIGS = {  # the darc variant, and each of its terms alone
    "darc": {},
    "executed": {"limit_weight": 0.0, "heading_weight": 0.0},
    "barrier": {"price": "kappa", "heading_weight": 0.0, "limit_margin": 0.7},
    "heading": {"price": "kappa", "limit_weight": 0.0},
}


@pytest.fixture(scope="module")
def fm():
    return FetchModel()


@pytest.fixture(scope="module")
def planners(fm):
    out = {}
    for name, kw in CONFIGS.items():
        for drift in ("add", "mean"):
            pair = [Planner(PlannerConfig(variant="darc", drift=drift, evaluator=ev, **kw), model=fm)
                    for ev in ("compiled", "numpy")]
            out[name, drift] = pair
    return out


def _candidates(fm, rng, n):
    """Rows near Given, anywhere within the limits, past them (barrier above 1) and with the
    continuous joints far outside [-pi, pi]."""
    th = np.vstack([GIVEN + 0.05 * rng.standard_normal((n, NTHETA)), fm.random_theta(rng, n)])
    lim = fm.limits
    th[rng.integers(0, len(th), 3), 1] = lim.upper[1] + rng.uniform(0, 0.5, 3)
    th[rng.integers(0, len(th), 3), 3] = lim.lower[3] - rng.uniform(0, 0.5, 3)
    cont = lim.continuous
    th[:, cont] += rng.integers(-6, 7, (len(th), int(cont.sum()))) * np.pi
    return th


def _window(rng, H, still: bool):
    """(H+1, 6) reference; ``still``: the horizontal motion below HEADING_MIN (no heading term)."""
    step = rng.normal(0, 1e-5 if still else 0.05, (H, NPOSE))
    return np.vstack([rng.normal(0, 1, NPOSE), rng.normal(0, 1, NPOSE) + np.cumsum(step, axis=0)])


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30), name=st.sampled_from(sorted(CONFIGS)),
       drift=st.sampled_from(["add", "mean"]), still=st.booleans())
def test_compiled_variant_terminal_equals_the_numpy_statements(fm, planners, seed, n, name, drift, still):
    rng = np.random.default_rng(seed)
    fast, ref = planners[name, drift]
    cand = _candidates(fm, rng, n)
    theta0 = GIVEN + rng.normal(0, 0.3, NTHETA)
    win = _window(rng, fast.config.H, still)
    a, b = fast.variant_terminal(cand, theta0, win), ref.variant_terminal(cand, theta0, win)
    assert a.shape == (len(cand),)
    assert np.array_equal(a, b)


def test_variant_terminal_terms_are_all_exercised(fm, planners):
    """The cases above reach each term: the barrier above 0 and above 1 per joint, a heading
    term, and a window without one."""
    rng = np.random.default_rng(0)
    fast, _ = planners["barrier", "add"]
    cand = _candidates(fm, rng, 20)
    win = _window(rng, fast.config.H, False)
    v = fast.variant_terminal(cand, GIVEN, win) / fast.config.limit_weight
    assert (v > 0).any() and (v > 1).any() and (v == 0).any()
    h, _ = planners["heading", "add"]
    assert (h.variant_terminal(cand, GIVEN, win) > 0).any()
    assert not h.variant_terminal(cand, GIVEN, _window(rng, h.config.H, True)).any()


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(0.0, 3.0), H=st.integers(1, 12))
def test_compiled_feasibility_equals_the_numpy_statements(fm, seed, scale, H):
    """Commands from well within to well past the velocity limits, from states near and at the
    joint limits: both answers occur (next test) and agree."""
    rng = np.random.default_rng(seed)
    fast, ref = (Planner(PlannerConfig(variant="darc", H=H, evaluator=ev), model=fm) for ev in ("compiled", "numpy"))
    lim = fm.limits
    for _ in range(10):
        u = scale * lim.u_max * rng.uniform(-1, 1, (H, NU))
        theta0 = np.where(lim.continuous, GIVEN, rng.choice([lim.lower, lim.upper, GIVEN], axis=0))
        assert fast.feasible(theta0, u) == ref.feasible(theta0, u)


def test_feasibility_cases_reach_both_answers(fm):
    p = Planner(PlannerConfig(variant="darc", H=8), model=fm)
    lim = fm.limits
    u = 0.5 * lim.u_max * np.ones((8, NU))
    assert p.feasible(GIVEN, u)
    assert not p.feasible(GIVEN, 1.01 * lim.u_max * np.ones((8, NU)))
    at_upper = np.where(lim.continuous, GIVEN, lim.upper)
    assert not p.feasible(at_upper, u)  # a bounded joint driven past its upper limit
    assert p.feasible(at_upper, -u)
