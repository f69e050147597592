"""The planner's control step without the network: reference windows and their fallbacks."""

from __future__ import annotations

import numpy as np

from services.domain.robot import NPOSE


def window_from_poses(observed: np.ndarray, poses: np.ndarray, H: int) -> np.ndarray:
    """[r(k), r(k+1..k+H)] : (H+1, 6) from the observed pose (6,) and forecast poses (n, 6);
    past the last forecast pose the last pose is held."""
    idx = np.minimum(np.arange(H), len(poses) - 1)
    return np.vstack([np.asarray(observed)[None], poses[idx]])


def window_from_forecast(fc: dict, H: int) -> np.ndarray:
    """[r(k), r(k+1..k+H)] from a forecast message (see :func:`window_from_poses`)."""
    return window_from_poses(fc["observed"], fc["poses"], H)


def window_constant_velocity(human: list[dict], H: int) -> np.ndarray | None:
    """Fallback window from the last two observed poses (None if fewer than one)."""
    if not human:
        return None
    r = human[-1]["pose"]
    v = (r - human[-2]["pose"]) / max(1, human[-1]["step"] - human[-2]["step"]) if len(human) == 2 else np.zeros(NPOSE)
    return r[None] + np.arange(H + 1)[:, None] * v[None]
