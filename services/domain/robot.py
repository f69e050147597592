"""Kinematic model of the Fetch mobile manipulator for DARC, loaded with Pinocchio.

The joint vector of the paper is ``theta = [phi, q2, ..., q8]`` (8,): the base heading
``phi`` followed by the seven arm joints. The model is built from our own URDF
(``services/domain/urdf/fetch.urdf``, written from ``shared/fetch_kinematics.md``) with a
revolute-z root joint standing for the heading, and reduced by locking the wheels and the
torso at a configured height.

The end-effector pose ``s = [x, y, z, roll, pitch, yaw]`` (6,) is the pose of
``gripper_link`` in the frame Xi, which sits at the base origin, moves with the base and does
not rotate (DESIGN decision 3). Orientation is ``R = Rz(yaw) Ry(pitch) Rx(roll)``, and the
Jacobian's orientation rows are Euler-angle rates (DESIGN decision 2):
``J = [J_v ; E(rpy)^-1 J_w]`` with ``J_v, J_w`` the world-aligned frame Jacobian.

Pinocchio conventions: the ``model`` is immutable and shared; each worker makes its own
``data`` through :meth:`FetchModel.create_data` (or uses the instance's default one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from services.domain.errors import check_array
from services.domain.jit import njit

NTHETA = 8
"""Length of theta = [phi, q2..q8]."""
NPOSE = 6
"""Length of s = [x, y, z, roll, pitch, yaw]."""
NU = 9
"""Length of u = [v, phi_dot, q2_dot..q8_dot]."""

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
EE_FRAME = "gripper_link"
THETA_NAMES = ("phi",) + ARM_JOINTS

#: Torso height (m) at which the paper's Table 1 'Given' configuration lands nearest the
#: paper's printed end-effector position; see ``darc model info``.
DEFAULT_TORSO = 0.0

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_clip = getattr(getattr(np, "_core", None), "umath", np).clip
"""The ufunc np.clip calls, without its Python wrappers (2.3 -> 0.4 us on a (9,) vector; the
same ufunc, so the same bits)."""


def default_urdf() -> Path:
    """Path of the shipped URDF."""
    return Path(str(resources.files("services.domain") / "urdf" / "fetch.urdf"))


@njit(cache=True, nogil=True)
def mod_two_pi(x):  # pragma: no cover - compiled
    """``x % (2 pi)`` of one float64 with Python's (numpy's remainder's) result, without fmod on
    (-2 pi, 4 pi) but at 0: there fmod(x, 2 pi) is x itself, or x - 2 pi exactly (Sterbenz) on
    [2 pi, 4 pi), and a negative remainder has 2 pi added, as Python does (tested bit for bit)."""
    if x > 0.0 and x < _TWO_PI:
        return x
    if x >= _TWO_PI and x < 2.0 * _TWO_PI:
        return x - _TWO_PI
    if x < 0.0 and x > -_TWO_PI:
        return x + _TWO_PI
    return x % _TWO_PI


@njit(cache=True, nogil=True)
def wrap_scalar(a):  # pragma: no cover - compiled
    """wrap_angle of one float64: the same two operations as the numpy path (the remainder by
    :func:`mod_two_pi`, numpy's remainder; equal bit for bit, tested)."""
    w = mod_two_pi(a + _PI) - _PI
    return _PI if w == -_PI else w


@njit(cache=True, nogil=True)
def _wrap_flat(a, out):  # pragma: no cover - compiled
    """wrap_angle of a (n,) float64 into out (n,)."""
    for i in range(a.shape[0]):
        out[i] = wrap_scalar(a[i])


@njit(cache=True, nogil=True)
def _wrapped_delta_1d(theta, ref, cont, out):  # pragma: no cover - compiled
    """FetchModel.wrapped_delta of theta (8,) and ref (8,) float64 into out (8,)."""
    for i in range(theta.shape[0]):
        d = theta[i] - ref[i]
        out[i] = wrap_scalar(d) if cont[i] else d


@njit(cache=True, nogil=True)
def clip_scalar(x, lo, hi):  # pragma: no cover - compiled
    """numpy's clip ufunc of one float64: NaN kept, then ``x > lo ? x : lo``, then
    ``x < hi ? x : hi`` (a bound equal to x is taken, signed zeros included)."""
    if x != x:
        return x
    x = x if x > lo else lo
    return x if x < hi else hi


@njit(cache=True, nogil=True)
def clip_bounded_1d(th, bounded, lo, hi):  # pragma: no cover - compiled
    """th (8,) float64 in place: each bounded joint i clipped to [lo[i], hi[i]] (:func:`clip_scalar`)."""
    for i in range(th.shape[0]):
        if bounded[i]:
            th[i] = clip_scalar(th[i], lo[i], hi[i])


@njit(cache=True, nogil=True)
def integrate_1d(theta, u, dt, u_max, bounded, lo, hi, th_out, uc_out):  # pragma: no cover - compiled
    """:meth:`FetchModel.integrate` of theta (8,) and u (9,) float64 into th_out (8,) and
    uc_out (9,), with its arithmetic: u clipped to +-u_max with the clip ufunc's comparisons
    (:func:`clip_scalar`), ``phi + dt phi_dot`` and ``q + dt q_dot``, then :func:`clip_bounded_1d`.
    Returns whether any element was clipped (``(uc != u).any()``)."""
    clipped = False
    for i in range(u.shape[0]):
        uc_out[i] = clip_scalar(u[i], -u_max[i], u_max[i])
        clipped = clipped or uc_out[i] != u[i]
    th_out[0] = theta[0] + dt * uc_out[1]
    for j in range(1, theta.shape[0]):
        th_out[j] = theta[j] + dt * uc_out[j + 1]
    clip_bounded_1d(th_out, bounded, lo, hi)
    return clipped


@njit(cache=True, nogil=True)
def within_rows(th, bounded, lo, hi, tol, out):  # pragma: no cover - compiled
    """:meth:`FetchModel.within_limits` of th (N, 8) into out (N,): ``lo - tol <= x <= hi + tol``
    on every bounded joint (NaN fails), the numpy statements' comparisons."""
    for n in range(th.shape[0]):
        ok = True
        for j in range(th.shape[1]):
            if bounded[j] and not (th[n, j] >= lo[j] - tol and th[n, j] <= hi[j] + tol):
                ok = False
        out[n] = ok


@njit(cache=True, nogil=True)
def _fill_q(th, q1, th1, q2, th2, q):  # pragma: no cover - compiled
    """Pinocchio's q (nq,) of one configuration th (8,): the revolute joints' angles, then
    (cos, sin) of the continuous ones (what :meth:`FetchModel.theta_to_q` writes)."""
    for i in range(q1.shape[0]):
        q[q1[i]] = th[th1[i]]
    for i in range(q2.shape[0]):
        c = th[th2[i]]
        q[q2[i]] = math.cos(c)
        q[q2[i] + 1] = math.sin(c)


def wrap_angle(a):
    """Wrap angles to (-pi, pi]. Works on scalars and arrays.

    A float64 array (the planner's and simulator's per-step calls) goes through one compiled
    loop instead of numpy's four calls, with the same arithmetic (issue 17)."""
    if type(a) is np.ndarray and a.dtype == np.float64 and a.ndim >= 1:
        out = np.empty(a.shape)
        _wrap_flat(a.reshape(-1), out.reshape(-1))
        return out
    a = np.asarray(a, dtype=float)
    w = np.mod(a + math.pi, 2.0 * math.pi)
    w -= math.pi
    if w.ndim == 0:
        return np.where(w == -math.pi, math.pi, w)
    w[w == -math.pi] = math.pi
    return w


@dataclass(frozen=True)
class RobotLimits:
    """Position and velocity limits in DARC's coordinates.

    Attributes
    ----------
    lower, upper : (8,)
        Position limits of theta. ``phi`` has none (it is treated relative to the current
        heading, DESIGN decision 8) and is given as ``-pi, pi`` *relative*; continuous arm
        joints get ``[-pi, pi]`` for sampling and the joint-limit penalty.
    continuous : (8,) bool
        True where the joint has no physical position limit (phi and the three roll joints).
    u_max : (9,)
        Velocity limits of ``u = [v, phi_dot, q2_dot..q8_dot]`` (m/s, rad/s).
    """

    lower: np.ndarray
    upper: np.ndarray
    continuous: np.ndarray
    u_max: np.ndarray


class FetchModel:
    """Fetch forward kinematics ``f(theta)`` and Jacobian ``J(theta)``, batched over N.

    Parameters
    ----------
    urdf : path, optional
        URDF file; defaults to the shipped one.
    torso : float
        Height of the prismatic torso joint (m), held fixed; within [0, 0.38615].
    base_v_max, base_w_max : float
        Base speed limits (m/s, rad/s); the robot description gives none.
    """

    def __init__(
        self,
        urdf: str | Path | None = None,
        torso: float = DEFAULT_TORSO,
        base_v_max: float = 1.0,
        base_w_max: float = 1.5,
    ):
        urdf = Path(urdf) if urdf is not None else default_urdf()
        if not urdf.is_file():
            raise FileNotFoundError(f"URDF not found: {urdf}")
        full = pin.buildModelFromUrdf(str(urdf), pin.JointModelRZ())
        tid = full.getJointId("torso_lift_joint")
        lo, hi = full.lowerPositionLimit[full.idx_qs[tid]], full.upperPositionLimit[full.idx_qs[tid]]
        if not (lo - 1e-12 <= torso <= hi + 1e-12):
            raise ValueError(f"torso: expected a height within [{lo}, {hi}] m but found {torso}")
        q_ref = pin.neutral(full)
        q_ref[full.idx_qs[tid]] = torso
        locked = [full.getJointId(n) for n in ("l_wheel_joint", "r_wheel_joint", "torso_lift_joint")]
        self.full_model = full
        self.model = pin.buildReducedModel(full, locked, q_ref)
        self.torso = float(torso)
        self.urdf = urdf
        m = self.model
        if m.nv != NTHETA:
            raise RuntimeError(f"reduced model: expected nv = {NTHETA} but found {m.nv}")
        self.ee_frame = m.getFrameId(EE_FRAME)
        # Map theta (nv coordinates) to Pinocchio's q (continuous joints use cos/sin pairs).
        self._idx_q = np.array([m.joints[j].idx_q for j in range(1, m.njoints)])
        self._nq_j = np.array([m.joints[j].nq for j in range(1, m.njoints)])
        # theta_to_q's index arrays: the one-q joints, then the (cos, sin) pairs
        self._th1, self._q1 = np.flatnonzero(self._nq_j == 1), self._idx_q[self._nq_j == 1]
        self._th2, self._q2 = np.flatnonzero(self._nq_j == 2), self._idx_q[self._nq_j == 2]
        self._q2s = self._q2 + 1
        names = tuple(m.names[1:])
        if names != ("root_joint",) + ARM_JOINTS:
            raise RuntimeError(f"reduced model joints: expected {('root_joint',) + ARM_JOINTS} but found {names}")
        continuous = self._nq_j == 2
        continuous[0] = True  # heading phi: unbounded
        lower = np.full(NTHETA, -math.pi)
        upper = np.full(NTHETA, math.pi)
        vel = np.empty(NTHETA)
        for i in range(NTHETA):
            j = i + 1
            iv = m.joints[j].idx_v
            vel[i] = m.velocityLimit[iv]
            if not continuous[i]:
                iq = m.joints[j].idx_q
                lower[i] = m.lowerPositionLimit[iq]
                upper[i] = m.upperPositionLimit[iq]
        vel[0] = base_w_max
        self.limits = RobotLimits(
            lower=lower, upper=upper, continuous=continuous,
            u_max=np.concatenate([[base_v_max], vel]),
        )
        self.data = m.createData()
        b = ~continuous  # clip_theta's bounded joints and their limits, taken once
        self._bounded, self._lo_b, self._hi_b = b, lower[b], upper[b]
        self._neg_u_max = -self.limits.u_max

    # ------------------------------------------------------------------ helpers
    def create_data(self) -> pin.Data:
        """A fresh Pinocchio ``Data`` for one worker."""
        return self.model.createData()

    def theta_to_q(self, theta: np.ndarray) -> np.ndarray:
        """Pinocchio configurations for a batch of theta.

        theta : (N, 8) -> q : (N, nq) with continuous joints as (cos, sin).
        """
        theta = np.atleast_2d(theta)
        q = np.empty((theta.shape[0], self.model.nq))
        q[:, self._q1] = theta[:, self._th1]
        c = theta[:, self._th2]
        q[:, self._q2] = np.cos(c)
        q[:, self._q2s] = np.sin(c)
        return q

    def _check_theta(self, theta) -> tuple[np.ndarray, bool]:
        arr = np.asarray(theta, dtype=float)
        single = arr.ndim == 1
        if single:
            return check_array("theta", arr, (NTHETA,))[None], True
        return check_array("theta", arr, (None, NTHETA)), False

    # ------------------------------------------------------------------ kinematics
    def placements(self, theta: np.ndarray, data: pin.Data | None = None):
        """End-effector position and rotation for a batch.

        theta : (N, 8) -> (p : (N, 3), Rot : (N, 3, 3)).
        """
        th, _ = self._check_theta(theta)
        data = data or self.data
        q = self.theta_to_q(th)
        p = np.empty((len(th), 3))
        Rot = np.empty((len(th), 3, 3))
        for n in range(len(th)):
            pin.framesForwardKinematics(self.model, data, q[n])
            M = data.oMf[self.ee_frame]
            p[n] = M.translation
            Rot[n] = M.rotation
        return p, Rot

    def fk(self, theta: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """Forward kinematics ``s = f(theta)`` in frame Xi.

        theta : (8,) or (N, 8) -> s : (6,) or (N, 6), ``[x, y, z, roll, pitch, yaw]``.
        """
        th, single = self._check_theta(theta)
        if single:
            return self.fk_unchecked(th[0], data)
        p, Rot = self.placements(th, data)
        return np.concatenate([p, rpy_from_matrix(Rot)], axis=1)

    def fk_unchecked(self, th: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """:meth:`fk` of one configuration th (8,), float64 and already checked -> s (6,): the
        same Pinocchio call and :func:`rpy_from_matrix` on a batch of one, without the batch's
        loop and copies (equal bit for bit, tested). The reference that the compiled
        ``fastfk.FastFK.pose`` of the plant and the sampler equals to the bit (tested)."""
        data = data or self.data
        q = np.empty(self.model.nq)
        _fill_q(th, self._q1, self._th1, self._q2, self._th2, q)
        pin.framesForwardKinematics(self.model, data, q)
        M = data.oMf[self.ee_frame]
        s = np.empty(6)
        s[:3] = M.translation
        R = M.rotation  # rpy_from_matrix's three arctan2 as one call on 3 lanes (equal bit for bit, tested)
        s[3:] = np.arctan2(np.array((R[2, 1], -R[2, 0], R[1, 0])), np.array((R[2, 2], np.hypot(R[0, 0], R[1, 0]), R[0, 0])))
        return s

    def fk_jacobian(self, theta: np.ndarray, data: pin.Data | None = None):
        """Forward kinematics and Euler-rate Jacobian together.

        theta : (8,) or (N, 8) -> (s : (N, 6), J : (N, 6, 8)) (leading N dropped for a single
        configuration). ``J[:, 3:]`` maps theta_dot to [roll, pitch, yaw] rates.
        """
        th, single = self._check_theta(theta)
        data = data or self.data
        q = self.theta_to_q(th)
        N = len(th)
        p = np.empty((N, 3))
        Rot = np.empty((N, 3, 3))
        Jw = np.empty((N, 6, NTHETA))
        model, fid, lwa = self.model, self.ee_frame, pin.LOCAL_WORLD_ALIGNED
        for n in range(N):
            Jw[n] = pin.computeFrameJacobian(model, data, q[n], fid, lwa)
            pin.updateFramePlacement(model, data, fid)
            M = data.oMf[fid]
            p[n] = M.translation
            Rot[n] = M.rotation
        rpy = rpy_from_matrix(Rot)
        J = Jw.copy()
        J[:, 3:, :] = np.einsum("nij,njk->nik", euler_rate_inverse(rpy), Jw[:, 3:, :])
        s = np.concatenate([p, rpy], axis=1)
        if single:
            return s[0], J[0]
        return s, J

    def jacobian(self, theta: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """Euler-rate Jacobian ``J(theta)``: (8,) -> (6, 8) or (N, 8) -> (N, 6, 8)."""
        return self.fk_jacobian(theta, data)[1]

    def link_placements(self, theta: np.ndarray, base_xy=(0.0, 0.0)) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World pose ``(R (3, 3), p (3,))`` of every URDF link for one configuration.

        theta : (8,) with the torso at the model's height and the wheels at zero; the base at
        ``base_xy`` (the heading is theta[0]).
        """
        th, _ = self._check_theta(theta)
        th = th[0]
        fm = self.full_model
        q = pin.neutral(fm)
        q[fm.idx_qs[fm.getJointId("torso_lift_joint")]] = self.torso
        q[fm.idx_qs[fm.getJointId("root_joint")]] = th[0]
        for name, val in zip(ARM_JOINTS, th[1:]):
            j = fm.joints[fm.getJointId(name)]
            if j.nq == 1:
                q[j.idx_q] = val
            else:
                q[j.idx_q], q[j.idx_q + 1] = math.cos(val), math.sin(val)
        data = fm.createData()
        pin.framesForwardKinematics(fm, data, q)
        off = np.array([base_xy[0], base_xy[1], 0.0])
        out = {}
        for fid, fr in enumerate(fm.frames):
            if fr.type == pin.FrameType.BODY:
                M = data.oMf[fid]
                out[fr.name] = (M.rotation.copy(), M.translation + off)
        return out

    def clip_theta(self, theta: np.ndarray, phi_ref: float | np.ndarray = 0.0) -> np.ndarray:
        """Clip bounded joints to their limits (continuous joints and phi are left alone)."""
        return self._clip_bounded(np.array(theta, dtype=float))

    def _clip_bounded(self, th: np.ndarray) -> np.ndarray:
        """:meth:`clip_theta` in place on ``th`` (float64, ..., 8), which it returns."""
        if th.shape == (NTHETA,):  # one configuration (the plant's every step): one compiled pass
            clip_bounded_1d(th, self._bounded, self.limits.lower, self.limits.upper)
            return th
        b = self._bounded
        th[..., b] = _clip(th[..., b], self._lo_b, self._hi_b)
        return th

    def wrapped_delta(self, theta: np.ndarray, theta_ref: np.ndarray) -> np.ndarray:
        """``theta - theta_ref`` with phi and the continuous joints wrapped to (-pi, pi]; shapes
        (..., 8) that broadcast, e.g. (N, 8) and (8,). The one definition of a joint-space
        difference: the planner's pose changes, the simulator's pose cost, the reports."""
        cont = self.limits.continuous
        if (type(theta) is np.ndarray and type(theta_ref) is np.ndarray and theta.shape == theta_ref.shape == (NTHETA,)
                and theta.dtype == theta_ref.dtype == np.float64):
            out = np.empty(NTHETA)
            _wrapped_delta_1d(theta, theta_ref, cont, out)
            return out
        delta = np.array(theta, dtype=float) - theta_ref
        delta[..., cont] = wrap_angle(delta[..., cont])
        return delta

    def saturate(self, u: np.ndarray) -> np.ndarray:
        """u (9,) (or (..., 9)) clipped element-wise to +-``u_max``: the velocity the plant applies."""
        return _clip(u, self._neg_u_max, self.limits.u_max)

    def integrate(self, theta: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One step of the joint part of eq. (2) under the robot's limits.

        theta : (8,) [phi, q2..q8]; u : (9,) [v, phi_dot, q2_dot..q8_dot]; dt : s.
        Returns (theta_next (8,), u_applied (9,)): u saturated element-wise to ``u_max``, then
        phi += dt phi_dot and the arm integrated and clipped to its position limits. The plant
        steps with this function and the planner predicts the next configuration with it, so
        the two agree to the bit when the plant follows the command.
        """
        if (type(theta) is np.ndarray and type(u) is np.ndarray and theta.shape == (NTHETA,) and u.shape == (NU,)
                and theta.dtype == u.dtype == np.float64):  # one step (the plant's, the planner's): compiled
            th, uc = np.empty(NTHETA), np.empty(NU)
            lim = self.limits
            integrate_1d(theta, u, float(dt), lim.u_max, self._bounded, lim.lower, lim.upper, th, uc)
            return th, uc
        uc = self.saturate(u)
        th = np.array(theta, dtype=float)
        th[0] += dt * uc[1]
        th[1:] += dt * uc[2:]
        return self._clip_bounded(th), uc  # clip_theta, on the copy made here

    def within_limits(self, theta: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean (N,) : bounded joints within their limits (continuous joints always pass)."""
        if type(theta) is np.ndarray and theta.dtype == np.float64 and theta.shape[-1:] == (NTHETA,) and theta.ndim <= 2:
            th = theta.reshape(-1, NTHETA)  # the planner's one-row checks: one compiled pass, the same comparisons
            out = np.empty(len(th), dtype=np.bool_)
            within_rows(th, self._bounded, self.limits.lower, self.limits.upper, float(tol), out)
            return out
        th = np.atleast_2d(theta)
        b = ~self.limits.continuous
        return ((th[:, b] >= self.limits.lower[b] - tol) & (th[:, b] <= self.limits.upper[b] + tol)).all(axis=1)

    def random_theta(self, rng: np.random.Generator, n: int, margin: float = 0.0) -> np.ndarray:
        """Uniform random configurations within limits (phi in [-pi, pi]); (n, 8)."""
        lo = self.limits.lower + margin
        hi = self.limits.upper - margin
        return rng.uniform(lo, hi, size=(n, NTHETA))


def rpy_from_matrix(Rot: np.ndarray) -> np.ndarray:
    """ZYX Euler angles of rotation matrices, ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Rot : (N, 3, 3) -> rpy : (N, 3). Same convention as ``pinocchio.rpy.matrixToRpy``,
    vectorised over N (checked against it in the tests).
    """
    out = np.empty((Rot.shape[0], 3))
    out[:, 0] = np.arctan2(Rot[:, 2, 1], Rot[:, 2, 2])
    out[:, 1] = np.arctan2(-Rot[:, 2, 0], np.hypot(Rot[:, 0, 0], Rot[:, 1, 0]))
    out[:, 2] = np.arctan2(Rot[:, 1, 0], Rot[:, 0, 0])
    return out


def euler_rate_inverse(rpy: np.ndarray) -> np.ndarray:
    """``E(rpy)^-1`` mapping world angular velocity to ZYX Euler-angle rates.

    rpy : (N, 3) -> (N, 3, 3). Same as ``pinocchio.rpy.computeRpyJacobianInverse(rpy,
    pinocchio.WORLD)``, vectorised over N. Singular at pitch = +-pi/2.
    """
    _, p, y = rpy[:, 0], rpy[:, 1], rpy[:, 2]
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    E = np.zeros((len(rpy), 3, 3))
    E[:, 0, 0] = cy / cp
    E[:, 0, 1] = sy / cp
    E[:, 1, 0] = -sy
    E[:, 1, 1] = cy
    E[:, 2, 0] = cy * sp / cp
    E[:, 2, 1] = sy * sp / cp
    E[:, 2, 2] = 1.0
    return E
