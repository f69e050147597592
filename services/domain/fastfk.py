"""Batched forward kinematics compiled with numba, built from the Pinocchio model.

For filtering hundreds of sampled configurations a Python loop over Pinocchio calls costs
~5 us per configuration; this kernel walks the same kinematic chain (joint placements, axes
and the end-effector frame read from :class:`~services.domain.robot.FetchModel`'s Pinocchio
model, nothing hard-coded) for a whole batch in one call. ``tests/test_sampler_report.py``
checks it equals ``FetchModel.fk`` to 1e-12.
"""

from __future__ import annotations

import math

import numpy as np

from services.domain.jit import njit
from services.domain.robot import NTHETA, FetchModel

_AXES = {"RX": 0, "RUBX": 0, "RY": 1, "RUBY": 1, "RZ": 2, "RUBZ": 2}


def chain(model: FetchModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R (8, 3, 3), p (8, 3), axis (8,), R_ee (3, 3), p_ee (3,)) of the reduced model's chain."""
    m = model.model
    Rs, ps, ax = joint_chain(m)
    fr = m.frames[model.ee_frame]
    if fr.parentJoint != m.njoints - 1:
        raise RuntimeError("fastfk: expected the end-effector frame on the last joint")
    return Rs, ps, ax, np.array(fr.placement.rotation), np.array(fr.placement.translation)


def joint_chain(m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R (8, 3, 3), p (8, 3), axis (8,)): the joint placements and rotation axes of a Pinocchio
    model ``m`` that is a serial chain of 8 revolute joints (the reduced Fetch model)."""
    Rs, ps, ax = np.empty((NTHETA, 3, 3)), np.empty((NTHETA, 3)), np.empty(NTHETA, dtype=np.int64)
    if m.njoints != NTHETA + 1:
        raise RuntimeError(f"fastfk: expected {NTHETA} joints but found {m.njoints - 1}")
    for i, j in enumerate(range(1, m.njoints)):
        if m.parents[j] != j - 1:
            raise RuntimeError("fastfk: expected a serial chain")
        name = m.joints[j].shortname().replace("JointModel", "")
        if name not in _AXES:
            raise RuntimeError(f"fastfk: unsupported joint type {name}")
        M = m.jointPlacements[j]
        Rs[i], ps[i], ax[i] = M.rotation, M.translation, _AXES[name]
    return Rs, ps, ax


@njit(cache=True, nogil=True)
def _identity_rotations(Rs):  # pragma: no cover - compiled
    """(8,) bool: whether joint k's placement rotation Rs[k] is exactly the identity."""
    out = np.empty(Rs.shape[0], dtype=np.bool_)
    for k in range(Rs.shape[0]):
        ok = True
        for i in range(3):
            for j in range(3):
                if Rs[k, i, j] != (1.0 if i == j else 0.0):
                    ok = False
        out[k] = ok
    return out


@njit(cache=True, nogil=True)
def ee_frame(R, p, Ree, pee, T, pos):  # pragma: no cover - compiled
    """The end-effector frame from the last joint's world frame (R (3, 3), p (3,)) and the frame's
    placement in it (Ree, pee): T (3, 3) = R Ree, pos (3,) = p + R pee (Pinocchio's products)."""
    for i in range(3):
        pos[i] = p[i] + R[i, 0] * pee[0] + R[i, 1] * pee[1] + R[i, 2] * pee[2]
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, 0] * Ree[0, j] + R[i, 1] * Ree[1, j] + R[i, 2] * Ree[2, j]


@njit(cache=True, nogil=True)
def ee_pose(R, p, Ree, pee, T, s):  # pragma: no cover - compiled
    """s (6,) = [x, y, z, roll, pitch, yaw] of the end effector (:func:`ee_frame`, T its work
    space), the angles by libm's atan2."""
    ee_frame(R, p, Ree, pee, T, s)
    s[3] = math.atan2(T[2, 1], T[2, 2])
    s[4] = math.atan2(-T[2, 0], math.hypot(T[0, 0], T[1, 0]))
    s[5] = math.atan2(T[1, 0], T[0, 0])


