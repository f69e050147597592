"""Tests for the mutants that survived `make mutants` after tests/test_mutant_guards.py (issue 21).

Each test names the mutmut mutants it kills (``riccati.evaluate_numpy 20`` is
``services.planner.riccati.x_evaluate_numpy__mutmut_20``) and checks the code against an
independent reference where there is one: a brute-force least-squares solution of the LQ
problem, a finite difference of the kinematics, a joint-by-joint loop over the limits, the
contract's documented bounds. They run in `make test` and in `make mutants`.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.domain.robot import NPOSE, NTHETA, NU, FetchModel
from services.domain.scenario import THETA_GIVEN
from services.planner import riccati as rc

GIVEN = np.array(THETA_GIVEN, dtype=float)


@pytest.fixture(scope="module")
def model() -> FetchModel:
    return FetchModel()


# ============================================================================ Theorem 1, one B(k) per step
def _brute_force_lq(B: np.ndarray, d: np.ndarray, e0: np.ndarray, Q: np.ndarray, R: np.ndarray, cH: float):
    """min over u(0..H-1) of sum_{k=0}^{H} e(k)' Q e(k) + sum_k u(k)' R u(k) + cH with
    e(k+1) = e(k) + B(k) u(k) + d(k), solved as one least-squares problem in the stacked u.
    B : (H, 6, 9), d : (H, 6) -> (J, u (H, 9))."""
    H = d.shape[0]
    G = np.zeros((H + 1, NPOSE, H * NU))  # e(k) = a(k) + G(k) U
    a = np.zeros((H + 1, NPOSE))
    a[0] = e0
    for k in range(H):
        G[k + 1] = G[k]
        G[k + 1][:, k * NU:(k + 1) * NU] = B[k]
        a[k + 1] = a[k] + d[k]
    A = np.kron(np.eye(H), R) + sum(G[k].T @ Q @ G[k] for k in range(H + 1))
    b = sum(G[k].T @ Q @ a[k] for k in range(H + 1))
    U = -np.linalg.solve(A, b)
    e = a + G @ U
    J = sum(e[k] @ Q @ e[k] for k in range(H + 1)) + U @ np.kron(np.eye(H), R) @ U + cH
    return float(J), U.reshape(H, NU)


def test_evaluate_numpy_with_one_B_per_step_equals_the_brute_force_lq_solution():
    """Kills riccati.evaluate_numpy 20, 53, 56 (the (N, H, 6, 9) form of B not recognised, or
    B(k) not taken per step). Without noise (Sigma = 0) the expected cost is the deterministic
    LQ optimum, which a stacked least-squares solve gives independently of the recursion; the
    rollout's u*(0:H-1) is its minimiser."""
    rng = np.random.default_rng(21)
    N, H = 3, 5
    B = rng.normal(scale=0.3, size=(N, H, NPOSE, NU))
    r_tilde = np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0)
    dist = rc.Disturbance(alpha=np.array([0.02, -0.01, 0.03]), Sigma=np.zeros((3, 3)))
    d = rc.increments(r_tilde, dist)
    e0 = rng.normal(scale=0.1, size=(N, NPOSE))
    cH = np.array([0.0, 0.5, 2.0])
    weights = rc.CostWeights(Q=np.diag(rng.uniform(1.0, 20.0, NPOSE)), R=np.diag(rng.uniform(0.5, 2.0, NU)))
    J = rc.evaluate_numpy(B, d, e0, weights, dist, cH=cH)
    assert J.shape == (N,)
    for n in range(N):
        J_ref, u_ref = _brute_force_lq(B[n], d, e0[n], weights.Q, weights.R, cH[n])
        assert J[n] == pytest.approx(J_ref, rel=1e-9)
        u, _ = rc.rollout_varying(B[n], d, e0[n], weights)
        np.testing.assert_allclose(u, u_ref, rtol=1e-7, atol=1e-12)
    # every B(k) different matters: the first B alone gives other costs
    assert not np.allclose(rc.evaluate_numpy(B[:, 0], d, e0, weights, dist, cH=cH), J, rtol=1e-6)


