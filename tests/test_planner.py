"""Algorithm 1: the six methods as configurations, the candidate stand-in, the command."""

import numpy as np
import pytest

from services.domain.robot import FetchModel, wrap_angle
from services.planner import riccati
from services.sampler.generators import NullSpaceGenerator
from services.domain.candidates import dls_refine
from services.planner.core import METHODS, Planner, PlannerConfig, terminal_cost
from services.domain.scenario import THETA_GIVEN
from services.inprocess import make_planner

THETA0 = np.array(THETA_GIVEN)


@pytest.fixture(scope="module")
def model():
    return FetchModel()


def window(model, H, rng, scale=0.01):
    s0 = model.fk(THETA0)
    w = s0 + np.cumsum(rng.normal(0, scale, (H + 1, 6)), axis=0)
    w[0] = s0 + rng.normal(0, 0.02, 6)
    return w


def test_method_table_matches_paper():
    assert set(METHODS) == {"PO-HU", "PO-HU-1", "pPO-HU", "NPO-HU", "PO-NHU", "NPO-NHU"}
    assert METHODS["PO-HU"].n_candidates == 20 and METHODS["PO-HU-1"].n_candidates == 1
    assert METHODS["pPO-HU"].period == 5
    assert not METHODS["NPO-HU"].pose_optimisation and METHODS["NPO-HU"].human_uncertainty
    assert METHODS["PO-NHU"].pose_optimisation and not METHODS["PO-NHU"].human_uncertainty
    assert not METHODS["NPO-NHU"].pose_optimisation and not METHODS["NPO-NHU"].human_uncertainty


def test_null_space_candidates_keep_pose_and_limits(model):
    gen = NullSpaceGenerator(model)
    cs = gen.generate(THETA0, 20, np.random.default_rng(3))
    assert not cs.fallback and len(cs.theta) == 20
    s = model.fk(cs.theta)
    err = s - model.fk(THETA0)
    err[:, 3:] = wrap_angle(err[:, 3:])
    assert np.max(np.abs(err)) <= gen.tol
    assert np.all(model.within_limits(cs.theta))
    # they are different configurations, spread in the null space
    assert np.min(np.linalg.norm(cs.theta - THETA0, axis=1)) > 1e-3
    assert np.mean(np.linalg.norm(cs.theta[:, None] - cs.theta[None], axis=2)) > 0.01


def test_dls_refine_converges(model):
    rng = np.random.default_rng(0)
    th = THETA0 + rng.normal(0, 0.05, (10, 8))
    target = model.fk(THETA0)
    _, err = dls_refine(model, th, target, iters=8)
    assert np.max(np.abs(err)) < 1e-8


def test_generator_fallback_when_nothing_survives(model):
    gen = NullSpaceGenerator(model, tol=-1.0)  # no candidate can meet a negative tolerance
    cs = gen.generate(THETA0, 5, np.random.default_rng(0))
    assert cs.fallback and cs.theta.shape == (1, 8) and np.allclose(cs.theta[0], THETA0)
    assert "current configuration only" in cs.note


def test_terminal_cost_closed_form(model):
    lim = model.limits
    # kappa part only: a configuration far from the limits makes the penalty negligible
    tb = THETA0[None] + 0.1
    c = terminal_cost(tb, THETA0, model, kappa=2.0, w_theta=0.0)
    assert c[0] == pytest.approx(2.0 * 8 * 0.01, rel=1e-12)
    # every joint at one of its limits: |theta_lim - theta_bar| = 0 -> penalty w_theta
    at = np.where(lim.continuous, np.pi, lim.upper)
    at[0] = THETA0[0] + np.pi  # heading at +pi relative to the current heading
    c = terminal_cost(at[None], THETA0, model, kappa=0.0, w_theta=3.0)
    assert c[0] == pytest.approx(3.0, rel=1e-9)


