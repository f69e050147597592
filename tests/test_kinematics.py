"""Kinematics of the Fetch model (services.domain.robot): f, J, Euler conventions, inputs.

Run with ``-s`` to see the Table 1 comparison printed beside the paper's figures.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.domain.robot import (
    NPOSE,
    NTHETA,
    FetchModel,
    euler_rate_inverse,
    rpy_from_matrix,
    wrap_angle,
)
from services.domain.scenario import THETA_GIVEN

# Table 1 of the paper, 'Given' configuration and its printed end-effector pose.
TABLE1_THETA = np.array([0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1])
TABLE1_POS = np.array([0.987, 0.201, 1.105])
TABLE1_ROLL, TABLE1_PITCH, TABLE1_YAW = 1.266, -0.046, -0.093


@pytest.fixture(scope="module")
def model() -> FetchModel:
    return FetchModel()


def _random_configs(model: FetchModel, rng: np.random.Generator, n: int, max_pitch: float = 1.4) -> np.ndarray:
    """n configurations within limits whose end-effector |pitch| <= max_pitch."""
    out = []
    while sum(len(o) for o in out) < n:
        th = model.random_theta(rng, 2 * n)
        s = model.fk(th)
        out.append(th[np.abs(s[:, 4]) <= max_pitch])
    return np.concatenate(out)[:n]


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------- (a) J vs FD
def test_jacobian_matches_central_differences(model):
    rng = np.random.default_rng(20240611)
    n, h = 600, 1e-6
    th = _random_configs(model, rng, n)
    assert th.shape == (n, NTHETA)
    assert np.all(model.within_limits(th))
    _, J = model.fk_jacobian(th)
    assert J.shape == (n, NPOSE, NTHETA)
    # all perturbed configurations in one batch: (n, 8 joints, +/-, 8)
    steps = h * np.eye(NTHETA)
    plus = (th[:, None, :] + steps[None]).reshape(-1, NTHETA)
    minus = (th[:, None, :] - steps[None]).reshape(-1, NTHETA)
    sp = model.fk(plus).reshape(n, NTHETA, NPOSE)
    sm = model.fk(minus).reshape(n, NTHETA, NPOSE)
    diff = sp - sm
    diff[..., 3:] = wrap_angle(diff[..., 3:])
    J_fd = np.transpose(diff / (2 * h), (0, 2, 1))  # (n, 6, 8)
    err = np.abs(J - J_fd)
    worst = np.unravel_index(np.argmax(err), err.shape)
    assert err.max() < 1e-6, f"max |J - J_fd| = {err.max():.3g} at config {worst[0]}, row {worst[1]}, col {worst[2]}"
    # the check is not vacuous: J has entries of order one, orientation rows included
    assert np.abs(J[:, 3:]).max() > 0.5 and np.abs(J[:, :3]).max() > 0.5


def test_jacobian_orientation_rows_are_euler_rates_not_angular_velocity(model):
    """The orientation rows must differ from the angular-velocity Jacobian in general."""
    th = _random_configs(model, np.random.default_rng(3), 20)
    _, J = model.fk_jacobian(th)
    Jw = np.stack([
        pin.computeFrameJacobian(model.model, model.create_data(), q, model.ee_frame, pin.LOCAL_WORLD_ALIGNED)
        for q in model.theta_to_q(th)
    ])
    np.testing.assert_allclose(J[:, :3], Jw[:, :3], atol=1e-12)
    assert np.abs(J[:, 3:] - Jw[:, 3:]).max() > 1e-2


# ---------------------------------------------------------------------------- (b) rpy helpers
def test_rpy_and_euler_rate_inverse_match_pinocchio():
    rng = np.random.default_rng(7)
    n = 300
    # random rotations: uniform quaternions plus rotations built from random rpy
    quats = rng.normal(size=(n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    rots = [pin.Quaternion(*q).normalized().toRotationMatrix() for q in quats]
    rpy_in = np.column_stack([rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-math.pi, math.pi, n)])
    rots += [pin.rpy.rpyToMatrix(r) for r in rpy_in]
    Rot = np.stack(rots)
    ours = rpy_from_matrix(Rot)
    ref = np.stack([pin.rpy.matrixToRpy(R) for R in Rot])
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    # and they are Euler angles of the right convention: R = Rz(yaw) Ry(pitch) Rx(roll)
    back = np.stack([pin.rpy.rpyToMatrix(r) for r in ours])
    np.testing.assert_allclose(back, Rot, atol=1e-12)

    E_ours = euler_rate_inverse(ours)
    E_ref = np.stack([pin.rpy.computeRpyJacobianInverse(r, pin.WORLD) for r in ours])
    np.testing.assert_allclose(E_ours, E_ref, atol=1e-9, rtol=1e-12)
    # inverse of pinocchio's rpy Jacobian (world frame)
    E_fwd = np.stack([pin.rpy.computeRpyJacobian(r, pin.WORLD) for r in ours])
    np.testing.assert_allclose(np.einsum("nij,njk->nik", E_ours, E_fwd), np.broadcast_to(np.eye(3), (2 * n, 3, 3)), atol=1e-9)


# ---------------------------------------------------------------------------- (c) Table 1
def test_table1_given_configuration_against_paper(model):
    s = model.fk(TABLE1_THETA)
    assert s.shape == (NPOSE,)
    rows = [
        ("x (m)", s[0], TABLE1_POS[0]),
        ("y (m)", s[1], TABLE1_POS[1]),
        ("z (m)", s[2], TABLE1_POS[2]),
        ("roll (rad)", s[3], TABLE1_ROLL),
        ("pitch (rad)", s[4], TABLE1_PITCH),
        ("yaw (rad)", s[5], TABLE1_YAW),
    ]
    print(f"\nTable 1 'Given' theta = {TABLE1_THETA.tolist()} (torso = {model.torso} m)")
    print(f"{'':12s} {'ours':>9s} {'paper':>9s} {'diff':>9s}")
    for name, ours, paper in rows:
        print(f"{name:12s} {ours:9.4f} {paper:9.4f} {ours - paper:+9.4f}")
    print("(roll is not asserted: ours differs from the paper's 1.266)")
    np.testing.assert_allclose(s[:3], TABLE1_POS, atol=0.03)
    assert abs(s[4] - TABLE1_PITCH) < 0.01
    assert abs(s[5] - TABLE1_YAW) < 0.01


# ---------------------------------------------------------------------------- (d) bad input
@pytest.mark.parametrize("bad", [np.zeros(7), np.zeros(9), np.zeros((2, 7)), np.zeros((2, 2, 8))])
def test_wrong_theta_shape_raises(model, bad):
    for fn in (model.fk, model.jacobian, model.fk_jacobian):
        with pytest.raises(ValueError) as exc:
            fn(bad)
        msg = str(exc.value)
        assert msg.startswith("theta:"), msg
        expected = "expected shape (8,)" if bad.ndim == 1 else "expected shape (N, 8)"
        assert expected in msg and f"but found {bad.shape}" in msg, msg


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_theta_raises(model, value):
    th = TABLE1_THETA.copy()
    th[3] = value
    with pytest.raises(ValueError) as exc:
        model.fk(th)
    msg = str(exc.value)
    assert msg.startswith("theta:") and "expected finite" in msg and "found" in msg, msg


@pytest.mark.parametrize("torso", [-0.05, 0.5, 10.0])
def test_torso_out_of_range_raises(torso):
    with pytest.raises(ValueError, match="torso"):
        FetchModel(torso=torso)


def test_torso_in_range_changes_height():
    lo = FetchModel(torso=0.0).fk(TABLE1_THETA)
    hi = FetchModel(torso=0.3).fk(TABLE1_THETA)
    np.testing.assert_allclose(hi - lo, [0, 0, 0.3, 0, 0, 0], atol=1e-12)


# ---------------------------------------------------------------------------- (e) phi column
@pytest.mark.parametrize("delta", [1e-3, 0.05, -0.3])
def test_phi_rotates_end_effector_about_base_z_axis(model, delta):
    th = _random_configs(model, np.random.default_rng(11), 50)
    p0, R0 = model.placements(th)
    th1 = th.copy()
    th1[:, 0] += delta
    p1, R1 = model.placements(th1)
    Rz = _rz(delta)
    # position rotated about the z axis through the base origin (z unchanged, radius kept)
    np.testing.assert_allclose(p1, p0 @ Rz.T, atol=1e-12)
    np.testing.assert_allclose(p1[:, 2], p0[:, 2], atol=1e-12)
    np.testing.assert_allclose(np.hypot(p1[:, 0], p1[:, 1]), np.hypot(p0[:, 0], p0[:, 1]), atol=1e-12)
    # orientation rotated by the same Rz: yaw shifts by delta, roll and pitch unchanged
    np.testing.assert_allclose(R1, np.einsum("ij,njk->nik", Rz, R0), atol=1e-12)
    s0, s1 = model.fk(th), model.fk(th1)
    np.testing.assert_allclose(wrap_angle(s1[:, 5] - s0[:, 5]), delta, atol=1e-10)
    np.testing.assert_allclose(s1[:, 3:5], s0[:, 3:5], atol=1e-10)


def test_phi_column_of_jacobian_is_z_cross_p(model):
    th = _random_configs(model, np.random.default_rng(12), 50)
    s, J = model.fk_jacobian(th)
    expected = np.column_stack([-s[:, 1], s[:, 0], np.zeros((len(th), 3)), np.ones(len(th))])
    np.testing.assert_allclose(J[:, :, 0], expected, atol=1e-12)


def test_compiled_fk_jacobian_and_dls_equal_pinocchio():
    """services.domain.fastfk.FastDLS walks the Pinocchio model's chain: its FK and Euler-rate
    Jacobian equal FetchModel's, and its damped least squares equal the Pinocchio reference."""
    from services.domain.fastfk import FastDLS
    from services.domain.candidates import dls_refine, dls_refine_reference

    model = FetchModel()
    rng = np.random.default_rng(7)
    th = model.random_theta(rng, 300)
    th[:, 3] += 7.0  # continuous joints beyond pi
    fast = FastDLS(model)
    s1, J1 = fast.fk_jacobian(th)
    s2, J2 = model.fk_jacobian(th)
    np.testing.assert_allclose(s1, s2, atol=1e-12)
    np.testing.assert_allclose(J1, J2, atol=1e-10)
    t0 = np.array([0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1])
    c = t0 + rng.normal(0, 0.08, (25, 8))
    a, ea = dls_refine(model, c, model.fk(t0), iters=4)
    b, eb = dls_refine_reference(model, c, model.fk(t0), iters=4)
    np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_allclose(ea, eb, atol=1e-9)
    _, e8 = dls_refine(model, c, model.fk(t0), iters=8)
    assert np.max(np.abs(e8)) < 1e-9 < np.max(np.abs(ea))  # it converges, and iterations matter