def test_evaluate_numpy_with_equal_B_per_step_is_the_constant_B_solution_under_noise():
    """Kills riccati.evaluate_numpy 20, 53, 56 with noise (Sigma != 0): H copies of B(k) = B
    give solve_reference's J* for B, including the trace terms."""
    rng = np.random.default_rng(22)
    N, H = 2, 4
    B3 = rng.normal(scale=0.3, size=(N, NPOSE, NU))
    B4 = np.repeat(B3[:, None], H, axis=1)
    A = rng.normal(size=(3, 3))
    dist = rc.Disturbance(alpha=np.array([0.01, 0.02, -0.01]), Sigma=0.01 * A @ A.T)
    d = rc.increments(np.cumsum(rng.normal(scale=0.05, size=(H + 1, NPOSE)), axis=0), dist)
    e0 = rng.normal(scale=0.1, size=NPOSE)
    weights = rc.CostWeights.paper(10.0)
    ref = [rc.solve_reference(B3[n], d, e0, weights, dist, cH=0.25).J_star for n in range(N)]
    np.testing.assert_allclose(rc.evaluate_numpy(B4, d, e0, weights, dist, cH=0.25), ref, rtol=1e-9)


# ============================================================================ input matrix, eq. (4)
def test_input_matrix_is_the_finite_difference_of_the_kinematics(model):
    """The weak spot of issue 21 (input_matrix without dt was caught only in test_planner): B u
    is the first-order change of the end-effector pose over one step dt when the base moves by
    v dt along its heading and the joints by dt theta_dot (eq. (2)), by central differences."""
    rng = np.random.default_rng(5)
    th = model.random_theta(rng, 4, margin=0.2)
    _, J = model.fk_jacobian(th)
    dt, eps = 0.1, 1e-6
    B = rc.input_matrix(th[:, 0], J, dt)
    for n in range(len(th)):
        u = rng.uniform(-1.0, 1.0, NU) * model.limits.u_max
        step = u[1:] * dt  # theta moves by dt theta_dot
        ds = (model.fk(th[n] + eps * step) - model.fk(th[n] - eps * step)) / (2 * eps)
        ds[:2] += dt * u[0] * np.array([np.cos(th[n, 0]), np.sin(th[n, 0])])  # the base: v dt along phi
        np.testing.assert_allclose(B[n] @ u, ds, rtol=0, atol=1e-7)


def test_input_matrix_takes_the_heading_as_a_column():
    """Kills riccati.input_matrix 7 (``reshape(None)``: phi of shape (N, 1) no longer flattened).
    phi as (N,), (N, 1) or a list gives the same B."""
    rng = np.random.default_rng(6)
    J = rng.normal(size=(3, NPOSE, NTHETA))
    phi = np.array([0.3, -2.0, 3.0])
    B = rc.input_matrix(phi, J, 0.1)
    np.testing.assert_array_equal(rc.input_matrix(phi[:, None], J, 0.1), B)
    np.testing.assert_array_equal(rc.input_matrix(phi.tolist(), J, 0.1), B)
    np.testing.assert_array_equal(rc.input_matrix(np.array([[0.3]]), J[:1], 0.1), B[:1])


# ============================================================================ the robot's limits
def _within_by_loop(model, th, tol):
    lim = model.limits
    out = []
    for row in np.atleast_2d(th):
        ok = True
        for i in range(NTHETA):
            if not lim.continuous[i] and not (lim.lower[i] - tol <= row[i] <= lim.upper[i] + tol):
                ok = False
        out.append(ok)
    return np.array(out)


def test_within_limits_is_the_joint_by_joint_check_including_the_bounds(model):
    """Kills robot.within_limits 1, 10, 11, 12, 13, 14 (default tol 1, ``|`` for ``&``, strict
    comparisons, the tolerance's sign). Configurations exactly on a limit, just past one, past
    only the upper or only the lower, far past a continuous joint's range, with and without tol,
    against a joint-by-joint loop."""
    lim = model.limits
    bounded = np.flatnonzero(~lim.continuous)
    rows = []
    for i in bounded:
        for edge, out in ((lim.lower[i], -1.0), (lim.upper[i], 1.0)):
            for delta in (0.0, 1e-9, 0.5e-3, 2e-3, 0.3):
                th = GIVEN.copy()
                th[i] = edge + out * delta
                rows.append(th)
    cont = GIVEN.copy()
    cont[lim.continuous] += 10.0
    rows.append(cont)
    rows = np.array(rows)
    for tol in (0.0, 1e-3):
        got = model.within_limits(rows, tol=tol) if tol else model.within_limits(rows)
        np.testing.assert_array_equal(got, _within_by_loop(model, rows, tol))
    on_edge = np.array([model.within_limits(np.where(np.arange(NTHETA) == i, lim.lower, GIVEN))[0] for i in bounded]
                       + [model.within_limits(np.where(np.arange(NTHETA) == i, lim.upper, GIVEN))[0] for i in bounded])
    assert on_edge.all() and model.within_limits(cont)[0]
    assert not model.within_limits(rows).all()  # the set does hold violations