def test_plan_combines_pose_and_tracking_control(model):
    rng = np.random.default_rng(1)
    cfg = PlannerConfig(method="PO-HU", H=8, variant="paper")  # Algorithm 1 as printed: u_bar = dtheta / tau
    pl = make_planner(cfg, model, seed=0)
    res = pl.plan(THETA0, np.zeros(2), window(model, 8, rng))
    assert res.pose_optimised and len(res.candidates) == 21  # theta0 + 20 sampled
    assert np.allclose(res.candidates[0], THETA0)
    assert res.index == int(np.argmin(res.J_star))
    assert np.allclose(res.theta_bar, res.candidates[res.index])
    assert np.allclose(res.u_bar, (res.theta_bar - THETA0) / cfg.tau)
    assert np.allclose(res.u, res.u_seq[0] + np.concatenate([[0.0], res.u_bar]))
    assert res.u_seq.shape == (8, 9)


def test_chosen_candidate_matches_reference_recursion(model):
    rng = np.random.default_rng(2)
    pl = make_planner(PlannerConfig(method="PO-HU", H=6, variant="paper"), model, seed=1)  # the paper's c(H)
    win = window(model, 6, rng)
    res = pl.plan(THETA0, np.array([0.3, -0.2]), win)
    th = res.theta_bar
    s, J = model.fk_jacobian(th)
    B = riccati.input_matrix(np.array([th[0]]), J[None], 0.1)[0]
    s = s.copy()
    s[:2] += [0.3, -0.2]
    e0 = riccati.pose_error(s, win[0])
    d = riccati.increments(win, pl.dist)
    cH = terminal_cost(th[None], THETA0, model, 1.0, 1.0)[0]
    ref = riccati.solve_reference(B, d, e0, pl.weights, pl.dist, cH)
    assert res.J_star[res.index] == pytest.approx(ref.J_star, rel=1e-9)
    assert np.allclose(res.u_seq, ref.u, atol=1e-9)


def test_npo_evaluates_only_current(model):
    pl = Planner(PlannerConfig(method="NPO-HU"), model=model)
    res = pl.plan(THETA0, np.zeros(2), window(model, 8, np.random.default_rng(0)))
    assert not res.pose_optimised and res.candidates.shape == (1, 8)
    assert np.allclose(res.u_bar, 0.0)


def test_periodic_pose_optimisation_every_five_steps(model):
    """pPO-HU draws candidates every fifth step (carry-over off: a transition under way would
    also mark the steps between as pose-optimised)."""
    pl = make_planner(PlannerConfig(method="pPO-HU", carry_over=False), model)
    rng = np.random.default_rng(0)
    flags = [pl.plan(THETA0, np.zeros(2), window(model, 8, rng)).pose_optimised for _ in range(11)]
    assert flags == [k % 5 == 0 for k in range(11)]


def test_nhu_zeroes_disturbance_inside_planner(model):
    rng = np.random.default_rng(4)
    win = window(model, 8, rng)
    cand = THETA0[None] + rng.normal(0, 0.02, (5, 8))
    hu = make_planner(PlannerConfig(method="PO-HU", eta=0.6), model)
    nhu = make_planner(PlannerConfig(method="PO-NHU", eta=0.6), model)
    J_hu = hu.plan(THETA0, np.zeros(2), win, candidates=cand).J_star
    J_nhu = nhu.plan(THETA0, np.zeros(2), win, candidates=cand).J_star
    assert not np.allclose(J_hu, J_nhu)
    # NHU equals the HU planner evaluated with alpha = 0 and Sigma = 0
    ev = hu.evaluate(cand, THETA0, np.zeros(2), win)
    J0 = riccati.evaluate_numpy(ev.B, riccati.increments(win, riccati.Disturbance.none()), ev.e0,
                                hu.weights, riccati.Disturbance.none(), ev.cH)
    assert np.allclose(J_nhu, J0, rtol=1e-9)