@njit(cache=True, nogil=True)
def _fk(theta, Rs, ps, ax, Ree, pee, out):  # pragma: no cover - compiled
    """s (N, 6) of theta (N, 8) into out. Per joint: ``p += R p_k``, ``T = R R_k`` (``T = R`` when
    R_k is the identity, as every joint of our URDF), then R = T Rot(axis, q) with only the two
    columns the rotation mixes computed (``R[:, b] = T_b c + T_d s``, ``R[:, d] = T_b (-s) + T_d c``):
    the full 3 x 3 products' terms with an exact 0 or 1 factor dropped. Equal to the full products
    to the bit (tests/test_sampler_speed.py) but for the sign of an exactly zero rotation entry,
    which shows only as +-0 or +-pi angles of configurations with exact joint angles (0, pi / 2)."""
    N = theta.shape[0]
    R = np.empty((3, 3))
    T = np.empty((3, 3))
    p = np.empty(3)
    ident = _identity_rotations(Rs)
    for n in range(N):
        for i in range(3):
            p[i] = 0.0
            for j in range(3):
                R[i, j] = 1.0 if i == j else 0.0
        for k in range(Rs.shape[0]):
            for i in range(3):
                p[i] += R[i, 0] * ps[k, 0] + R[i, 1] * ps[k, 1] + R[i, 2] * ps[k, 2]
            for i in range(3):
                for j in range(3):
                    T[i, j] = R[i, j] if ident[k] else R[i, 0] * Rs[k, 0, j] + R[i, 1] * Rs[k, 1, j] + R[i, 2] * Rs[k, 2, j]
            c, s = math.cos(theta[n, k]), math.sin(theta[n, k])
            a = ax[k]
            b, d = (a + 1) % 3, (a + 2) % 3
            for i in range(3):
                tb, td = T[i, b], T[i, d]
                R[i, a] = T[i, a]
                R[i, b] = tb * c + td * s
                R[i, d] = tb * (-s) + td * c
        ee_pose(R, p, Ree, pee, T, out[n])


@njit(cache=True, nogil=True)
def _pose_parts(th, Rs, ps, ax, Ree, pee, s, num, den):  # pragma: no cover - compiled
    """One configuration th (8,): s[:3] = the end-effector position, num / den (3,) = the
    arguments of ``rpy_from_matrix``'s three arctan2 (roll, pitch, yaw), Pinocchio's frame."""
    nj = Rs.shape[0]
    R, T, p = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    _walk(th, Rs, ps, ax, R, p, np.empty((nj, 3)), np.empty((nj, 3)), T)
    ee_frame(R, p, Ree, pee, T, s)
    num[0], num[1], num[2] = T[2, 1], -T[2, 0], T[1, 0]
    den[0], den[1], den[2] = T[2, 2], math.hypot(T[0, 0], T[1, 0]), T[0, 0]


class FastFK:
    """``FastFK(model)(theta (N, 8)) -> s (N, 6)``, same frame and convention as ``FetchModel.fk``;
    :meth:`pose` of one configuration is ``FetchModel.fk_unchecked``'s to the bit."""

    def __init__(self, model: FetchModel):
        self.Rs, self.ps, self.ax, self.Ree, self.pee = chain(model)
        self(np.zeros((1, NTHETA)))  # compile / load the caches now
        self.pose(np.zeros(NTHETA))

    def pose(self, th: np.ndarray) -> np.ndarray:
        """s (6,) of one configuration th (8,), float64 and checked: the compiled chain (Pinocchio's
        frame to the bit), then numpy's arctan2 on the three angles as ``fk_unchecked`` takes them
        (numpy's SIMD arctan2 and libm's atan2 differ in the last bit on some inputs)."""
        s, num, den = np.empty(6), np.empty(3), np.empty(3)
        _pose_parts(th, self.Rs, self.ps, self.ax, self.Ree, self.pee, s, num, den)
        s[3:] = np.arctan2(num, den)
        return s

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        th = np.ascontiguousarray(theta, dtype=np.float64)
        out = np.empty((th.shape[0], 6))
        _fk(th, self.Rs, self.ps, self.ax, self.Ree, self.pee, out)
        return out