def test_clip_theta_of_an_integer_configuration_returns_the_float_limits(model):
    """Kills robot.clip_theta 4, 6 (``np.array(theta)`` keeping an integer dtype, so the clipped
    limits are truncated to integers). Integer joint values far beyond every limit clip to the
    limits exactly; continuous joints keep their value."""
    lim = model.limits
    th = np.array([5, 9, -9, 9, -9, 9, -9, 9])
    got = model.clip_theta(th)
    assert got.dtype == float
    want = np.where(lim.continuous, th, np.clip(th, lim.lower, lim.upper))
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(model.clip_theta(th.tolist()), want)


def test_jacobian_uses_the_pinocchio_data_it_is_given(model):
    """Kills robot.jacobian 2, 4 (the ``data`` argument dropped, so the model's shared data is
    used). A worker passing its own ``pin.Data`` gets its frames updated there, and the model's
    shared data keeps the last pose computed with it; the Jacobian is the same either way."""
    fid = model.ee_frame
    th_a, th_b = GIVEN, GIVEN + 0.2
    p_a = model.fk(th_a)[:3]  # the shared data now holds pose a
    own = model.create_data()
    J = model.jacobian(th_b, own)
    np.testing.assert_array_equal(model.data.oMf[fid].translation, p_a)
    np.testing.assert_allclose(own.oMf[fid].translation, model.fk(th_b)[:3], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(J, model.jacobian(th_b))
    assert isinstance(own, pin.Data) and not np.allclose(p_a, own.oMf[fid].translation)
    # fk likewise (robot.fk 5, 7): its pose from the worker's data, the shared data untouched
    p_a = model.fk(th_a)[:3]
    own = model.create_data()
    s_b = model.fk(th_b, own)
    np.testing.assert_array_equal(model.data.oMf[fid].translation, p_a)
    np.testing.assert_array_equal(own.oMf[fid].translation, s_b[:3])


def test_wrap_angle_maps_onto_the_half_open_interval_minus_pi_excluded():
    """Kills robot.wrap_angle 15, 22 (the -pi -> pi fold dropped or turned into pi -> pi):
    angles wrap to (-pi, pi], so -pi and every odd multiple of pi come back as +pi, for arrays
    and scalars, and everything else lands strictly inside by a multiple of 2 pi."""
    from services.domain.robot import wrap_angle

    odd = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi])
    np.testing.assert_array_equal(wrap_angle(odd), np.pi)
    assert float(wrap_angle(-np.pi)) == np.pi
    a = np.random.default_rng(7).uniform(-20.0, 20.0, 200)
    w = wrap_angle(a)
    assert np.all((w > -np.pi) & (w <= np.pi))
    k = (a - w) / (2 * np.pi)
    np.testing.assert_allclose(k, np.round(k), rtol=0, atol=1e-12)


# ============================================================================ eq. (20) accounting
def test_simulation_counts_each_saturated_step_and_records_the_path_it_drove(model):
    """Kills episode.Simulation.apply 62 (theta stored one row off), 64 and 65 (the saturation
    counter set or decremented instead of incremented). Six steps, three of them commanded
    beyond a velocity limit (either sign) and one missing: three saturated steps are counted,
    TH and EE hold the plant's path row by row (row 0 the start), E(t) is the pose error
    against r(t + 1), and the episode's summary reports the same."""
    from services.domain.cost import pose_error
    from services.simulator.episode import Simulation, SimulationConfig

    sim = Simulation(SimulationConfig(steps=6, seed=2), model)
    umax = model.limits.u_max
    small = 0.2 * umax * np.array([1, -1, 1, -1, 1, -1, 1, -1, 1])
    beyond_up = small.copy()
    beyond_up[3] = 1.5 * umax[3]
    beyond_down = small.copy()
    beyond_down[5] = -2.0 * umax[5]
    commands = [beyond_up, small, None, beyond_down, -small, 3.0 * umax]
    theta0, ee0 = sim.state.theta.copy(), sim.state.ee.copy()
    path, clipped = [theta0], 0
    for u in commands:
        state, _ = sim.apply(u, sim.state.theta if u is None else sim.state.theta + 0.01)
        path.append(state.theta.copy())
        clipped += int(u is not None and np.any(np.abs(u) > umax))
        np.testing.assert_array_equal(sim.TH[sim.t], state.theta)
        np.testing.assert_array_equal(sim.EE[sim.t], state.ee)
    assert clipped == 3 and sim.saturated == 3
    np.testing.assert_array_equal(sim.TH, np.array(path))
    np.testing.assert_array_equal(sim.TH[0], theta0)
    np.testing.assert_array_equal(sim.EE[0], ee0)
    np.testing.assert_allclose(sim.E, pose_error(sim.EE[1:], sim.r[1:]), rtol=0, atol=0)
    res = sim.result()
    assert res.saturated == 3 and res.summary()["saturated_steps"] == 3 and res.missed == 1
    np.testing.assert_array_equal(res.theta, sim.TH)


