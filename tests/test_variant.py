"""The planner's two variants (services/planner/core.py VARIANTS; docs/DECISIONS.md decision 9).

``paper`` is Algorithm 1 as printed; ``darc`` (the default) prices a pose change at what eq. (20)
charges for it, spreads it over several periods in the null space within the velocity limits,
keeps the previous theta_bar* as a candidate and sees the joint limits (barrier in c(H), QP).
"""

import numpy as np
import pytest

from services.domain.candidates import dls_refine
from services.domain.errors import DarcValueError
from services.domain.robot import FetchModel, wrap_angle
from services.domain.scenario import THETA_GIVEN
from services.inprocess import EpisodeConfig, make_planner, run_episode
from services.planner.core import (FINISH_TOL, HEADING_MIN, POSE_TOL, VARIANT_FIELDS, VARIANTS, Planner, PlannerConfig,
                                   heading_cost, limit_barrier, transition_weight)
from services.sampler.generators import NullSpaceGenerator

from tests.test_planner import THETA0, model, window  # noqa: F401  (the shared fixture and reference window)


def same_pose(model, theta0, n, rng, sigma=0.3):
    """n configurations on theta0's end-effector pose (null-space steps of std ``sigma``, refined)."""
    gen = NullSpaceGenerator(model, sigma=sigma, iters=8)
    return gen.generate(theta0, n, rng).theta


# ---------------------------------------------------------------------------- configuration
def test_variant_resolves_its_fields_and_an_explicit_value_wins():
    paper, darc = PlannerConfig(variant="paper"), PlannerConfig()
    assert darc.variant == "darc"  # the product's default
    assert paper.tau == paper.dt and paper.solver == "closed_form" and not paper.carry_over
    assert paper.price == "kappa" and paper.limit_weight == 0 and not paper.spread
    for f in VARIANT_FIELDS:
        want = getattr(VARIANTS["darc"], f)
        assert getattr(darc, f) == want, f
    assert PlannerConfig(tau=1.0).tau == 1.0 and PlannerConfig(variant="paper", solver="qp").solver == "qp"
    # resolved configurations compare (and hash) equal to their spelled-out twins
    assert PlannerConfig(variant="paper") == PlannerConfig(variant="paper", tau=0.1, solver="closed_form")


@pytest.mark.parametrize("kwargs, name", [
    ({"variant": "literal"}, "variant"), ({"price": "cheap"}, "price"), ({"limit_weight": -1.0}, "limit_weight"),
    ({"limit_margin": 0.0}, "limit_margin"), ({"transition_speed": 1.5}, "transition_speed"),
    ({"carry_over": 1}, "carry_over"), ({"variant": "darc", "tau": 0.0}, "tau"),
])
def test_bad_variant_settings_name_the_field(kwargs, name):
    with pytest.raises(DarcValueError, match=rf"^{name}: expected .* but found"):
        PlannerConfig(**kwargs)


def test_proto_lists_the_planner_variants():
    from proto.schema import VARIANT_NAMES

    assert set(VARIANT_NAMES) == set(VARIANTS)


def test_plan_request_may_choose_the_variant():
    """A request's variant comes with that variant's own definition, not the base's overrides."""
    from services.planner.pool import planner_config_for

    base = PlannerConfig(solver="closed_form")  # darc with an override
    assert planner_config_for(base, {"variant": "paper"}) == PlannerConfig(variant="paper")
    assert planner_config_for(base, {"variant": "darc"}) is base
    assert planner_config_for(PlannerConfig(variant="paper"), {"variant": "darc"}) == PlannerConfig()