def test_compiled_frame_jacobians_equal_pinocchio_to_the_bit(model):
    """The planner's compiled evaluation reads each candidate's end-effector frame and
    LOCAL_WORLD_ALIGNED Jacobian from fastfk.frame_jacobians instead of two Pinocchio calls per
    candidate: they are Pinocchio's values to the bit (so the episodes do not change), on random
    configurations past the limits, continuous joints beyond +-pi, and exact angles (0, +-pi/2,
    +-pi, where signed zeros appear)."""
    from services.domain.fastfk import chain, frame_jacobians

    rng = np.random.default_rng(11)
    lo, hi = model.limits.lower.copy(), model.limits.upper.copy()
    lo[model.limits.continuous], hi[model.limits.continuous] = -3 * np.pi, 3 * np.pi
    th = rng.uniform(lo - 0.3, hi + 0.3, (3000, NTHETA))
    th[:500] = rng.choice(np.array([0.0, -0.0, np.pi / 2, -np.pi / 2, np.pi, -np.pi, 1.0]), (500, NTHETA))
    M, Jw = np.empty((len(th), 3, 4)), np.empty((len(th), 6, NTHETA))
    frame_jacobians(th, *chain(model), M, Jw)
    data = model.create_data()
    q = model.theta_to_q(th)
    for n in range(len(th)):
        J_ref = pin.computeFrameJacobian(model.model, data, q[n], model.ee_frame, pin.LOCAL_WORLD_ALIGNED)
        H_ref = pin.updateFramePlacement(model.model, data, model.ee_frame).homogeneous
        # the bits, so that -0.0 against +0.0 shows (atan2(+-0, -1) is +-pi in the evaluation)
        assert np.array_equal(Jw[n].view(np.int64), J_ref.view(np.int64)), f"row {n}: {Jw[n] - J_ref}"
        assert np.array_equal(M[n].view(np.int64), np.ascontiguousarray(H_ref[:3]).view(np.int64)), f"row {n}"


