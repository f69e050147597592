"""Disturbance-aware Riccati recursion (services.planner.riccati) and the constrained QP
(services.planner.constrained): closed forms, Monte Carlo, CasADi, evaluator agreement, inputs.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.domain.robot import NPOSE, NTHETA, NU, FetchModel, RobotLimits
from services.planner import riccati as rc
from services.planner.constrained import (
    ConstrainedSolution,
    joint_path,
    open_loop_cost,
    solve_constrained,
    variance_cost,
)

D = rc.D_DEFAULT


@pytest.fixture(scope="module")
def fetch() -> FetchModel:
    return FetchModel()


def _psd(rng, m=3, scale=0.02, rank=None):
    A = rng.normal(scale=scale, size=(m, rank or m))
    return A @ A.T


def _case(rng, H, q=10.0, b_scale=0.1, alpha_scale=0.01, sigma_scale=0.02, r_scale=0.03):
    """Random B (6, 9), r_tilde (H+1, 6), Disturbance, CostWeights(q I, I), e0 (6,)."""
    B = rng.normal(scale=b_scale, size=(NPOSE, NU))
    r_tilde = np.cumsum(rng.normal(scale=r_scale, size=(H + 1, NPOSE)), axis=0)
    dist = rc.Disturbance(alpha=rng.normal(scale=alpha_scale, size=3), Sigma=_psd(rng, scale=sigma_scale))
    weights = rc.CostWeights(Q=q * np.eye(NPOSE), R=np.eye(NU))
    e0 = rng.normal(scale=0.05, size=NPOSE)
    return B, r_tilde, dist, weights, e0


def _fetch_B(fetch, rng, dt=0.1, margin=0.3):
    th = fetch.random_theta(rng, 1, margin=margin)[0]
    _, J = fetch.fk_jacobian(th)
    return th, rc.input_matrix(th[:1], J[None], dt)[0]


# ============================================================================ closed form
def _decoupled(rng, H):
    """B = [diag(b) | 0]: every pose axis i is a scalar system driven by input i alone."""
    b = rng.uniform(0.05, 0.3, NPOSE)
    qd = rng.uniform(1.0, 50.0, NPOSE)
    rd = rng.uniform(0.5, 2.0, NU)
    B = np.hstack([np.diag(b), np.zeros((NPOSE, NU - NPOSE))])
    weights = rc.CostWeights(Q=np.diag(qd), R=np.diag(rd), kappa=0.0, w_theta=0.0)
    alpha = rng.normal(scale=0.05, size=3)
    Sigma = _psd(rng, scale=0.05)  # full (non-diagonal) covariance
    dist = rc.Disturbance(alpha=alpha, Sigma=Sigma)
    r_tilde = rng.normal(scale=0.1, size=(H + 1, NPOSE))
    e0 = rng.normal(scale=0.1, size=NPOSE)
    return b, qd, rd[:NPOSE], B, weights, dist, r_tilde, e0


def test_increments_by_hand():
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.3, size=(4, NPOSE))
    r[:, 5] = [3.0, 3.1, -3.1, -3.0]  # yaw crosses +-pi between k = 1 and 2: 6.2 wraps to 6.2 - 2 pi
    dist = rc.Disturbance(alpha=np.array([0.1, -0.2, 0.3]), Sigma=np.zeros((3, 3)))
    d = rc.increments(r, dist)
    assert d.shape == (3, NPOSE)
    expect = r[:-1] - r[1:]
    expect[:, 5] = [-0.1, 6.2 - 2 * np.pi, -0.1]
    expect[:, :3] -= [0.1, -0.2, 0.3]
    np.testing.assert_allclose(d, expect, atol=1e-12)


def test_closed_form_H1_by_hand():
    rng = np.random.default_rng(1)
    b, qd, rd, B, weights, dist, r_tilde, e0 = _decoupled(rng, 1)
    a = np.concatenate([dist.alpha, np.zeros(3)])  # D alpha
    S = np.concatenate([np.diag(dist.Sigma), np.zeros(3)])  # diag of D Sigma D'
    cH = 0.37
    d0 = r_tilde[0] - r_tilde[1] - a
    # scalar Riccati with p = P(1) = q, q(1) = 0:
    g = rd + b**2 * qd  # M per axis
    P0 = qd + qd - qd**2 * b**2 / g
    q0 = (1.0 - qd * b**2 / g) * (qd * d0)
    c0 = cH + np.sum(qd * d0**2 - b**2 * (qd * d0) ** 2 / g) + np.sum(S * qd)
    u0 = -b * qd * (e0 + d0) / g
    J = np.sum(P0 * e0**2) + 2 * np.sum(e0 * q0) + c0
    # the same J by direct minimisation of E[|e0|_Q^2 + |u|_R^2 + |e0 + B u + d0 - D(w - alpha)|_Q^2]
    x = e0 + d0
    J_direct = np.sum(qd * e0**2) + np.sum(qd * rd * x**2 / (rd + b**2 * qd)) + np.sum(S * qd) + cH
    assert J == pytest.approx(J_direct, rel=1e-13)

    sol = rc.solve_reference(B, rc.increments(r_tilde, dist), e0, weights, dist, cH=cH)
    np.testing.assert_allclose(sol.P[0], np.diag(P0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sol.P[1], np.diag(qd), rtol=1e-12, atol=0)
    np.testing.assert_allclose(sol.q[0], q0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sol.q[1], 0.0, atol=0)
    assert sol.c[0] == pytest.approx(c0, rel=1e-12)
    assert sol.c[1] == cH
    assert sol.J_star == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(sol.u[0, :NPOSE], u0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sol.u[0, NPOSE:], 0.0, atol=1e-14)
    np.testing.assert_allclose(sol.e[1], e0 + b * u0 + d0, rtol=1e-12, atol=1e-12)


def test_closed_form_H2_by_hand_including_paper_form():
    rng = np.random.default_rng(2)
    b, qd, rd, B, weights, dist, r_tilde, e0 = _decoupled(rng, 2)
    a = np.concatenate([dist.alpha, np.zeros(3)])
    S = np.concatenate([np.diag(dist.Sigma), np.zeros(3)])
    cH = 1.25
    d = r_tilde[:-1] - r_tilde[1:] - a  # (2, 6)
    # k = 1 (P(2) = Q, q(2) = 0, c(2) = cH)
    g1 = rd + b**2 * qd
    P1 = qd + qd * rd / g1
    q1 = rd * qd * d[1] / g1
    c1 = cH + np.sum(qd * d[1] ** 2 - b**2 * (qd * d[1]) ** 2 / g1) + np.sum(S * qd)
    # k = 0 (P(1) = P1, q(1) = q1, c(1) = c1)
    g0 = rd + b**2 * P1
    v0 = P1 * d[0] + q1
    P0 = qd + P1 * rd / g0
    q0 = rd * v0 / g0
    c0 = c1 + np.sum(P1 * d[0] ** 2 + 2 * d[0] * q1 - b**2 * v0**2 / g0) + np.sum(S * P1)
    J = np.sum(P0 * e0**2) + 2 * np.sum(e0 * q0) + c0
    u0 = -b * (P1 * (e0 + d[0]) + q1) / g0
    e1 = e0 + b * u0 + d[0]
    u1 = -b * (qd * (e1 + d[1])) / g1

    sol = rc.solve_reference(B, rc.increments(r_tilde, dist), e0, weights, dist, cH=cH)
    np.testing.assert_allclose(np.diagonal(sol.P, axis1=1, axis2=2), [P0, P1, qd], rtol=1e-12)
    np.testing.assert_allclose(sol.P - np.array([np.diag(p) for p in (P0, P1, qd)]), 0.0, atol=1e-12)
    np.testing.assert_allclose(sol.q, [q0, q1, np.zeros(6)], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sol.c, [c0, c1, cH], rtol=1e-12)
    assert sol.J_star == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(sol.u[:, :NPOSE], [u0, u1], rtol=1e-12, atol=1e-12)

    # the paper's printed (8c) adds alpha' D' P(k+1) D alpha at every step
    paper = rc.solve_reference(B, rc.increments(r_tilde, dist), e0, weights, dist, cH=cH, c_form="paper")
    extra = np.sum(a**2 * P1) + np.sum(a**2 * qd)
    assert paper.J_star - sol.J_star == pytest.approx(extra, rel=1e-9)
    assert extra > 1e-3  # the difference is material in this case
    np.testing.assert_allclose(paper.P, sol.P, atol=0)
    np.testing.assert_allclose(paper.q, sol.q, atol=0)


# ============================================================================ Monte Carlo
def _gains(B, sol, d, R):
    """Affine closed-loop law u(k) = K[k] e + k0[k] equal to control_law (vectorised)."""
    H = d.shape[0]
    K = np.empty((H, NU, NPOSE))
    k0 = np.empty((H, NU))
    for k in range(H):
        Pn, qn = sol.P[k + 1], sol.q[k + 1]
        M = R + B.T @ Pn @ B
        K[k] = -np.linalg.solve(M, B.T @ Pn)
        k0[k] = -np.linalg.solve(M, B.T @ (Pn @ d[k] + qn))
    return K, k0


def _sqrt_psd(S):
    lam, V = np.linalg.eigh(S)
    return V * np.sqrt(np.clip(lam, 0.0, None))


def _simulate(rng, B, r_tilde, dist, weights, e0, cH, n=20000, sol=None, u_open=None):
    """Realised costs of n rollouts of e(k+1) = e + B u + r~(k) - r~(k+1) - D w, w ~ N(alpha, Sigma).

    Closed loop (u from the Riccati law of ``sol``) unless ``u_open`` (H, 9) is given.
    """
    H = r_tilde.shape[0] - 1
    Q, R = weights.Q, weights.R
    L = _sqrt_psd(dist.Sigma)
    d = rc.increments(r_tilde, dist)
    if u_open is None:
        K, k0 = _gains(B, sol, d, R)
    e = np.tile(e0, (n, 1))
    cost = np.full(n, float(cH))
    for k in range(H):
        cost += np.einsum("ni,ij,nj->n", e, Q, e)
        if u_open is None:
            u = e @ K[k].T + k0[k]
            if k == 0 or k == H - 1:  # the vectorised law is the library's control_law
                for i in (0, 1, n - 1):
                    np.testing.assert_allclose(u[i], rc.control_law(B, sol.P[k + 1], sol.q[k + 1], e[i], d[k], R), rtol=1e-10, atol=1e-13)
        else:
            u = np.broadcast_to(u_open[k], (n, NU))
        cost += np.einsum("ni,ij,nj->n", u, R, u)
        w = dist.alpha + rng.standard_normal((n, 3)) @ L.T
        e = e + u @ B.T + (r_tilde[k] - r_tilde[k + 1]) - w @ dist.D.T
    cost += np.einsum("ni,ij,nj->n", e, Q, e)
    return cost


MC_CASES = [  # (seed, H, q)
    (101, 1, 10.0),
    (102, 4, 10.0),
    (103, 8, 1500.0),
    (104, 8, 1.0),
    (105, 12, 50.0),
]


@pytest.mark.parametrize("seed,H,q", MC_CASES)
def test_monte_carlo_closed_loop_mean_equals_J_star(seed, H, q):
    rng = np.random.default_rng(seed)
    B, r_tilde, dist, weights, e0 = _case(rng, H, q=q)
    cH = 0.5
    d = rc.increments(r_tilde, dist)
    sol = rc.solve_reference(B, d, e0, weights, dist, cH=cH)
    cost = _simulate(rng, B, r_tilde, dist, weights, e0, cH, sol=sol)
    mean, se = cost.mean(), cost.std(ddof=1) / np.sqrt(len(cost))
    assert se > 0
    assert abs(mean - sol.J_star) < 3 * se, f"mean {mean:.6g} vs J* {sol.J_star:.6g}, se {se:.3g}"


@pytest.mark.parametrize("seed,H", [(201, 4), (202, 8)])
def test_monte_carlo_paper_c_form_is_biased_when_alpha_nonzero(seed, H):
    rng = np.random.default_rng(seed)
    B, r_tilde, _, weights, e0 = _case(rng, H, q=20.0)
    dist = rc.Disturbance(alpha=np.array([0.03, -0.04, 0.02]), Sigma=_psd(rng, scale=0.01))
    d = rc.increments(r_tilde, dist)
    exact = rc.solve_reference(B, d, e0, weights, dist)
    paper = rc.solve_reference(B, d, e0, weights, dist, c_form="paper")
    cost = _simulate(rng, B, r_tilde, dist, weights, e0, 0.0, sol=exact)
    mean, se = cost.mean(), cost.std(ddof=1) / np.sqrt(len(cost))
    assert abs(mean - exact.J_star) < 3 * se
    assert abs(mean - paper.J_star) > 3 * se, "the paper's (8c) should disagree with Monte Carlo"
    # the bias is exactly sum_k alpha' D' P(k+1) D alpha
    Da = dist.D @ dist.alpha
    assert paper.J_star - exact.J_star == pytest.approx(sum(Da @ P @ Da for P in exact.P[1:]), rel=1e-9)


def test_paper_c_form_equals_exact_when_alpha_zero():
    rng = np.random.default_rng(203)
    B, r_tilde, _, weights, e0 = _case(rng, 8)
    dist = rc.Disturbance(alpha=np.zeros(3), Sigma=_psd(rng))
    d = rc.increments(r_tilde, dist)
    exact = rc.solve_reference(B, d, e0, weights, dist, cH=0.2)
    paper = rc.solve_reference(B, d, e0, weights, dist, cH=0.2, c_form="paper")
    np.testing.assert_allclose(paper.c, exact.c, rtol=1e-12, atol=1e-14)
    assert paper.J_star == pytest.approx(exact.J_star, rel=1e-12)


def test_monte_carlo_open_loop_cost_of_constrained_qp_and_feedback_gain():
    """solve_constrained reports the open-loop expected cost, which exceeds J* when Sigma != 0."""
    rng = np.random.default_rng(301)
    H = 6
    B, r_tilde, _, weights, e0 = _case(rng, H, q=30.0)
    dist = rc.Disturbance(alpha=np.array([0.01, 0.0, -0.01]), Sigma=_psd(rng, scale=0.03))
    d = rc.increments(r_tilde, dist)
    ref = rc.solve_reference(B, d, e0, weights, dist, cH=0.1)
    sol = solve_constrained(B, d, e0, weights, dist, cH=0.1)
    np.testing.assert_allclose(sol.u, ref.u, atol=1e-6)  # same minimiser for every Sigma
    cost = _simulate(rng, B, r_tilde, dist, weights, e0, 0.1, u_open=sol.u)
    mean, se = cost.mean(), cost.std(ddof=1) / np.sqrt(len(cost))
    assert abs(mean - sol.cost) < 3 * se
    # exact gap: sum_k Tr(D Sigma D' ((H - k) Q - P(k+1))) > 0
    DSD = dist.D @ dist.Sigma @ dist.D.T
    gap = sum(np.sum(DSD * ((H - k) * weights.Q - ref.P[k + 1])) for k in range(H))
    assert gap > 1e-3
    assert sol.cost - ref.J_star == pytest.approx(gap, rel=1e-6)


# ============================================================================ CasADi QP
@pytest.mark.parametrize("H", [1, 4, 8, 24])
def test_qp_unconstrained_equals_closed_form_sigma_zero(fetch, H):
    rng = np.random.default_rng(400 + H)
    th, B = _fetch_B(fetch, rng)
    weights = rc.CostWeights.paper()
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.zeros((3, 3)))
    r_tilde = np.cumsum(rng.normal(scale=0.02, size=(H + 1, NPOSE)), axis=0)
    d = rc.increments(r_tilde, dist)
    e0 = rng.normal(scale=0.02, size=NPOSE)
    ref = rc.solve_reference(B, d, e0, weights, dist, cH=0.7)
    sol = solve_constrained(B, d, e0, weights, dist, cH=0.7)
    assert isinstance(sol, ConstrainedSolution)
    assert sol.status == "optimal"
    assert sol.u.shape == (H, NU)
    assert not sol.active
    np.testing.assert_allclose(sol.u, ref.u, atol=1e-6, rtol=0)
    assert abs(sol.cost - ref.J_star) <= 1e-6 * max(1.0, abs(ref.J_star))
    assert sol.cost == pytest.approx(open_loop_cost(B, d, e0, ref.u, weights, dist, 0.7), rel=1e-12)
    assert variance_cost(H, weights, dist) == 0.0


def test_qp_random_B_matches_closed_form_with_every_solver():
    rng = np.random.default_rng(410)
    B, r_tilde, _, weights, e0 = _case(rng, 5, q=100.0)
    dist = rc.Disturbance(alpha=np.array([0.02, 0.01, -0.03]), Sigma=np.zeros((3, 3)))
    d = rc.increments(r_tilde, dist)
    ref = rc.solve_reference(B, d, e0, weights, dist)
    for solver in ("daqp", "casadi-daqp", "qpoases"):
        sol = solve_constrained(B, d, e0, weights, dist, solver=solver)
        assert sol.status == "optimal", solver
        np.testing.assert_allclose(sol.u, ref.u, atol=1e-6)
        assert sol.cost == pytest.approx(ref.J_star, rel=1e-6)


def _loose_limits():
    return RobotLimits(
        lower=np.full(NTHETA, -100.0), upper=np.full(NTHETA, 100.0),
        continuous=np.array([True] + [False] * 7), u_max=np.full(NU, 1e3),
    )


def test_qp_with_inactive_limits_equals_closed_form(fetch):
    rng = np.random.default_rng(420)
    H = 8
    th, B = _fetch_B(fetch, rng)
    weights = rc.CostWeights.paper()
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.zeros((3, 3)))
    r_tilde = np.cumsum(rng.normal(scale=0.01, size=(H + 1, NPOSE)), axis=0)
    d = rc.increments(r_tilde, dist)
    e0 = rng.normal(scale=0.01, size=NPOSE)
    ref = rc.solve_reference(B, d, e0, weights, dist)
    lim = _loose_limits()
    sol = solve_constrained(B, d, e0, weights, dist, u_max=lim.u_max, theta_bar=th, limits=lim)
    assert sol.status == "optimal" and not sol.active
    np.testing.assert_allclose(sol.u, ref.u, atol=1e-6)
    assert sol.cost == pytest.approx(ref.J_star, rel=1e-6)
    # the robot's own limits, loosened 100x in velocity, are inactive too for this small error
    sol2 = solve_constrained(B, d, e0, weights, dist, u_max=100 * fetch.limits.u_max, theta_bar=th, limits=fetch.limits)
    assert np.abs(ref.u).max() < 100 * fetch.limits.u_max.min()
    assert fetch.within_limits(joint_path(th, ref.u)).all()  # the closed form stays within joint limits
    assert sol2.status == "optimal" and not sol2.active
    np.testing.assert_allclose(sol2.u, ref.u, atol=1e-6)


def _kkt_box(B, d, e0, weights, dist, u, ub, h=1e-4):
    """Gradient of the open-loop cost by central differences (exact for a quadratic)."""
    x = u.reshape(-1)
    grad = np.empty_like(x)
    for i in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        grad[i] = (open_loop_cost(B, d, e0, xp.reshape(u.shape), weights, dist)
                   - open_loop_cost(B, d, e0, xm.reshape(u.shape), weights, dist)) / (2 * h)
    return x, grad, np.tile(ub, u.shape[0])


def test_qp_tight_velocity_box_is_respected_and_optimal(fetch):
    rng = np.random.default_rng(430)
    H = 6
    th, B = _fetch_B(fetch, rng)
    weights = rc.CostWeights.paper()
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.diag([0.011, 0.02, 0.013]) ** 2)
    r_tilde = np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0)
    d = rc.increments(r_tilde, dist)
    e0 = rng.normal(scale=0.1, size=NPOSE)
    ref = rc.solve_reference(B, d, e0, weights, dist)
    u_max = 0.05 * fetch.limits.u_max
    assert np.any(np.abs(ref.u) > u_max)  # the unconstrained optimum violates the box
    sol = solve_constrained(B, d, e0, weights, dist, u_max=u_max)
    assert sol.status == "optimal"
    assert sol.active
    assert np.all(np.abs(sol.u) <= u_max + 1e-8)
    assert sol.cost > open_loop_cost(B, d, e0, ref.u, weights, dist) - 1e-9
    # KKT for a box: zero gradient inside, gradient pointing outward at an active bound
    x, grad, ub = _kkt_box(B, d, e0, weights, dist, sol.u, u_max)
    at_up, at_lo = x >= ub - 1e-9, x <= -ub + 1e-9
    free = ~(at_up | at_lo)
    scale = np.abs(grad).max()
    assert np.abs(grad[free]).max() < 1e-6 * scale
    assert np.all(grad[at_up] <= 1e-6 * scale) and np.all(grad[at_lo] >= -1e-6 * scale)
    assert at_up.any() or at_lo.any()


def test_qp_tight_joint_limits_are_respected(fetch):
    rng = np.random.default_rng(440)
    H = 8
    th, B = _fetch_B(fetch, rng)
    weights = rc.CostWeights.paper()
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.zeros((3, 3)))
    r_tilde = np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0)
    d = rc.increments(r_tilde, dist)
    e0 = rng.normal(scale=0.1, size=NPOSE)
    ref = rc.solve_reference(B, d, e0, weights, dist)
    cont = fetch.limits.continuous
    # a +-0.01 rad window around theta_bar for every joint; continuous joints must be ignored
    lim = RobotLimits(lower=th - 0.01, upper=th + 0.01, continuous=cont, u_max=fetch.limits.u_max)
    path_ref = joint_path(th, ref.u)
    bounded = ~cont
    assert np.any(np.abs(path_ref[:, bounded] - th[bounded]) > 0.01)  # unconstrained would violate
    sol = solve_constrained(B, d, e0, weights, dist, theta_bar=th, limits=lim)
    assert sol.status == "optimal" and sol.active
    path = joint_path(th, sol.u)
    assert path.shape == (H + 1, NTHETA)
    assert np.all(path[:, bounded] >= lim.lower[bounded] - 1e-8)
    assert np.all(path[:, bounded] <= lim.upper[bounded] + 1e-8)
    # continuous joints (phi, the roll joints) are not limited: here they leave the window
    assert np.any(np.abs(path[:, cont] - th[cont]) > 0.01 + 1e-6)
    # with the robot's real limits and the velocity box together
    th2 = fetch.limits.upper.copy()
    th2[cont] = 0.0
    th2[bounded] -= 0.005  # 5 mrad below every upper limit
    _, J = fetch.fk_jacobian(th2)
    B2 = rc.input_matrix(th2[:1], J[None], 0.1)[0]
    sol2 = solve_constrained(B2, d, e0, weights, dist, u_max=fetch.limits.u_max, theta_bar=th2, limits=fetch.limits)
    assert sol2.status == "optimal"
    p2 = joint_path(th2, sol2.u)
    assert np.all(p2[:, bounded] <= fetch.limits.upper[bounded] + 1e-8)
    assert np.all(p2[:, bounded] >= fetch.limits.lower[bounded] - 1e-8)
    assert np.all(np.abs(sol2.u) <= fetch.limits.u_max + 1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_qp_daqp_binding_equals_casadi_daqp_with_active_limits(fetch, seed):
    """The control path's solver (DAQP's own binding) and DAQP behind casadi.conic give the same
    minimiser when box and joint rows are active (a pose transition riding on the inputs, the
    robot 5 mrad from its upper limits); the active set is non-empty, so the case can fail."""
    rng = np.random.default_rng(450 + seed)
    H = 8
    weights = rc.CostWeights.paper()
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.eye(3) * 1e-5)
    cont, bounded = fetch.limits.continuous, ~fetch.limits.continuous
    th = fetch.limits.upper.copy()
    th[cont] = rng.uniform(-np.pi, np.pi, size=int(cont.sum()))
    th[bounded] -= 0.005
    _, J = fetch.fk_jacobian(th)
    B = rc.input_matrix(th[:1], J[None], 0.1)[0]
    d = rc.increments(np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0), dist)
    e0 = rng.normal(scale=0.1, size=NPOSE)
    off = np.zeros((H, NU))
    off[:, 1:] = rng.uniform(-0.2, 0.2, size=NTHETA) * fetch.limits.u_max[1:] * 0.5 ** np.arange(H)[:, None]
    kw = dict(u_max=fetch.limits.u_max, theta_bar=th, limits=fetch.limits, u_offset=off)
    a = solve_constrained(B, d, e0, weights, dist, cH=0.2, solver="daqp", **kw)
    b = solve_constrained(B, d, e0, weights, dist, cH=0.2, solver="casadi-daqp", **kw)
    assert a.status == b.status == "optimal"
    assert a.active and b.active
    np.testing.assert_allclose(a.u, b.u, atol=1e-9, rtol=0)
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    path = joint_path(th, a.u + off)
    assert np.all(path[:, bounded] <= fetch.limits.upper[bounded] + 1e-8)
    assert np.all(np.abs(a.u + off) <= fetch.limits.u_max + 1e-8)


def test_qp_bad_input():
    rng = np.random.default_rng(450)
    B, r_tilde, dist, weights, e0 = _case(rng, 3)
    d = rc.increments(r_tilde, dist)
    th = np.zeros(NTHETA)
    lim = _loose_limits()
    cases = [
        ("B", dict(B=B[:, :8])),
        ("d", dict(d=d[:, :5])),
        ("e0", dict(e0=np.full(6, np.nan))),
        ("H", dict(d=np.zeros((0, NPOSE)))),
        ("u_max", dict(u_max=-np.ones(NU))),
        ("u_max", dict(u_max=np.ones(8))),
        ("limits", dict(theta_bar=th)),
        ("theta_bar", dict(limits=lim)),
        ("theta_bar", dict(theta_bar=np.full(NTHETA, 200.0), limits=lim)),
        ("dt", dict(dt=0.0, theta_bar=th, limits=lim)),
        ("solver", dict(solver="nope")),
    ]
    for name, kw in cases:
        args = dict(B=B, d=d, e0=e0, weights=weights, dist=dist) | kw
        with pytest.raises(ValueError) as exc:
            solve_constrained(**args)
        msg = str(exc.value)
        assert msg.startswith(name + ":") and "expected" in msg and "found" in msg, (name, msg)


# ============================================================================ agreement
def _batch(rng, N, H, q=1500.0):
    B = rng.normal(scale=0.1, size=(N, NPOSE, NU))
    d = rng.normal(scale=0.02, size=(H, NPOSE))
    e0 = rng.normal(scale=0.05, size=(N, NPOSE))
    cH = rng.uniform(0, 2, N)
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.diag([0.011, 0.02, 0.013]) ** 2)
    return B, d, e0, cH, rc.CostWeights.paper(q), dist


@pytest.mark.parametrize("N", [1, 7, 20])
@pytest.mark.parametrize("H", [1, 4, 8, 24])
def test_evaluators_agree_with_reference(N, H):
    rng = np.random.default_rng(1000 * N + H)
    B, d, e0, cH, weights, dist = _batch(rng, N, H)
    ref = np.array([rc.solve_reference(B[n], d, e0[n], weights, dist, cH=cH[n]).J_star for n in range(N)])
    Jn = rc.evaluate_numpy(B, d, e0, weights, dist, cH=cH)
    Jc = rc.evaluate_compiled(B, d, e0, weights, dist, cH=cH)
    assert Jn.shape == Jc.shape == (N,)
    np.testing.assert_allclose(Jn, ref, rtol=1e-9, atol=0)
    np.testing.assert_allclose(Jc, ref, rtol=1e-9, atol=0)
    # broadcast forms: one e0 (6,), scalar cH
    ref0 = np.array([rc.solve_reference(B[n], d, e0[0], weights, dist, cH=0.3).J_star for n in range(N)])
    np.testing.assert_allclose(rc.evaluate_compiled(B, d, e0[0], weights, dist, cH=0.3), ref0, rtol=1e-9, atol=0)
    np.testing.assert_allclose(rc.evaluate_numpy(B, d, e0[0], weights, dist, cH=0.3), ref0, rtol=1e-9, atol=0)


def test_evaluators_agree_on_fetch_candidates(fetch):
    rng = np.random.default_rng(77)
    th = fetch.random_theta(rng, 20, margin=0.2)
    _, J = fetch.fk_jacobian(th)
    B = rc.input_matrix(th[:, 0], J, 0.1)
    H = 8
    r_tilde = np.cumsum(rng.normal(scale=0.01, size=(H + 1, NPOSE)), axis=0)
    dist = rc.Disturbance(alpha=np.array([0.0035, 0.0055, 0.0027]), Sigma=np.diag([0.011, 0.02, 0.013]) ** 2)
    d = rc.increments(r_tilde, dist)
    weights = rc.CostWeights.paper()
    e0 = rng.normal(scale=0.01, size=NPOSE)
    ref = np.array([rc.solve_reference(b, d, e0, weights, dist).J_star for b in B])
    np.testing.assert_allclose(rc.evaluate_compiled(B, d, e0, weights, dist), ref, rtol=1e-9)
    np.testing.assert_allclose(rc.evaluate_numpy(B, d, e0, weights, dist), ref, rtol=1e-9)
    assert np.ptp(ref) > 1e-3 * ref.mean()  # candidates do differ, so the argmin is meaningful
    assert np.argmin(rc.evaluate_compiled(B, d, e0, weights, dist)) == np.argmin(ref)


@st.composite
def _problems(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    N = draw(st.integers(1, 6))
    H = draw(st.integers(1, 12))
    b_scale = draw(st.floats(1e-3, 0.5))
    q = draw(st.lists(st.floats(0.0, 2000.0), min_size=NPOSE, max_size=NPOSE))
    r_min = draw(st.floats(0.05, 5.0))
    r_offdiag = draw(st.floats(0.0, 1.0))
    alpha_scale = draw(st.floats(0.0, 0.05))
    sigma_scale = draw(st.floats(0.0, 0.05))
    zero_B = draw(st.booleans())
    rng = np.random.default_rng(seed)
    B = rng.normal(scale=b_scale, size=(N, NPOSE, NU))
    if zero_B:
        B[0] = 0.0  # no control authority at all for one candidate
    A = rng.normal(size=(NU, NU))
    R = r_min * np.eye(NU) + r_offdiag * (A @ A.T) / NU
    Qm = np.diag(q)
    Vq = np.linalg.qr(rng.normal(size=(NPOSE, NPOSE)))[0]
    if draw(st.booleans()):
        Qm = Vq @ Qm @ Vq.T  # non-diagonal Q
        Qm = 0.5 * (Qm + Qm.T)
    weights = rc.CostWeights(Q=Qm, R=R)
    dist = rc.Disturbance(alpha=rng.normal(scale=alpha_scale, size=3), Sigma=_psd(rng, scale=sigma_scale))
    r_tilde = np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0)
    e0 = rng.normal(scale=0.1, size=(N, NPOSE))
    cH = rng.uniform(0, 1, N)
    return B, rc.increments(r_tilde, dist), e0, cH, weights, dist


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_problems())
def test_property_evaluators_agree(problem):
    B, d, e0, cH, weights, dist = problem
    ref = np.array([rc.solve_reference(B[n], d, e0[n], weights, dist, cH=cH[n]).J_star for n in range(len(B))])
    assert np.all(ref >= -1e-9 * (1 + np.abs(ref)))  # an expected cost of squares is not negative
    np.testing.assert_allclose(rc.evaluate_numpy(B, d, e0, weights, dist, cH=cH), ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rc.evaluate_compiled(B, d, e0, weights, dist, cH=cH), ref, rtol=1e-9, atol=1e-12)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_problems())
def test_property_qp_matches_reference(problem):
    B, d, e0, cH, weights, dist = problem
    ref = rc.solve_reference(B[0], d, e0[0], weights, dist, cH=cH[0])
    sol = solve_constrained(B[0], d, e0[0], weights, dist, cH=cH[0])
    assert sol.status == "optimal"
    scale_u = max(1.0, np.abs(ref.u).max())
    np.testing.assert_allclose(sol.u, ref.u, atol=1e-6 * scale_u)
    # open-loop cost >= closed-loop J*, equal when Sigma = 0 (or H = 1)
    assert sol.cost >= ref.J_star - 1e-6 * max(1.0, abs(ref.J_star))


# ============================================================================ bad input
def _assert_names(exc, name):
    msg = str(exc.value)
    assert msg.startswith(name + ":"), msg
    assert "expected" in msg and "found" in msg, msg


GOOD_Q, GOOD_R = np.eye(NPOSE), np.eye(NU)


@pytest.mark.parametrize(
    "name,Q,R",
    [
        ("R", GOOD_Q, np.diag([1.0] * 8 + [0.0])),  # singular
        ("R", GOOD_Q, -np.eye(NU)),
        ("R", GOOD_Q, np.eye(NU) + np.triu(np.ones((NU, NU)), 1)),  # not symmetric
        ("R", GOOD_Q, np.eye(8)),
        ("R", GOOD_Q, np.diag([1.0] * 8 + [np.nan])),
        ("Q", np.diag([1.0] * 5 + [-1e-3]), GOOD_R),  # a negative eigenvalue
        ("Q", np.eye(5), GOOD_R),
        ("Q", np.diag([1.0] * 5 + [np.inf]), GOOD_R),
    ],
)
def test_bad_weights(name, Q, R):
    with pytest.raises(ValueError) as exc:
        rc.CostWeights(Q=Q, R=R)
    _assert_names(exc, name)


def test_bad_weight_scalars_and_disturbance():
    for kw, name in ((dict(kappa=-1.0), "kappa"), (dict(w_theta=np.nan), "w_theta")):
        with pytest.raises(ValueError) as exc:
            rc.CostWeights(Q=GOOD_Q, R=GOOD_R, **kw)
        _assert_names(exc, name)
    bad = [
        ("alpha", dict(alpha=np.zeros(2), Sigma=np.zeros((3, 3)))),
        ("alpha", dict(alpha=np.array([0.0, np.nan, 0.0]), Sigma=np.zeros((3, 3)))),
        ("Sigma", dict(alpha=np.zeros(3), Sigma=-np.eye(3))),
        ("Sigma", dict(alpha=np.zeros(3), Sigma=np.eye(2))),
        ("D", dict(alpha=np.zeros(3), Sigma=np.zeros((3, 3)), D=np.zeros((5, 3)))),
    ]
    for name, kw in bad:
        with pytest.raises(ValueError) as exc:
            rc.Disturbance(**kw)
        _assert_names(exc, name)


@pytest.mark.parametrize("H", [0, -1, 2.5, True, "3"])
def test_check_horizon_rejects(H):
    with pytest.raises(ValueError) as exc:
        rc.check_horizon(H)
    _assert_names(exc, "H")


def test_check_horizon_accepts():
    assert rc.check_horizon(1) == 1 and rc.check_horizon(np.int64(8)) == 8


def test_bad_arrays_for_recursions():
    rng = np.random.default_rng(9)
    B, r_tilde, dist, weights, e0 = _case(rng, 4)
    d = rc.increments(r_tilde, dist)
    Bn = np.stack([B, B])
    nanB = B.copy()
    nanB[2, 3] = np.nan
    infd = d.copy()
    infd[1, 0] = np.inf
    ref_cases = [
        ("B", dict(B=B[:, :8])),
        ("B", dict(B=B.T)),
        ("B", dict(B=nanB)),
        ("d", dict(d=d[:, :5])),
        ("d", dict(d=infd)),
        ("e0", dict(e0=e0[:5])),
        ("H", dict(d=np.zeros((0, NPOSE)))),
        ("c_form", dict(c_form="printed")),
    ]
    for name, kw in ref_cases:
        args = dict(B=B, d=d, e0=e0, weights=weights, dist=dist) | kw
        with pytest.raises(ValueError) as exc:
            rc.solve_reference(**args)
        _assert_names(exc, name)
    batch_cases = [
        ("B", dict(B=B)),  # (6, 9): a batch is (N, 6, 9)
        ("B", dict(B=np.zeros((0, NPOSE, NU)))),
        ("B", dict(B=np.stack([nanB, B]))),
        ("e0", dict(e0=np.zeros((3, NPOSE)))),
        ("cH", dict(cH=np.zeros(3))),
        ("cH", dict(cH=np.array([0.0, np.nan]))),
        ("d", dict(d=d[:, :4])),
        ("H", dict(d=np.zeros((0, NPOSE)))),
    ]
    for fn in (rc.evaluate_numpy, rc.evaluate_compiled):
        for name, kw in batch_cases:
            args = dict(B=Bn, d=d, e0=e0, weights=weights, dist=dist) | kw
            with pytest.raises(ValueError) as exc:
                fn(**args)
            _assert_names(exc, name)


@pytest.mark.parametrize("r", [np.zeros((1, NPOSE)), np.zeros((0, NPOSE)), np.zeros((5, 5)), np.zeros(6)])
def test_bad_r_tilde(r):
    with pytest.raises(ValueError) as exc:
        rc.increments(r, rc.Disturbance.none())
    _assert_names(exc, "r_tilde")
    if r.ndim == 2 and r.shape[1] == NPOSE:
        assert "H >= 1" in str(exc.value)


@pytest.mark.parametrize("H", [1, 3, 8, 24])
def test_compiled_rollout_equals_reference(H):
    from services.planner.riccati import rollout_compiled

    rng = np.random.default_rng(100 + H)
    B = rng.normal(0, 0.1, (6, 9))
    d = rng.normal(0, 0.02, (H, 6))
    e0 = rng.normal(0, 0.05, 6)
    A = rng.normal(size=(9, 9))
    w = rc.CostWeights(Q=np.diag(rng.uniform(100, 2000, 6)), R=A @ A.T + np.eye(9))
    dist = rc.Disturbance(alpha=rng.normal(0, 0.005, 3), Sigma=np.diag(rng.uniform(0, 1e-4, 3)))
    ref = rc.solve_reference(B, d, e0, w, dist, 0.0)
    u, e = rollout_compiled(B, d, e0, w)
    np.testing.assert_allclose(u, ref.u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(e, ref.e, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("H", [1, 4, 8])
def test_condensed_hessian_equals_the_kronecker_form_to_the_bit(H):
    """services.planner.constrained._condensed builds 2 kron(weight, B'QB) + 2 kron(I_H, R)
    without np.kron: the same array, element for element."""
    from services.planner.constrained import _condensed

    rng = np.random.default_rng(H)
    B = rng.normal(size=(6, 9))
    Q = np.diag(rng.uniform(100.0, 2000.0, 6))
    R = np.diag(rng.uniform(0.1, 2.0, 9)) + 0.01 * np.ones((9, 9))
    d, e0 = rng.normal(0, 0.01, (H, 6)), rng.normal(0, 0.01, 6)
    Hm, g = _condensed(B, d, e0, Q, R)
    idx = np.arange(H)
    want = 2.0 * np.kron(H - np.maximum.outer(idx, idx), B.T @ Q @ B) + 2.0 * np.kron(np.eye(H), R)
    assert Hm.shape == want.shape == (9 * H, 9 * H) and np.array_equal(Hm, want)


def test_the_planner_solves_its_qp_without_the_cost_it_does_not_use():
    """with_cost=False leaves the solution as it is and the cost nan."""
    from services.planner.constrained import solve_constrained
    from services.domain.cost import CostWeights
    from services.domain.human import Disturbance

    rng = np.random.default_rng(3)
    B, d, e0 = rng.normal(size=(6, 9)), rng.normal(0, 0.05, (4, 6)), rng.normal(0, 0.05, 6)
    w = CostWeights(Q=1500.0 * np.eye(6), R=np.eye(9), kappa=0.0, w_theta=0.0)
    u_max = np.full(9, 0.05)  # tight: the box binds
    a = solve_constrained(B, d, e0, w, Disturbance.none(), u_max=u_max)
    b = solve_constrained(B, d, e0, w, Disturbance.none(), u_max=u_max, with_cost=False)
    assert a.active and np.array_equal(a.u, b.u) and np.isfinite(a.cost) and np.isnan(b.cost)