# ---------------------------------------------------------------------------- pricing
def test_transition_weight_is_what_eq20_charges_for_the_transition():
    """Executing dtheta a fraction dt/tau of what is left per step: the control term |u_bar|^2_R
    plus the pose term kappa |left|^2 summed over the steps equals dtheta' W dtheta."""
    rng = np.random.default_rng(0)
    R = np.diag(rng.uniform(0.5, 2.0, 9))
    kappa, tau, dt = 1.7, 0.5, 0.1
    dtheta = rng.normal(0, 0.1, 8)
    left, charged = dtheta.copy(), 0.0
    for _ in range(2000):
        u_bar = left / tau
        charged += u_bar @ R[1:, 1:] @ u_bar + kappa * left @ left
        left = left - dt * u_bar
    W = transition_weight(R, kappa, tau, dt)
    assert dtheta @ W @ dtheta == pytest.approx(charged, rel=1e-9)
    # tau = dt: one period, eq. (20) charges |dtheta / dt|^2_R + kappa |dtheta|^2 (101 |dtheta|^2 for R = I)
    assert np.allclose(transition_weight(np.eye(9), 1.0, 0.1, 0.1), 101.0 * np.eye(8))


def test_limit_barrier_is_per_joint(model):
    lim = model.limits
    far = THETA0[None].copy()
    assert limit_barrier(far, model, 0.3)[0] == 0.0  # THETA_GIVEN is > 0.3 rad from every limit
    at = far.copy()
    at[0, 2] = lim.lower[2]  # one joint (shoulder lift) at its limit: 1, felt on its own
    assert limit_barrier(at, model, 0.3)[0] == pytest.approx(1.0)
    half = far.copy()
    half[0, 2] = lim.lower[2] + 0.15
    assert limit_barrier(half, model, 0.3)[0] == pytest.approx(0.25)