@njit(cache=True, nogil=True)
def _walk(th, Rs, ps, ax, R, p, axes, orig, T):  # pragma: no cover - compiled
    """The chain of one configuration th (8,) into R (3, 3), p (3,): the last joint's world frame;
    axes (8, 3) / orig (8, 3): each joint's world axis and origin; T (3, 3) is work space. Per joint
    ``p += R p_k``, ``T = R R_k`` (the full products), then R = T Rot(axis, q) on the two columns it
    mixes (Pinocchio's arithmetic: :func:`frame_jacobians` equals its results to the bit)."""
    for i in range(3):
        p[i] = 0.0
        for j in range(3):
            R[i, j] = 1.0 if i == j else 0.0
    for k in range(Rs.shape[0]):
        for i in range(3):
            p[i] += R[i, 0] * ps[k, 0] + R[i, 1] * ps[k, 1] + R[i, 2] * ps[k, 2]
        for i in range(3):
            for j in range(3):
                T[i, j] = R[i, 0] * Rs[k, 0, j] + R[i, 1] * Rs[k, 1, j] + R[i, 2] * Rs[k, 2, j]
        a = ax[k]
        for i in range(3):
            axes[k, i] = T[i, a]
            orig[k, i] = p[i]
        c, sn = math.cos(th[k]), math.sin(th[k])
        b, d = (a + 1) % 3, (a + 2) % 3
        for i in range(3):
            tb, td = T[i, b], T[i, d]
            R[i, a] = T[i, a]
            R[i, b] = c * tb + sn * td
            R[i, d] = -sn * tb + c * td


@njit(cache=True, nogil=True)
def frame_jacobians(theta, Rs, ps, ax, Ree, pee, M, Jw):  # pragma: no cover - compiled
    """The end-effector frame of theta (N, 8) into M (N, 3, 4) = [R | p] (world) and its geometric
    Jacobian into Jw (N, 6, 8), rows [v; w] in LOCAL_WORLD_ALIGNED: joint k's column is
    ((o_k - p) x a_k; a_k). What ``pin.computeFrameJacobian(.., LOCAL_WORLD_ALIGNED)`` and
    ``pin.updateFramePlacement`` give, equal to the bit (tests/test_kinematics.py)."""
    nj = Rs.shape[0]
    R, T, p, pos = np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3)
    axes, orig = np.empty((nj, 3)), np.empty((nj, 3))
    for n in range(theta.shape[0]):
        _walk(theta[n], Rs, ps, ax, R, p, axes, orig, T)
        F = M[n]
        ee_frame(R, p, Ree, pee, T, pos)
        for i in range(3):
            F[i, 3] = pos[i]
            for j in range(3):
                F[i, j] = T[i, j]
        for k in range(nj):
            w0, w1, w2 = axes[k, 0], axes[k, 1], axes[k, 2]
            r0, r1, r2 = orig[k, 0] - F[0, 3], orig[k, 1] - F[1, 3], orig[k, 2] - F[2, 3]
            Jw[n, 0, k] = r1 * w2 - r2 * w1  # (o_k - p) x a_k: Pinocchio's form, its zeros' signs too
            Jw[n, 1, k] = r2 * w0 - r0 * w2
            Jw[n, 2, k] = r0 * w1 - r1 * w0
            Jw[n, 3, k] = w0
            Jw[n, 4, k] = w1
            Jw[n, 5, k] = w2


@njit(cache=True, nogil=True)
def _fk_jac_one(th, Rs, ps, ax, Ree, pee, s, J):  # pragma: no cover - compiled
    """s (6,) and the Euler-rate Jacobian J (6, 8) of one configuration (geometric Jacobian
    of the serial chain, then E(rpy)^-1 on the angular rows)."""
    nj = Rs.shape[0]
    _fk_jac_into(th, Rs, ps, ax, Ree, pee, True, s, J, np.empty((3, 3)), np.empty(3), np.empty((nj, 3)),
                 np.empty((nj, 3)), np.empty((3, 3)))