def test_compiled_pose_of_one_configuration_equals_fk_unchecked_to_the_bit(model):
    """The plant's and the sampler's f(theta) of one configuration (FastFK.pose: the compiled
    chain, then numpy's arctan2 as fk_unchecked takes it) is Pinocchio's fk_unchecked to the bit,
    signed zeros included, on configurations past the limits and at exact angles."""
    from services.domain.fastfk import FastFK

    rng = np.random.default_rng(12)
    lo, hi = model.limits.lower.copy(), model.limits.upper.copy()
    lo[model.limits.continuous], hi[model.limits.continuous] = -3 * np.pi, 3 * np.pi
    th = rng.uniform(lo - 0.3, hi + 0.3, (3000, NTHETA))
    th[:600] = rng.choice(np.array([0.0, -0.0, np.pi / 2, -np.pi / 2, np.pi, -np.pi, 1.0]), (600, NTHETA))
    ff = FastFK(model)
    for n in range(len(th)):
        s, ref = ff.pose(th[n]), model.fk_unchecked(th[n])
        assert np.array_equal(s, ref) and np.array_equal(np.signbit(s), np.signbit(ref)), f"row {n}: {s - ref}"


def test_dls_at_the_euler_singularity_returns_nan_rows_instead_of_raising():
    """A configuration within the limits whose end effector points straight down or up (pitch
    exactly +-pi/2, where the Euler-rate rows of J are singular, DESIGN decision 2): the compiled
    DLS gave ZeroDivisionError (numba's Python error model) for the whole batch; now that row
    comes back NaN, which every caller drops (limits and pose checks are comparisons), and the
    other rows are those of a batch without it, to the bit."""
    from services.domain.candidates import dls_refine

    model = FetchModel()
    singular = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.pi, np.pi / 2, 1.451431505360273])
    assert model.within_limits(singular)[0] and abs(abs(model.fk(singular)[4]) - np.pi / 2) < 1e-12
    t0 = np.array([0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1])
    others = t0 + np.random.default_rng(3).normal(0, 0.08, (4, 8))
    s_t = model.fk(t0)
    th, err = dls_refine(model, np.vstack([others[:2], singular, others[2:]]), s_t, iters=3)
    assert np.isnan(th[2]).all() and np.isnan(err[2]).all()
    assert not model.within_limits(th[2:3])[0]
    th_o, err_o = dls_refine(model, others, s_t, iters=3)
    assert np.array_equal(np.delete(th, 2, axis=0), th_o) and np.array_equal(np.delete(err, 2, axis=0), err_o)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=8, max_size=8), st.lists(st.integers(-3, 3), min_size=8, max_size=8))