def test_darc_prices_the_change_the_paper_does_not(model):
    """Same candidates: the paper's c(H) charges kappa |dtheta|^2, darc's dtheta' W dtheta (+ barrier)."""
    rng = np.random.default_rng(1)
    cand = np.vstack([THETA0, same_pose(model, THETA0, 5, rng)])
    win = window(model, 8, rng)
    pp = Planner(PlannerConfig(variant="paper"), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    dd = Planner(PlannerConfig(), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    delta = model.wrapped_delta(cand, THETA0)
    W = transition_weight(np.eye(9), 1.0, PlannerConfig().tau, 0.1)
    extra = np.einsum("ni,ij,nj->n", delta, W, delta) - np.sum(delta**2, axis=1)
    extra += PlannerConfig().limit_weight * limit_barrier(cand, model, PlannerConfig().limit_margin)
    extra += heading_cost(cand, win, PlannerConfig().heading_weight)
    assert np.allclose(dd.J_star - pp.J_star, extra, rtol=1e-9, atol=1e-9)


def _walk(heading: float, H: int = 8, speed: float = 0.12) -> np.ndarray:
    """A reference window (H+1, 6) moving at ``speed`` m/s along ``heading``, r(0) off the line."""
    k = np.arange(H + 1)[:, None]
    win = np.zeros((H + 1, 6))
    win[:, :2] = 0.1 * speed * k * np.array([np.cos(heading), np.sin(heading)])
    win[0, :2] += [0.3, -0.2]  # the observation r(0) does not set the direction
    return win


@pytest.mark.parametrize("psi", [0.0, 1.2, -2.9, np.pi])
def test_heading_cost_is_the_squared_wrapped_angle_to_the_walk(psi):
    """Closed form: w wrap(phi - psi)^2 with psi the direction of r(1) -> r(H), wrapped across pi."""
    cand = np.zeros((4, 8))
    cand[:, 0] = psi + np.array([0.0, 0.5, -0.25, 2 * np.pi - 0.1])
    got = heading_cost(cand, _walk(psi), 0.3)
    assert got == pytest.approx(0.3 * np.array([0.0, 0.25, 0.0625, 0.01]), abs=1e-12)


def test_heading_cost_is_zero_without_a_direction():
    """A standing human (displacement below HEADING_MIN), H = 1 and weight 0 give no term."""
    cand = np.zeros((3, 8))
    cand[:, 0] = [0.0, 1.0, -2.0]
    assert not np.any(heading_cost(cand, _walk(0.5, speed=0.9 * HEADING_MIN / 0.7), 0.3))
    assert not np.any(heading_cost(cand, _walk(0.5, H=1), 0.3))
    assert not np.any(heading_cost(cand, _walk(0.5), 0.0))
    assert np.all(heading_cost(cand, _walk(0.5, speed=2 * HEADING_MIN / 0.7), 0.3)[1:] > 0)


def _drifted(walk: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``walk`` (H+1, 6) with a horizontal drift of d (2,) per step added, as a forecast holds it."""
    out = walk.copy()
    out[:, :2] += np.arange(len(walk))[:, None] * d
    return out


@pytest.mark.parametrize("psi", [0.0, 1.2, -2.9])
def test_heading_cost_takes_the_windows_drift_out(psi):
    """Closed form: a window that also drifts by d per step (a forecast that learned the drift)
    gives, with ``drift_xy = d``, the drift-free window's psi; without it, the drifted one's."""
    d = np.array([0.0035, 0.0055])
    walk = _walk(psi)
    drifted = _drifted(walk, d)
    cand = np.zeros((3, 8))
    cand[:, 0] = psi + np.array([0.0, 0.4, -0.7])
    assert heading_cost(cand, drifted, 0.3, d) == pytest.approx(heading_cost(cand, walk, 0.3), abs=1e-12)
    dxy = drifted[-1, :2] - drifted[1, :2]
    psi_drifted = np.arctan2(dxy[1], dxy[0])
    assert heading_cost(cand, drifted, 0.3) == pytest.approx(0.3 * wrap_angle(cand[:, 0] - psi_drifted) ** 2)
    assert abs(wrap_angle(psi_drifted - psi)) > 0.05  # the drift turns the window's direction


def test_a_forecast_planner_aims_at_the_nominal_path(model):
    """drift 'mean' (a forecast window holding D alpha per step) takes the true drift out of psi;
    drift 'add' (the nominal window, drift-free) takes nothing out. So the two planners price
    the same candidates alike on the same walk, one seen with its drift, one without."""
    rng = np.random.default_rng(7)
    cand = np.vstack([THETA0, same_pose(model, THETA0, 8, rng)])
    fc = Planner(PlannerConfig(H=4, drift="mean"), model=model)
    nom = Planner(PlannerConfig(H=4, drift="add"), model=model)
    Da = fc.dist_true.D @ fc.dist_true.alpha
    assert nom._window_drift is None and np.array_equal(fc._window_drift, Da[:2])
    walk = _walk(0.4, H=4)
    drifted = _drifted(walk, Da[:2])
    assert fc.variant_terminal(cand, THETA0, drifted) == pytest.approx(nom.variant_terminal(cand, THETA0, walk), abs=1e-12)


def test_heading_weight_sets_the_choice_not_the_tracking(model):
    """Among candidates on one pose, a heading weight moves the argmin toward the walk's
    direction; with a single candidate (NPO) the plan's command is the same with or without it."""
    rng = np.random.default_rng(4)
    cand = np.vstack([THETA0, same_pose(model, THETA0, 12, rng)])
    psi = float(cand[np.argmax(np.abs(cand[:, 0] - THETA0[0])), 0])  # walk along the most turned one
    win = _walk(psi)
    win[:, 2:] = model.fk(THETA0)[2:]
    off = Planner(PlannerConfig(heading_weight=0.0), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    big = Planner(PlannerConfig(heading_weight=1e4), model=model).evaluate(cand, THETA0, np.zeros(2), win)
    d = lambda ev: abs(wrap_angle(cand[ev.index, 0] - psi))  # noqa: E731
    assert d(big) <= d(off) and d(big) == pytest.approx(np.min(np.abs(wrap_angle(cand[:, 0] - psi))))
    u = [Planner(PlannerConfig(method="NPO-HU", heading_weight=w, lag_gain=0.0), model=model)
         .plan(THETA0, np.zeros(2), win).u for w in (0.0, 0.3)]
    assert np.array_equal(u[0], u[1])


def test_heading_weight_is_darcs_and_checked():
    assert PlannerConfig().heading_weight == 0.2 and PlannerConfig(variant="paper").heading_weight == 0.0
    with pytest.raises(DarcValueError, match="heading_weight: expected a finite value >= 0 but found -1"):
        PlannerConfig(heading_weight=-1.0)


# ---------------------------------------------------------------------------- the transition
def test_transition_stays_within_the_limits_and_on_the_pose(model):
    """Far targets on the same pose: darc's step toward them stays within transition_speed of
    the velocity limits and keeps f(theta0) within POSE_TOL; the paper's one-period command for
    the same targets breaks the limits (so this test can fail)."""
    rng = np.random.default_rng(2)
    darc = Planner(PlannerConfig(), model=model)
    paper = Planner(PlannerConfig(variant="paper"), model=model)
    u_max = model.limits.u_max[1:]
    s0 = model.fk(THETA0)
    targets = same_pose(model, THETA0, 20, rng, sigma=0.6)
    paper_over = 0
    for tb in targets:
        u_bar = darc.transition(THETA0, tb)
        assert np.all(np.abs(u_bar) <= darc.config.transition_speed * u_max * (1 + 1e-6))
        err = model.fk(THETA0 + darc.config.dt * u_bar) - s0
        err[3:] = wrap_angle(err[3:])
        assert np.max(np.abs(err)) <= POSE_TOL
        assert np.dot(u_bar, model.wrapped_delta(tb, THETA0)) > 0  # it moves toward the target
        paper_over += int(np.any(np.abs(paper.transition(THETA0, tb)) > u_max))
    assert paper_over > 0


def test_transition_reaches_the_target_in_the_null_space(model):
    """Stepping the configuration by dt u_bar, plan after plan, converges on the target and
    never leaves the end-effector pose by more than POSE_TOL on the way."""
    rng = np.random.default_rng(3)
    pl = Planner(PlannerConfig(), model=model)
    tb = same_pose(model, THETA0, 1, rng, sigma=0.4)[0]
    s0, th = model.fk(THETA0), THETA0.copy()
    for _ in range(200):
        th = th + pl.config.dt * pl.transition(th, tb)
        err = model.fk(th) - s0
        err[3:] = wrap_angle(err[3:])
        assert np.max(np.abs(err)) <= POSE_TOL * 10  # each step within POSE_TOL of the last pose
    assert np.max(np.abs(model.wrapped_delta(tb, th))) <= FINISH_TOL


def test_command_within_the_velocity_limits_when_tracking_and_transition_add_up(model):
    """A large tracking error and a far pose change at once: darc's command (QP with the
    transition riding on each input) stays within u_max; the paper's breaks it."""
    rng = np.random.default_rng(9)
    win = window(model, 8, rng, scale=0.05)
    win[0] = model.fk(THETA0) + np.array([0.3, -0.3, 0.2, 0, 0, 0])
    cand = np.vstack([same_pose(model, THETA0, 1, np.random.default_rng(4), sigma=0.6), THETA0])
    d = Planner(PlannerConfig(), model=model).plan(THETA0, np.zeros(2), win, candidates=cand[:1])
    p = Planner(PlannerConfig(variant="paper"), model=model).plan(THETA0, np.zeros(2), win, candidates=cand[:1])
    assert not d.exceeds_limits and np.all(np.abs(d.u) <= model.limits.u_max + 1e-8)
    assert p.exceeds_limits


def test_choice_does_not_flip_on_identical_inputs(model):
    """The same state and reference plan after plan, each with a fresh candidate draw (sampling
    noise): darc keeps its target unless a new one is better (the carried target is always in
    the set), so the chosen J* never rises and no target left is taken again. The paper's
    planner, with no memory, flips between draws. (lag_gain 0: a plant that stays put would owe
    the darc planner all of each command, so the inputs would not be identical to it.)"""
    rng = np.random.default_rng(5)
    win = window(model, 8, rng)
    runs = {}
    for variant in ("darc", "paper"):
        pl = Planner(PlannerConfig(variant=variant, lag_gain=0.0), model=model,
                     generator=NullSpaceGenerator(model, sigma=0.1), seed=7)
        chosen, J = [], []
        for _ in range(25):
            res = pl.plan(THETA0, np.zeros(2), win)
            chosen.append(res.theta_bar)
            J.append(res.J_star[res.index])
        runs[variant] = (np.array(chosen), np.array(J))
    th, J = runs["darc"]
    assert np.all(np.diff(J) <= 1e-9)
    changes = [k for k in range(1, len(th)) if not np.allclose(th[k], th[k - 1], atol=1e-8)]
    for k in changes:  # a target left is never chosen again
        assert not any(np.allclose(th[k], th[j], atol=1e-8) for j in range(k - 1))
    paper_changes = sum(not np.allclose(a, b, atol=1e-8) for a, b in zip(runs["paper"][0][1:], runs["paper"][0][:-1]))
    assert len(changes) < paper_changes


def test_carry_over_state_reset_and_stateless_requests(model):
    rng = np.random.default_rng(6)
    win = window(model, 8, rng)
    # the same state each plan (nothing owed), and no heading pull on the choice
    pl = make_planner(PlannerConfig(lag_gain=0.0, heading_weight=0.0), model, seed=0)
    cand = np.vstack([THETA0, same_pose(model, THETA0, 1, rng, sigma=0.3)])
    pl.plan(THETA0, np.zeros(2), win, candidates=cand)
    assert pl.target is None  # explicit candidates (the plan queryable) keep no state
    res = None
    for _ in range(5):
        res = pl.plan(THETA0, np.zeros(2), win)
        if res.index != 0:
            break
    assert res.index != 0 and np.allclose(pl.target, res.theta_bar)
    nxt = pl.plan(THETA0, np.zeros(2), win)
    assert np.allclose(nxt.candidates[1], res.theta_bar, atol=1e-9)  # carried: right after theta0
    pl.reset()
    assert pl.target is None and pl.last is None and pl.step == 0


# ---------------------------------------------------------------------------- episodes
def test_paper_variant_reproduces_todays_episode(model):
    """`darc run --scenario A --method PO-HU --variant paper` gave C_total 106.21 before the
    variants existed (experiments/paper/REPORT.md's A_N cells were computed with that code) on
    scenario version 1; the walk lowered by 0.30 m (scenario version 2, docs/DECISIONS.md
    section 10) gives 131.27 with the same code."""
    res = run_episode(EpisodeConfig(planner=PlannerConfig(method="PO-HU", variant="paper")), model)
    assert round(res.total_cost, 2) == 131.27


@pytest.mark.parametrize("scenario, paper_cost, bound", [("A", 2085.4, 450.0), ("B", 23882.5, 1200.0)])
def test_runaway_episode_is_bounded(model, scenario, paper_cost, bound):
    """Seed 1 at eta = 0.6, NPO-HU, kinematic plant: the human lifts the handle 0.42-0.46 m above
    the design path and the shoulder-lift joint reaches its limit. The paper variant runs away
    (C_total 2085 on A, 23 882 on B: it keeps commanding the joint held at its limit). The bound:
    the tracking term alone cannot go below the workspace floor of this episode (82 on A, 519 on
    B: per step the least |e|_Q^2 over all base positions and joint configurations within
    limits; the pose is out of reach for ~90 steps), and a typical seed costs ~245 on either
    trajectory at eta = 0.6 (seeds 0, 2-5); the bound is that plus the floor plus ~50 % margin,
    and it is under 1/4 (A) and 1/19 (B) of the runaway. darc measured 340 (A) and 855 (B)."""
    cfg = EpisodeConfig(scenario=scenario, steps=500, seed=1, planner=PlannerConfig(method="NPO-HU", eta=0.6))
    res = run_episode(cfg, model)
    assert res.total_cost < bound <= paper_cost / 4
    assert res.saturated == 0  # the QP keeps every command within the velocity limits


# ---------------------------------------------------------------------------- B(k) and the QP's offset
def _lq_case(model, H=6, seed=12):
    from services.planner import riccati as rc

    rng = np.random.default_rng(seed)
    ths = THETA0 + rng.normal(0, 0.05, (H, 8))
    _, J = model.fk_jacobian(ths)
    Bk = rc.input_matrix(ths[:, 0], J, 0.1)
    r = model.fk(THETA0) + np.cumsum(rng.normal(0, 0.01, (H + 1, 6)), axis=0)
    dist = PlannerConfig(eta=0.6).disturbance()
    return Bk, rc.increments(r, dist), rng.normal(0, 0.02, 6), PlannerConfig().weights(), dist


def test_time_varying_b_reduces_to_the_constant_one(model):
    """B(k) all equal: rollout_varying = solve_reference, evaluate_numpy (N, H, 6, 9) = (N, 6, 9),
    and the QP with B (H, 6, 9) = the QP with B (6, 9)."""
    from services.planner import riccati as rc
    from services.planner.constrained import solve_constrained

    Bk, d, e0, w, dist = _lq_case(model)
    H = len(d)
    same = np.repeat(Bk[:1], H, axis=0)
    u, e = rc.rollout_varying(same, d, e0, w)
    ref = rc.solve_reference(Bk[0], d, e0, w, dist)
    np.testing.assert_allclose(u, ref.u, atol=1e-10)
    np.testing.assert_allclose(e, ref.e, atol=1e-12)
    J4 = rc.evaluate_numpy(np.stack([same, Bk]), d, np.stack([e0, e0]), w, dist)
    J3 = rc.evaluate_numpy(Bk[:1], d, e0, w, dist)
    assert J4[0] == pytest.approx(J3[0], rel=1e-12) and J4[1] != pytest.approx(J3[0], rel=1e-6)
    a = solve_constrained(same, d, e0, w, dist, u_max=model.limits.u_max)
    b = solve_constrained(Bk[0], d, e0, w, dist, u_max=model.limits.u_max)
    np.testing.assert_allclose(a.u, b.u, atol=1e-9)
    # a varying B(k): the unconstrained QP's minimiser is the time-varying law along the mean path
    c = solve_constrained(Bk, d, e0, w, dist)
    np.testing.assert_allclose(c.u, rc.rollout_varying(Bk, d, e0, w)[0], atol=1e-8)


def test_qp_offset_rides_on_every_input(model):
    """With the pose control riding on each input, the QP keeps |u + u_offset| <= u_max and the
    joint path of u + u_offset within the limits; a zero offset is the plain QP."""
    from services.planner.constrained import joint_path, solve_constrained

    Bk, d, e0, w, dist = _lq_case(model, H=8, seed=13)
    lim = model.limits
    th = THETA0.copy()
    th[2] = lim.lower[2] + 0.02  # shoulder lift 0.02 rad from its limit
    off = np.zeros((8, 9))
    off[:, 3] = -0.6 * lim.u_max[3]  # the transition pushes it toward the limit
    sol = solve_constrained(Bk[0], d, e0 + np.array([0, 0, 0.1, 0, 0, 0]), w, dist, u_max=lim.u_max,
                            theta_bar=th, limits=lim, u_offset=off)
    assert sol.status == "optimal" and sol.active
    assert np.all(np.abs(sol.u + off) <= lim.u_max + 1e-9)
    path = joint_path(th, sol.u + off)
    assert np.all(model.within_limits(path, tol=1e-9))
    plain = solve_constrained(Bk[0], d, e0, w, dist, u_max=lim.u_max, theta_bar=THETA0, limits=lim)
    zero = solve_constrained(Bk[0], d, e0, w, dist, u_max=lim.u_max, theta_bar=THETA0, limits=lim,
                             u_offset=np.zeros((8, 9)))
    np.testing.assert_allclose(plain.u, zero.u, atol=1e-12)


def test_service_config_passes_the_variant_to_the_planner():
    """``darc planner --variant`` / ``darc up --variant``: PlannerServiceConfig.variant reaches
    PlannerConfig (tau and solver as that variant says), and a bad one is refused by name."""
    from services.planner.service import PlannerServiceConfig

    assert PlannerServiceConfig().planner() == PlannerConfig()
    paper = PlannerServiceConfig(variant="paper").planner()
    assert paper == PlannerConfig(variant="paper") and paper.tau == paper.dt and paper.solver == "closed_form"
    with pytest.raises(ValueError, match=r"^variant: expected one of \['darc', 'paper'\] but found 'nope'"):
        PlannerServiceConfig(variant="nope")


def test_lag_owed_equals_the_numpy_statements_it_replaced():
    """``fast.lag_owed`` (issue 17) computes lag_start's owed motion with the statements' own
    arithmetic: owed = u_prev[1:] - wrapped_delta(theta0, th_prev) / dt, max |owed| with numpy's
    NaN, and the base's ``u_prev[0] - (cos, sin)(phi_prev) @ (xy - xy_prev) / dt``, to the bit."""
    from services.planner.fast import lag_owed

    model = FetchModel()
    cont = np.ascontiguousarray(model.limits.continuous)
    rng = np.random.default_rng(5)
    for n in range(3000):
        th_prev = rng.uniform(-7, 7, 8)
        theta0 = th_prev + rng.normal(0, 10 ** rng.uniform(-12, 0), 8)
        xy_prev, u_prev = rng.normal(0, 3, 2), rng.normal(0, 1, 9)
        xy = xy_prev + rng.normal(0, 10 ** rng.uniform(-12, -1), 2)
        if n % 100 == 0:
            u_prev[rng.integers(1, 9)] = np.nan
        owed_ref = u_prev[1:] - model.wrapped_delta(theta0, th_prev) / 0.1
        moved = float(np.array([np.cos(th_prev[0]), np.sin(th_prev[0])]) @ (xy - xy_prev))
        owed = np.empty(8)
        worst, owed_v = lag_owed(theta0, xy, th_prev, xy_prev, u_prev, cont, 0.1, owed)
        assert np.array_equal(owed.view(np.int64), owed_ref.view(np.int64))
        ref_worst = np.abs(owed_ref).max()
        assert (np.isnan(worst) and np.isnan(ref_worst)) or worst == ref_worst
        assert owed_v == u_prev[0] - moved / 0.1


def test_lag_start_plans_from_the_motion_the_plant_still_owes():
    """lag_gain (darc 0.5, paper 0): after a plan at step k-1 that commanded u, a state short of
    theta(k-1) + dt u is moved on by gamma dt (u - achieved rate); the base likewise along its
    heading. A plant that executed u exactly (the kinematic one) owes nothing: the measured state
    comes back unchanged, bit for bit."""
    from services.simulator.plant import make_plant

    model = FetchModel()
    pl = Planner(PlannerConfig(method="NPO-HU"), model=model)
    assert pl.config.lag_gain == 0.5 and PlannerConfig(variant="paper").lag_gain == 0.0
    th_prev, xy_prev = np.array(THETA_GIVEN, dtype=float), np.array([0.2, -0.1])
    u = np.array([0.3, 0.2, 0.1, -0.1, 0.05, 0.0, 0.1, -0.05, 0.02])
    pl.step, pl.last = 5, (4, th_prev, xy_prev, u)
    # half the commanded motion done: half is owed
    dt = pl.config.dt
    th = th_prev + 0.5 * dt * u[1:]
    xy = xy_prev + 0.5 * dt * u[0] * np.array([np.cos(th_prev[0]), np.sin(th_prev[0])])
    th_hat, xy_hat = pl.lag_start(th, xy)
    np.testing.assert_allclose(th_hat, th + 0.5 * dt * 0.5 * u[1:], atol=1e-12)
    np.testing.assert_allclose(xy_hat, xy + 0.25 * dt * u[0] * np.array([np.cos(th[0]), np.sin(th[0])]), atol=1e-12)
    # not the step after the last plan: nothing changes
    pl.step = 7
    assert pl.lag_start(th, xy)[0] is th
    # the kinematic plant executed it: exactly the measured state
    plant = make_plant("kinematic", model, dt)
    s0 = plant.reset(np.array([0.2, -0.1, th_prev[0]]), th_prev[1:])
    s1 = plant.apply(u)
    pl.step, pl.last = 1, (0, s0.theta, s0.base[:2], u)
    th1, xy1 = s1.theta, s1.base[:2]
    got = pl.lag_start(th1, xy1)
    assert got[0] is th1 and got[1] is xy1
    with pytest.raises(DarcValueError, match=r"lag_gain: expected a value in \[0, 1\] but found 2"):
        PlannerConfig(lag_gain=2.0)