def test_numpy_and_compiled_evaluators_agree_in_planner(model):
    rng = np.random.default_rng(5)
    win = window(model, 8, rng)
    cand = THETA0[None] + rng.normal(0, 0.05, (20, 8))
    a = Planner(PlannerConfig(evaluator="compiled"), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    b = Planner(PlannerConfig(evaluator="numpy"), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    assert np.allclose(a.J_star, b.J_star, rtol=1e-9, atol=0)


@pytest.mark.parametrize("kwargs, name", [
    ({"method": "XX"}, "method"), ({"H": 0}, "H"), ({"dt": 0.0}, "dt"), ({"tau": -1.0}, "tau"),
    ({"evaluator": "gpu"}, "evaluator"), ({"solver": "lp"}, "solver"), ({"eta": float("nan")}, "eta"),
    ({"r_weight": 0.0}, "R"), ({"q_weight": -1.0}, "Q"),
])
def test_bad_config_names_argument(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}: expected"):
        PlannerConfig(**kwargs).weights() if name in ("R", "Q") else PlannerConfig(**kwargs)


def test_bad_plan_input_names_argument(model):
    pl = make_planner(PlannerConfig(H=4), model)
    good = window(model, 4, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"r_window: expected shape \(5, 6\) but found \(4, 6\)"):
        pl.plan(THETA0, np.zeros(2), good[:4])
    bad = THETA0.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="theta0: expected finite"):
        pl.plan(bad, np.zeros(2), good)
    with pytest.raises(ValueError, match="candidates: expected shape"):
        pl.plan(THETA0, np.zeros(2), good, candidates=np.zeros((3, 7)))
    with pytest.raises(ValueError, match="base_xy"):
        pl.plan(THETA0, np.zeros(3), good)


def test_fused_evaluation_equals_step_by_step(model):
    """The compiled path (Euler rates, B, e0, c(H), Riccati in one numba call) equals the
    numpy path built from FetchModel.fk_jacobian, input_matrix, pose_error, terminal_cost."""
    rng = np.random.default_rng(11)
    win = window(model, 5, rng)
    cand = THETA0[None] + rng.normal(0, 0.4, (30, 8))
    cand[3, 0] += 3.5  # heading change beyond pi: wrapped
    base = np.array([0.7, -1.1])
    a = Planner(PlannerConfig(H=5, evaluator="compiled"), model=model).evaluate(cand, THETA0, base, win)
    b = Planner(PlannerConfig(H=5, evaluator="numpy"), model=model).evaluate(cand, THETA0, base, win)
    assert np.allclose(a.B, b.B, rtol=0, atol=1e-12)
    assert np.allclose(a.e0, b.e0, rtol=0, atol=1e-12)
    assert np.allclose(a.cH, b.cH, rtol=1e-12, atol=0)
    assert np.allclose(a.J_star, b.J_star, rtol=1e-9, atol=0)


def test_qp_solver_respects_velocity_limits_in_the_loop(model):
    """solver='qp': the chosen candidate's u(0:H-1) from the CasADi QP stays within u_max, and
    equals the closed form when the limits are far away."""
    from services.inprocess import EpisodeConfig, run_episode

    rng = np.random.default_rng(9)
    win = window(model, 8, rng, scale=0.05)
    win[0] = model.fk(THETA0) + np.array([0.4, -0.4, 0.3, 0, 0, 0])  # large error: limits bind
    qp = Planner(PlannerConfig(method="NPO-HU", solver="qp"), model=model).plan(THETA0, np.zeros(2), win)
    cf = Planner(PlannerConfig(method="NPO-HU", solver="closed_form"), model=model).plan(THETA0, np.zeros(2), win)
    assert np.any(np.abs(cf.u_seq) > model.limits.u_max)  # the closed form exceeds the limits
    assert np.all(np.abs(qp.u_seq) <= model.limits.u_max + 1e-8)
    small = window(model, 8, rng, scale=1e-4)
    small[0] = model.fk(THETA0)
    a = Planner(PlannerConfig(method="NPO-HU", solver="qp"), model=model).plan(THETA0, np.zeros(2), small)
    b = Planner(PlannerConfig(method="NPO-HU", solver="closed_form"), model=model).plan(THETA0, np.zeros(2), small)
    assert np.allclose(a.u_seq, b.u_seq, atol=1e-6)
    res = run_episode(EpisodeConfig(steps=30, planner=PlannerConfig(method="NPO-HU", solver="qp")), model)
    assert res.exceeded == 0 and res.tracking_error < 0.05


def test_plan_pool_thread_and_process_agree_after_warm_up(model):
    """A warmed-up process pool has every worker started, and plans a request exactly as the
    thread pool (and as the Planner called directly) does."""
    from services.planner.pool import PlanPool
    from services.domain.scenario import THETA_GIVEN

    cfg = PlannerConfig()
    theta0 = np.array(THETA_GIVEN)
    rng = np.random.default_rng(5)
    req = {"id": "r1", "theta0": theta0, "base": np.array([0.1, -0.2, 0.0]),
           "reference": model.fk(theta0) + rng.normal(0, 0.01, (cfg.H + 1, 6)),
           "candidates": theta0 + rng.normal(0, 0.02, (7, 8))}
    threads = PlanPool("thread", 1, cfg, generator=None)
    procs = PlanPool("process", 2, cfg, generator=None)
    try:
        threads.warm_up()
        procs.warm_up()
        assert len(procs._ex._processes) == 2
        a, b = threads.plan(req, None), procs.plan(req, None)
    finally:
        threads.close()
        procs.close()
    direct = Planner(cfg, model=model).plan(theta0, req["base"][:2], req["reference"], candidates=req["candidates"])
    assert a["id"] == b["id"] == "r1"
    assert a["index"] == b["index"] == direct.index
    np.testing.assert_allclose(a["J_star"], direct.J_star, rtol=1e-12)
    np.testing.assert_allclose(b["J_star"], direct.J_star, rtol=1e-12)
    np.testing.assert_allclose(b["u"], a["u"], rtol=1e-12)


def test_speculative_candidates_match_the_plant_and_a_fresh_draw(model):
    """CandidatePrefetch predicts step k+1's configuration with FetchModel.integrate, the
    function the plant steps with: while the plant follows the commands every speculative draw
    is used (bit-for-bit the same theta0, a saturated command included) and equals a draw
    made at state time; a state off the prediction is drawn afresh (a miss)."""
    from services.planner.prefetch import CandidatePrefetch
    from services.simulator.plant import KinematicPlant

    cfg = PlannerConfig()
    gen = NullSpaceGenerator(model)
    planner = Planner(cfg, model=model, generator=gen, seed=3)
    pre = CandidatePrefetch(planner, model, cfg.dt)
    plant = KinematicPlant(model, dt=cfg.dt)
    st = plant.reset(np.zeros(3), np.array(THETA_GIVEN)[1:])
    rng = np.random.default_rng(0)
    try:
        for k in range(12):
            fut = pre.for_state(k, st.theta)
            got = fut.result()
            fresh = planner.candidate_set(st.theta, k)
            np.testing.assert_array_equal(got.theta, fresh.theta)
            u = rng.normal(0, 0.3, 9)
            if k == 7:
                u[3] = 50.0  # far beyond the joint's velocity limit: saturated in plant and prediction alike
            pre.after_command(k, st.theta, u)
            st = plant.apply(u)
        assert pre.stats() == {"hits": 11, "misses": 0}
        pre.after_command(12, st.theta, np.zeros(9))
        moved = st.theta + np.r_[0.0, 1e-9, np.zeros(6)]  # not where the prediction said
        fut = pre.for_state(13, moved)
        np.testing.assert_array_equal(fut.result().theta, planner.candidate_set(moved, 13).theta)
        assert pre.stats() == {"hits": 11, "misses": 1}
    finally:
        pre.close()


def test_speculation_skips_steps_without_pose_optimisation(model):
    """pPO-HU draws every 5th step only; NPO never: no speculative draw is started for the others."""
    from services.planner.prefetch import CandidatePrefetch

    for method, drawn in (("pPO-HU", [0, 5, 10]), ("NPO-HU", [])):
        planner = Planner(PlannerConfig(method=method), model=model, generator=NullSpaceGenerator(model), seed=0)
        pre = CandidatePrefetch(planner, model, 0.1)
        theta = np.array(THETA_GIVEN)
        try:
            got = [k for k in range(12) if pre.for_state(k, theta) is not None]
            for k in range(12):
                pre.after_command(k, theta, np.zeros(9))
                assert (pre._spec is not None) == (k + 1 in drawn), (method, k)
                pre._spec = None
        finally:
            pre.close()
        assert got == drawn