@njit(cache=True, nogil=True, error_model="numpy")
def _fk_jac_into(th, Rs, ps, ax, Ree, pee, with_jac, s, J, R, p, axes, orig, T):  # pragma: no cover - compiled
    """:func:`_fk_jac_one` on work arrays the caller owns: R (3, 3), p (3,), axes (8, 3),
    orig (8, 3), T (3, 3) (a loop of calls allocates nothing); with_jac False: s only,
    J left as it was. The full ``T = R R_k`` products stay (:func:`_walk`): dropping their exact 0
    and 1 factors, as :func:`_fk` does, flips the sign of exact zeros, which here reaches J
    through sin(+-pi)."""
    nj = Rs.shape[0]
    _walk(th, Rs, ps, ax, R, p, axes, orig, T)
    ee_pose(R, p, Ree, pee, T, s)
    if not with_jac:
        return
    cp, sp, cy, sy = math.cos(s[4]), math.sin(s[4]), math.cos(s[5]), math.sin(s[5])
    for k in range(nj):
        w0, w1, w2 = axes[k, 0], axes[k, 1], axes[k, 2]
        r0, r1, r2 = s[0] - orig[k, 0], s[1] - orig[k, 1], s[2] - orig[k, 2]
        J[0, k] = w1 * r2 - w2 * r1
        J[1, k] = w2 * r0 - w0 * r2
        J[2, k] = w0 * r1 - w1 * r0
        t = (cy * w0 + sy * w1) / cp
        J[3, k] = t
        J[4, k] = -sy * w0 + cy * w1
        J[5, k] = w2 + sp * t


@njit(cache=True, nogil=True)
def _wrap(a):  # pragma: no cover - compiled
    w = a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))
    return math.pi if w == -math.pi else w


@njit(cache=True, nogil=True, error_model="numpy")
def _dls(theta, target, iters, lam2, Rs, ps, ax, Ree, pee, err_out):  # pragma: no cover - compiled
    N, nj = theta.shape
    s = np.empty(6)
    J = np.empty((6, nj))
    A = np.empty((6, 7))
    e = np.empty(6)
    R, p, axes, orig, T = np.empty((3, 3)), np.empty(3), np.empty((nj, 3)), np.empty((nj, 3)), np.empty((3, 3))
    for n in range(N):
        for it in range(iters + 1):  # the last pass needs the pose error only, not J
            _fk_jac_into(theta[n], Rs, ps, ax, Ree, pee, it < iters, s, J, R, p, axes, orig, T)
            for i in range(6):
                e[i] = target[i] - s[i]
            for i in range(3, 6):
                e[i] = _wrap(e[i])
            if it == iters:
                break
            # (J J' + lam2 I) x = e, Gauss-Jordan with partial pivoting; theta += J' x
            for i in range(6):  # symmetric: A[j, i] sums the same products in the same order
                for j in range(i, 6):
                    acc = lam2 if i == j else 0.0
                    for k in range(nj):
                        acc += J[i, k] * J[j, k]
                    A[i, j] = acc
                    A[j, i] = acc
                A[i, 6] = e[i]
            for col in range(6):
                piv = col
                for r in range(col + 1, 6):
                    if abs(A[r, col]) > abs(A[piv, col]):
                        piv = r
                if piv != col:
                    for j in range(7):
                        A[col, j], A[piv, j] = A[piv, j], A[col, j]
                inv = 1.0 / A[col, col]
                for j in range(col, 7):
                    A[col, j] *= inv
                for r in range(6):
                    if r != col and A[r, col] != 0.0:
                        f = A[r, col]
                        for j in range(col, 7):
                            A[r, j] -= f * A[col, j]
            for k in range(nj):
                acc = 0.0
                for i in range(6):
                    acc += J[i, k] * A[i, 6]
                theta[n, k] += acc
        for i in range(6):
            err_out[n, i] = -e[i]


class FastDLS:
    """Compiled damped least squares onto a pose, same contract as
    :func:`services.sampler.generators.dls_refine` (equal to it to 1e-9, tested)."""

    def __init__(self, model: FetchModel):
        self.chain = chain(model)
        self(np.zeros((1, NTHETA)), np.zeros(6), iters=1)  # compile / load the cache now

    def __call__(self, theta: np.ndarray, s_target: np.ndarray, iters: int = 4, damping: float = 1e-3):
        th = np.array(theta, dtype=np.float64, order="C")
        err = np.empty((th.shape[0], 6))
        _dls(th, np.ascontiguousarray(s_target, dtype=np.float64), int(iters), float(damping) ** 2, *self.chain, err)
        return th, err

    def fk_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s (N, 6), J (N, 6, 8)) — for tests against Pinocchio."""
        th = np.ascontiguousarray(np.atleast_2d(theta), dtype=np.float64)
        s = np.empty((len(th), 6))
        J = np.empty((len(th), 6, NTHETA))
        for n in range(len(th)):
            _fk_jac_one(th[n], *self.chain, s[n], J[n])
        return s, J
