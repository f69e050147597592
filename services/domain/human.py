"""The human disturbance of eq. (1): ``omega ~ N(alpha, Sigma)`` per step, mapped by D.

Defaults of Section 5.2 with DESIGN decision 4: ``alpha_w`` in metres per step, the entries of
``sigma_std`` per-step standard deviations scaled by eta (``Sigma = diag((eta std)^2)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.domain.errors import check_array, check_spd
from services.domain.robot import NPOSE

ALPHA = (0.0035, 0.0055, 0.0027)
"""alpha_w (3,): mean drift of the human per step (m)."""
SIGMA_STD = (0.011, 0.02, 0.013)
"""Per-step standard deviations (m) of the disturbance at eta = 1 (DESIGN decision 4)."""
ETA = 0.3
"""Disturbance strength of the paper's default cells."""

D_DEFAULT = np.vstack([np.eye(3), np.zeros((3, 3))])
"""Disturbance map D = [I3 0]' (6, 3): the human disturbs position only."""


@dataclass(frozen=True, eq=False)
class Disturbance:
    """Human disturbance ``omega ~ N(alpha, Sigma)`` per step, mapped by D (6, 3)."""

    alpha: np.ndarray
    Sigma: np.ndarray
    D: np.ndarray = field(default_factory=D_DEFAULT.copy)

    def __post_init__(self):
        D = check_array("D", self.D, (NPOSE, None))
        m = D.shape[1]
        alpha = check_array("alpha", self.alpha, (m,))
        Sigma = check_spd("Sigma", check_array("Sigma", self.Sigma, (m, m)), semi=True)
        object.__setattr__(self, "D", D)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "Sigma", Sigma)

    @classmethod
    def none(cls) -> "Disturbance":
        """alpha = 0, Sigma = 0 (the NHU methods)."""
        return cls(alpha=np.zeros(3), Sigma=np.zeros((3, 3)))




def disturbance(eta: float = ETA, alpha=ALPHA, sigma_std=SIGMA_STD, sigma_is_std: bool = True) -> Disturbance:
    """(alpha, Sigma) of strength ``eta``: ``Sigma = diag((eta std)^2)`` (DESIGN decision 4), or the
    paper's literal ``Sigma = eta diag(std)`` with ``sigma_is_std=False``."""
    s = np.asarray(sigma_std, dtype=float)
    Sigma = np.diag((eta * s) ** 2) if sigma_is_std else eta * np.diag(s)
    return Disturbance(alpha=np.asarray(alpha, dtype=float), Sigma=Sigma)