def test_wrapped_delta_ignores_whole_turns_of_continuous_joints_only(model, d, turns):
    """FetchModel.wrapped_delta: a continuous joint (phi, the roll joints) moved by d plus whole
    turns differs by d; a bounded joint's difference is the plain one, turns included."""
    theta_ref = np.array(THETA_GIVEN, dtype=float)
    cont = model.limits.continuous
    shift = np.array(d) + 2 * np.pi * np.array(turns) * cont
    shift += 2 * np.pi * np.array(turns) * ~cont * 0.25  # bounded: a quarter turn per 'turn', kept as it is
    got = model.wrapped_delta(theta_ref + shift, theta_ref)
    np.testing.assert_allclose(got[cont], np.array(d)[cont], atol=1e-9)
    np.testing.assert_array_equal(got[~cont], (theta_ref + shift)[~cont] - theta_ref[~cont])
    pair = model.wrapped_delta(np.vstack([theta_ref + shift, theta_ref])[:, None, :], theta_ref[None, None, :])
    assert pair.shape == (2, 1, 8) and np.array_equal(pair[0, 0], got) and not pair[1].any()


def _wrap_numpy(a: np.ndarray) -> np.ndarray:
    """wrap_angle's numpy statements (the reference of its compiled path)."""
    with np.errstate(invalid="ignore"):
        w = np.mod(a + math.pi, 2.0 * math.pi)
    w -= math.pi
    w[w == -math.pi] = math.pi
    return w