# ============================================================================ proto: H1 = H + 1
@pytest.fixture
def horizon_kind(monkeypatch):
    """A kind whose arrays use both symbols H and H1, as the contract's shape language allows
    (proto/schema.py: '"H1" must equal H + 1 when both appear'); no shipped kind does yet."""
    from proto import schema

    fields = (schema.F("u_seq", "f64", ("H", 9)), schema.F("path", "f64", ("H1", 6)))
    monkeypatch.setitem(schema.SCHEMAS, "horizon_test", fields)
    return lambda H, H1: {"v": 1, "kind": "horizon_test", "u_seq": np.zeros((H, 9)), "path": np.zeros((H1, 6))}


def test_validate_requires_H1_equal_to_H_plus_one_when_both_symbols_appear(horizon_kind):
    """Kills proto.schema.validate 178-190 (the symbols' names, the comparison or the + 1 of
    the rule H1 = H + 1 changed). H = 4 with H1 = 5 passes; H1 = 4, 6 or 3 are rejected with
    reason 'shape' and a message naming both sizes."""
    from proto.schema import ProtoError, validate

    out = validate(horizon_kind(4, 5))
    assert out["u_seq"].shape == (4, 9) and out["path"].shape == (5, 6)
    assert validate(horizon_kind(1, 2))["path"].shape == (2, 6)
    for H1 in (4, 6, 3):
        with pytest.raises(ProtoError) as exc:
            validate(horizon_kind(4, H1))
        assert exc.value.reason == "shape"
        assert str(exc.value) == f"horizon_test: expected H1 = H + 1 but found H = 4, H1 = {H1}"


