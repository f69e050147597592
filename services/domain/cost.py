"""The cost of the DARC paper: weights of problem (5) and the running cost of eq. (20).

``C_total = sum_{t=1}^{T} e(t)' Q e(t) + u(t)' R u(t) + kappa |theta_bar*(t) - theta(t)|^2`` with
``u`` the command the plant applied (after its saturation) and ``theta`` the configuration the
plan started from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.domain.errors import DarcValueError, check_array, check_spd
from services.domain.jit import njit
from services.domain.robot import NPOSE, NU, wrap_angle, wrap_scalar

DT = 0.1
"""Control period (s) of the paper."""
Q_WEIGHT = 1500.0
"""Q = Q_WEIGHT I6 (Section 5.2, N experiments)."""


@dataclass(frozen=True, eq=False)
class CostWeights:
    """Weights of problem (5), validated.

    Attributes
    ----------
    Q : (6, 6)  tracking weight, symmetric PSD.
    R : (9, 9)  control weight, symmetric PD.
    kappa : float >= 0   weight of ``|theta_bar - theta0|^2``.
    w_theta : float >= 0 weight of the joint-limit penalty.
    """

    Q: np.ndarray
    R: np.ndarray
    kappa: float = 1.0
    w_theta: float = 1.0

    def __post_init__(self):
        Q = check_spd("Q", check_array("Q", self.Q, (NPOSE, NPOSE)), semi=True)
        R = check_spd("R", check_array("R", self.R, (NU, NU)), semi=False)
        for name in ("kappa", "w_theta"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise DarcValueError(f"{name}: expected a finite value >= 0 but found {v}")
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", R)

    @classmethod
    def paper(cls, q: float = 1500.0) -> "CostWeights":
        """Q = q I6, R = I9, kappa = w_theta = 1 (Section 5.2)."""
        return cls(Q=q * np.eye(NPOSE), R=np.eye(NU), kappa=1.0, w_theta=1.0)


@njit(cache=True, nogil=True)
def _pose_error_1d(s, r, out):  # pragma: no cover - compiled
    """:func:`pose_error` of s (6,) and r (6,) float64 into out (6,), with its arithmetic."""
    for i in range(3):
        out[i] = s[i] - r[i]
    for i in range(3, 6):
        out[i] = wrap_scalar(s[i] - r[i])


def pose_error(s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``e = s - r`` with orientation wrapped to (-pi, pi]; (..., 6)."""
    if (type(s) is np.ndarray and type(r) is np.ndarray and s.shape == r.shape == (NPOSE,)
            and s.dtype == r.dtype == np.float64):  # one pose (the simulator's every step): compiled
        out = np.empty(NPOSE)
        _pose_error_1d(s, r, out)
        return out
    e = np.asarray(s, dtype=float) - np.asarray(r, dtype=float)
    e[..., 3:] = wrap_angle(e[..., 3:])
    return e



def stage_cost(e: np.ndarray, u: np.ndarray, dtheta: np.ndarray, weights: CostWeights) -> np.ndarray:
    """The three terms of eq. (20) at one step: (e' Q e, u' R u, kappa |dtheta|^2) : (3,).

    e : (6,) pose error after the step, u : (9,) applied command, dtheta : (8,) wrapped
    ``theta_bar* - theta``.
    """
    return np.array([e @ weights.Q @ e, u @ weights.R @ u, weights.kappa * dtheta @ dtheta])
