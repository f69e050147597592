"""Fused, compiled evaluation of a whole candidate set (steps 4-10 of Algorithm 1).

The compiled chain (:func:`services.domain.fastfk.frame_jacobians`, read from the Pinocchio model
and equal to Pinocchio's frame placement and LOCAL_WORLD_ALIGNED Jacobian to the bit) gives every
candidate's frame and Jacobian in one call; a second numba call then does the rest: ZYX Euler angles and Euler-rate rows
(DESIGN decision 2), ``B(theta_bar)`` (eq. (4)), ``e0``, the terminal cost ``c(H)`` and the
Riccati recursion of :func:`services.planner.riccati._kernel`. Equal to the step-by-step path
(:meth:`services.planner.core.Planner.evaluate` with ``evaluator="numpy"``) to 1e-9 (tests).
"""

from __future__ import annotations

import math

import numpy as np

from services.domain.fastfk import chain, frame_jacobians
from services.domain.jit import njit
from services.domain.robot import NPOSE, NTHETA, NU, FetchModel, wrap_scalar
from services.planner.riccati import _kernel

TWO_PI = 2.0 * math.pi


@njit(cache=True, nogil=True)
def _wrap(a):  # pragma: no cover - compiled
    w = a - TWO_PI * math.floor((a + math.pi) / TWO_PI)
    return math.pi if w == -math.pi else w


@njit(cache=True, nogil=True)
def _fused(M, Jw, cand, theta0, base_xy, r0, d, lower, upper, cont, dt, kappa, w_theta,
           Rinv, Q, DSD, B, e0, cH, J_out, P0, q0):  # pragma: no cover - compiled
    N = cand.shape[0]
    for n in range(N):
        R = M[n]
        roll = math.atan2(R[2, 1], R[2, 2])
        pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
        yaw = math.atan2(R[1, 0], R[0, 0])
        cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
        # B = dt [[cos phi, sin phi, 0...]' | J], J rows 3..5 = E^-1 J_w
        for i in range(6):
            B[n, i, 0] = 0.0
        B[n, 0, 0] = dt * math.cos(cand[n, 0])
        B[n, 1, 0] = dt * math.sin(cand[n, 0])
        for j in range(NTHETA):
            wx, wy, wz = Jw[n, 3, j], Jw[n, 4, j], Jw[n, 5, j]
            B[n, 0, j + 1] = dt * Jw[n, 0, j]
            B[n, 1, j + 1] = dt * Jw[n, 1, j]
            B[n, 2, j + 1] = dt * Jw[n, 2, j]
            t = (cy * wx + sy * wy) / cp
            B[n, 3, j + 1] = dt * t
            B[n, 4, j + 1] = dt * (-sy * wx + cy * wy)
            B[n, 5, j + 1] = dt * (wz + sp * t)
        e0[n, 0] = R[0, 3] + base_xy[0] - r0[0]
        e0[n, 1] = R[1, 3] + base_xy[1] - r0[1]
        e0[n, 2] = R[2, 3] - r0[2]
        e0[n, 3] = _wrap(roll - r0[3])
        e0[n, 4] = _wrap(pitch - r0[4])
        e0[n, 5] = _wrap(yaw - r0[5])
        # c(H) = kappa |theta_bar - theta0|^2 + w_theta exp(-|theta_lim - theta_bar|^2)
        sq = 0.0
        dist2 = 0.0
        for i in range(NTHETA):
            delta = cand[n, i] - theta0[i]
            x = cand[n, i]
            if cont[i]:
                delta = _wrap(delta)
                x = _wrap(x)
            if i == 0:
                x = delta
            sq += delta * delta
            dl = min(x - lower[i], upper[i] - x)
            dist2 += dl * dl
        cH[n] = kappa * sq + w_theta * math.exp(-dist2)
    _kernel(B, Rinv, Q, d, DSD, e0, cH, J_out, P0, q0)


@njit(cache=True, nogil=True)
def _variant_extra(cand, theta0, cont, W, executed, bounded, lo, hi, limit_weight, margin,
                   heading_weight, psi, has_psi, out):  # pragma: no cover - compiled
    """The variant's part of c(H) of each candidate (N, 8) into out (N,): the numpy statements of
    ``Planner.variant_terminal`` (``extra = 0; += d'Wd; += w_l barrier; += w_h wrap(phi - psi)^2``)
    with their arithmetic in their order. d'Wd sums ``(d_i W_ij) d_j`` over i, then j, as einsum's
    loop does for the diagonal W the planner builds; the barrier's 4-term sum runs in joint order
    as numpy's reduction does (tests compare bit for bit)."""
    d = np.empty(cand.shape[1])
    for n in range(cand.shape[0]):
        e = 0.0
        if executed:
            for i in range(cand.shape[1]):
                x = cand[n, i] - theta0[i]
                d[i] = wrap_scalar(x) if cont[i] else x
            acc = 0.0
            for i in range(cand.shape[1]):
                for j in range(cand.shape[1]):
                    acc += d[i] * W[i, j] * d[j]
            e = e + acc
        if limit_weight > 0:
            s = 0.0
            first = True
            for i in range(cand.shape[1]):
                if bounded[i]:
                    t = cand[n, i]
                    m = min(t - lo[i], hi[i] - t)
                    y = 1.0 - m / margin
                    y = y if y > 0.0 else 0.0
                    s = y * y if first else s + y * y
                    first = False
            e = e + limit_weight * s
        if heading_weight > 0:
            if has_psi:
                w = wrap_scalar(cand[n, 0] - psi)
                e = e + heading_weight * (w * w)
            else:
                e = e + 0.0
        out[n] = e