# ============================================================================ the fused evaluator
@pytest.mark.parametrize("n", [1, 3, 5])
def test_fused_evaluator_on_fewer_candidates_than_joints_matches_the_reference(model, n):
    """Kills fast.FusedEvaluator.__call__ 2 (``N = cand.shape[1]``: the candidate count taken
    from the row width 8; with N >= 8 candidates it wrote past the arrays and crashed the
    process, 'suspicious' to mutmut). With 1, 3 or 5 candidates every output has N rows, and
    J* equals evaluate_numpy on B = input_matrix(phi, FetchModel.jacobian, dt), e0 from the
    forward kinematics and c(H) from core.terminal_cost."""
    from services.domain.cost import CostWeights, pose_error
    from services.domain.human import disturbance
    from services.planner.core import terminal_cost
    from services.planner.fast import FusedEvaluator

    rng = np.random.default_rng(40 + n)
    cand = np.ascontiguousarray(model.random_theta(rng, n, margin=0.1))
    r_win = model.fk(GIVEN) + np.cumsum(rng.normal(0, 0.01, (5, NPOSE)), axis=0)
    dist, w, dt, base = disturbance(0.3), CostWeights.paper(), 0.1, np.array([0.2, -0.1])
    d = rc.increments(r_win, dist)
    J, B, e0, cH = FusedEvaluator(model)(cand, GIVEN, base, r_win[0], d, dt, 1.0, 1.0, np.linalg.inv(w.R), w.Q,
                                         dist.D @ dist.Sigma @ dist.D.T)
    assert J.shape == (n,) and B.shape == (n, NPOSE, NU) and e0.shape == (n, NPOSE) and cH.shape == (n,)
    B_ref = rc.input_matrix(cand[:, 0], model.jacobian(cand), dt)
    s = model.fk(cand)
    s[:, :2] += base
    e0_ref = pose_error(s, r_win[0])
    cH_ref = terminal_cost(cand, GIVEN, model, 1.0, 1.0)
    np.testing.assert_allclose(B, B_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(e0, e0_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, rc.evaluate_numpy(B_ref, d, e0_ref, w, dist, cH_ref), rtol=1e-9)


# ============================================================================ proto: numbers beyond 64 bits
def _robot_state(**kw):
    msg = {"v": 1, "kind": "robot_state", "step": 3, "t": 0.3, "base": [0.0] * 3, "arm": [0.0] * 7, "torso": 0.1,
           "ee": [0.0] * 6}
    return msg | kw


@pytest.mark.parametrize("v, found", [
    (10**30 - 1, str(10**30 - 1)),
    (-(10**30 - 1), str(-(10**30 - 1))),
    (10**30, "an integer of 31 digits"),
    (5 * 10**30, "an integer of 31 digits"),
    (-(10**31), "an integer of 32 digits"),
])
def test_an_integer_beyond_63_bits_is_quoted_up_to_30_digits_then_counted(v, found):
    """Kills proto.schema._int's ``10**30`` cut-off mutants (``<=``, 11**30, 10**31): a huge
    integer (from JSON) is named by value below 10^30 and by its digit count from 10^30 on."""
    from proto.schema import ProtoError, validate

    with pytest.raises(ProtoError) as exc:
        validate(_robot_state(step=v))
    assert exc.value.reason == "range"
    assert str(exc.value) == f"robot_state.step: expected a 63-bit integer (|x| < 2^62) but found {found}"


def test_an_integer_beyond_float64_in_a_number_field_is_a_range_error():
    """Kills proto.schema._float's OverflowError-branch mutants (reason or message replaced):
    an integer of 400 digits where a float 64 is expected is rejected with reason 'range' and a
    message naming the field and the digit count, not an OverflowError."""
    from proto.schema import ProtoError, validate

    with pytest.raises(ProtoError) as exc:
        validate(_robot_state(t=10**400))
    assert exc.value.reason == "range"
    assert str(exc.value) == "robot_state.t: expected a float 64 but found an integer of 401 digits"
    with pytest.raises(ProtoError) as exc:  # (the count of a negative one includes its sign)
        validate(_robot_state(t=-(10**400)))
    assert exc.value.reason == "range" and "expected a float 64 but found an integer of" in str(exc.value)


def test_a_map_with_a_non_string_key_is_rejected_by_name():
    """Covers validate's map-key check, which no selected test reached (mutmut mutates covered
    lines only, so it had no mutants): msgpack can carry integer keys; they are a 'type' error
    naming the field."""
    from proto.schema import ProtoError, validate

    msg = _robot_state() | {"kind": "health", "service": "s", "version": "1", "uptime_s": 1.0, "msgs_in": 0,
                            "msgs_out": 0, "rejected": 0, "state": "ok", "counters": {1: 2.0}}
    for k in ("step", "t", "base", "arm", "torso", "ee"):
        msg.pop(k)
    with pytest.raises(ProtoError) as exc:
        validate(msg)
    assert exc.value.reason == "type" and str(exc.value) == "health.counters: expected string keys but found int"


def test_the_last_uncovered_branches_of_the_validators_and_the_episode(model):
    """Cover the branches no selected test reached (so mutmut had no mutants there): an array
    element beyond float 64, a number in a string field, a step after the episode's last."""
    from proto.schema import ProtoError, validate
    from services.simulator.episode import Simulation, SimulationConfig

    with pytest.raises(ProtoError) as exc:
        validate(_robot_state(base=[10**400, 0.0, 0.0]))
    assert exc.value.reason == "range"
    assert str(exc.value) == "robot_state.base: expected float 64 values but found an integer beyond float 64"
    with pytest.raises(ProtoError) as exc:
        validate({"v": 1, "kind": "error", "error": 3})
    assert exc.value.reason == "type" and str(exc.value) == "error.error: expected a string but found int"
    sim = Simulation(SimulationConfig(steps=1), model)
    sim.apply(None, None)
    with pytest.raises(RuntimeError, match=r"^episode over: 1 steps already run$"):
        sim.apply(None, None)