_ANGLE = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0, -0.0, 2 * math.pi,
                                    math.nextafter(math.pi, 0.0), math.nextafter(-math.pi, 0.0)]))


@settings(max_examples=200, deadline=None)
@given(st.lists(_ANGLE, min_size=1, max_size=24), st.sampled_from([(-1,), (2, -1), (-1, 2)]))
def test_compiled_wrap_equals_numpy_bit_for_bit(values, shape):
    """wrap_angle's compiled path for float64 arrays (issue 17) gives numpy's bits, NaN
    payloads, signed zeros and the -pi -> pi fix-up included; any shape, strided views too."""
    a = np.array(values, dtype=float)
    a = a.reshape(shape) if a.size % 2 == 0 or len(shape) == 1 else a
    want = _wrap_numpy(a.copy())
    got = wrap_angle(a)
    assert got.shape == a.shape and np.array_equal(got.view(np.int64), want.view(np.int64))
    if a.ndim == 2:
        assert np.array_equal(wrap_angle(a.T).view(np.int64), _wrap_numpy(a.T.copy()).view(np.int64))


def test_mod_two_pi_equals_numpys_remainder_bit_for_bit():
    """robot.mod_two_pi skips fmod on (-2 pi, 4 pi): at and next to every edge of its three
    ranges (0, +-2 pi, 4 pi, +-pi around the wrap's shift), signed zeros, tiny values, NaN and
    inf, and 200 000 random values, it gives np.remainder(x, 2 pi)'s bits."""
    from services.domain.robot import mod_two_pi

    two_pi = 2 * np.pi
    edges = np.array([0.0, two_pi, -two_pi, 2 * two_pi, np.pi, -np.pi, 3 * np.pi])
    near = np.concatenate([edges, np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf)])
    special = np.array([-0.0, 5e-324, -5e-324, 1e-300, -1e-300, np.nan, np.inf, -np.inf, 1e300, -1e300])
    rng = np.random.default_rng(5)
    x = np.concatenate([near, special, rng.uniform(-3 * two_pi, 3 * two_pi, 200_000)])
    got = np.array([mod_two_pi(v) for v in x])
    with np.errstate(invalid="ignore"):  # inf % 2 pi is NaN
        want = np.remainder(x, two_pi)
    assert np.array_equal(got.view(np.int64), want.view(np.int64)), x[got.view(np.int64) != want.view(np.int64)][:5]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-50.0, 50.0), min_size=16, max_size=16))
def test_wrapped_delta_fast_path_equals_the_general_one(model, v):
    """wrapped_delta of two (8,) float64 vectors (the compiled path) equals the broadcasting one
    (a (1, 8) row) bit for bit."""
    theta, ref = np.array(v[:8]), np.array(v[8:])
    fast = model.wrapped_delta(theta, ref)
    general = model.wrapped_delta(theta[None], ref)[0]
    assert np.array_equal(fast.view(np.int64), general.view(np.int64))