@njit(cache=True, nogil=True)
def _feasible(theta0, u_total, u_max, bounded, lo, hi, dt):  # pragma: no cover - compiled
    """``Planner.feasible``: |u_total (H, 9)| within u_max (9,) and the bounded joints' path
    ``theta0 + dt cumsum(u)`` (sequential, as numpy's cumsum) within [lo, hi]."""
    H = u_total.shape[0]
    for k in range(H):
        for i in range(u_total.shape[1]):
            if abs(u_total[k, i]) > u_max[i]:
                return False
    for j in range(theta0.shape[0]):
        if not bounded[j]:
            continue
        c = 0.0
        for k in range(H):
            c = u_total[k, j + 1] if k == 0 else c + u_total[k, j + 1]
            p = theta0[j] + dt * c
            if not (p >= lo[j] and p <= hi[j]):
                return False
    return True


@njit(cache=True, nogil=True)
def lag_owed(theta0, base_xy, th_prev, xy_prev, u_prev, cont, dt, owed):  # pragma: no cover - compiled
    """The motion still owed to the last command (``Planner.lag_start``'s statements, their
    arithmetic): owed (8,) = ``u_prev[1:] - wrapped_delta(theta0, th_prev) / dt``; returns
    (max |owed| (NaN if any is NaN, as numpy's max), owed_v = ``u_prev[0] - moved / dt``) with
    ``moved = cos(phi_prev) dx + sin(phi_prev) dy``, numpy's two-term dot (tests)."""
    m = 0.0
    nan = False
    for i in range(theta0.shape[0]):
        x = theta0[i] - th_prev[i]
        if cont[i]:
            x = wrap_scalar(x)
        owed[i] = u_prev[i + 1] - x / dt
        a = abs(owed[i])
        if a != a:
            nan = True
        elif i == 0 or a > m:
            m = a
    moved = math.cos(th_prev[0]) * (base_xy[0] - xy_prev[0]) + math.sin(th_prev[0]) * (base_xy[1] - xy_prev[1])
    return (math.nan if nan else m), u_prev[0] - moved / dt


class FusedEvaluator:
    """Evaluate candidate sets for one model (its kinematic chain read from the Pinocchio model)."""

    def __init__(self, model: FetchModel):
        self.fm = model
        self._chain = chain(model)
        lim = model.limits
        self._lower = np.ascontiguousarray(lim.lower)
        self._upper = np.ascontiguousarray(lim.upper)
        self._cont = np.ascontiguousarray(lim.continuous)
        self._bounded = ~self._cont
        self._u_max = np.ascontiguousarray(lim.u_max, dtype=float)

    def __call__(self, cand, theta0, base_xy, r0, d, dt, kappa, w_theta, Rinv, Q, DSD):
        """cand : (N, 8) checked, finite -> (J* (N,), B (N, 6, 9), e0 (N, 6), cH (N,))."""
        N = cand.shape[0]
        Jw = np.empty((N, 6, NTHETA))
        M = np.empty((N, 3, 4))
        frame_jacobians(cand, *self._chain, M, Jw)
        B = np.empty((N, NPOSE, NU))
        e0 = np.empty((N, NPOSE))
        cH = np.empty(N)
        J = np.empty(N)
        P0 = np.empty((N, NPOSE, NPOSE))
        q0 = np.empty((N, NPOSE))
        _fused(M, Jw, cand, theta0, base_xy, r0, d, self._lower, self._upper, self._cont,
               float(dt), float(kappa), float(w_theta), Rinv, Q, DSD, B, e0, cH, J, P0, q0)
        return J, B, e0, cH

    def variant_extra(self, cand, theta0, W, executed, limit_weight, margin, heading_weight, psi):
        """:func:`_variant_extra` of cand (N, 8) checked -> (N,); psi None: no heading term."""
        out = np.empty(cand.shape[0])
        _variant_extra(np.ascontiguousarray(cand, dtype=float), theta0, self._cont, W, bool(executed),
                       self._bounded, self._lower, self._upper, float(limit_weight), float(margin),
                       float(heading_weight), 0.0 if psi is None else float(psi), psi is not None, out)
        return out

    def feasible(self, theta0, u_total, dt) -> bool:
        """:func:`_feasible` of theta0 (8,) and u_total (H, 9), float64."""
        return bool(_feasible(theta0, np.ascontiguousarray(u_total), self._u_max, self._bounded,
                              self._lower, self._upper, float(dt)))
