"""Statistics of the CVAE report: pose and joint errors, diversity, and the summaries of each table.

Definitions used throughout:

* pose error ``e = f(theta) - f(theta0)`` (6,), orientation components wrapped to (-pi, pi];
* pose MSE ``mean(e**2)`` over the 6 components (what the sampler filters on, <= 0.02);
* joint MSE ``mean((theta - theta0)**2)`` over the 8 joints (continuous joints wrapped);
* pose RMSE of a generator: ``sqrt(mean(e**2))`` pooled over all kept candidates' 6 components;
* diversity: mean pairwise Euclidean joint distance within one candidate set (wrapped).

Summaries are ``{"mean", "std" (ddof 0), "n"}`` (:func:`mean_std`), ``None`` entries skipped.
"""

from __future__ import annotations

import numpy as np

from experiments.paper_data import PAPER_FIG4C_RANGE, PAPER_TABLE1, PAPER_TABLE1_MSE_RANGE
from services.domain.robot import FetchModel, wrap_angle

JOINTS = ("phi", "theta2", "theta3", "theta4", "theta5", "theta6", "theta7", "theta8")
POSE = ("x", "y", "z", "roll", "pitch", "yaw")
#: A printed MSE of the paper 'matches' a recomputed one within this (rounding of 3-decimal poses).
MATCH_TOL = 5e-5


def pose_errors(model: FetchModel, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N, 6) ``f(theta) - s`` with wrapped orientation (exact Pinocchio FK); ``theta`` (N, 8) or (8,), rad."""
    e = model.fk(np.atleast_2d(theta)) - s
    e[:, 3:] = wrap_angle(e[:, 3:])
    return e


def joint_delta(model: FetchModel, theta: np.ndarray, theta0: np.ndarray) -> np.ndarray:
    """(N, 8) ``theta - theta0`` (rad), continuous joints wrapped."""
    return model.wrapped_delta(np.atleast_2d(theta), theta0)


def diversity(model: FetchModel, theta: np.ndarray) -> float | None:
    """Mean pairwise joint distance (rad) within a (N, 8) set (None for fewer than 2 candidates)."""
    n = len(theta)
    if n < 2:
        return None
    dist = np.linalg.norm(model.wrapped_delta(theta[:, None, :], theta[None, :, :]), axis=2)
    return float(dist[np.triu_indices(n, 1)].mean())


def mean_std(x) -> dict:
    """``{"mean", "std", "n"}`` of the non-None values (std with ddof 0); mean = std = None when empty."""
    x = np.asarray([v for v in x if v is not None], dtype=float)
    if len(x) == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(len(x))}


# ---------------------------------------------------------------------------------- Table 1
def table1_rows(model: FetchModel, theta: np.ndarray, theta0: np.ndarray) -> list[dict]:
    """One row per candidate of ``theta`` (N, 8): joints, pose (6,), pose MSE, max |e|, joint MSE."""
    e = pose_errors(model, theta, model.fk(theta0))
    s = model.fk(theta)
    dj = joint_delta(model, theta, theta0)
    return [{"sample": i + 1, "theta": theta[i].tolist(), "pose": s[i].tolist(),
             "pose_mse": float(np.mean(e[i] ** 2)), "pose_maxabs": float(np.max(np.abs(e[i]))),
             "joint_mse": float(np.mean(dj[i] ** 2))} for i in range(len(theta))]


def table1_summary(rows: list[dict]) -> dict:
    """Ranges and medians of the rows' pose and joint MSE."""
    pm = [r["pose_mse"] for r in rows]
    jm = [r["joint_mse"] for r in rows]
    return {"pose_mse_range": [float(min(pm)), float(max(pm))], "pose_mse_median": float(np.median(pm)),
            "joint_mse_range": [float(min(jm)), float(max(jm))], "joint_mse_median": float(np.median(jm))}


def paper_table1_check() -> dict:
    """Recompute both candidate definitions of the paper's Table 1 'MSE' column from its own rows.

    Pose MSE: mean over the 6 pose components of each row's s minus the Given row's s (orientation
    wrapped); joint MSE: mean over the 8 joints (not wrapped, as printed). Rows are 1-based.
    """
    P = np.array([r[:14] for r in PAPER_TABLE1], dtype=float)
    pj = P[1:, :8] - P[0, :8]
    pe = P[1:, 8:] - P[0, 8:]
    pe[:, 3:] = wrap_angle(pe[:, 3:])
    printed = np.array([r[14] for r in PAPER_TABLE1[1:]], dtype=float)
    pose_mse, joint_mse = np.mean(pe**2, axis=1), np.mean(pj**2, axis=1)
    return {
        "printed_mse_range": list(PAPER_TABLE1_MSE_RANGE), "fig4c_range": list(PAPER_FIG4C_RANGE),
        "recomputed_pose_mse_range": [float(pose_mse.min()), float(pose_mse.max())],
        "recomputed_joint_mse_range": [float(joint_mse.min()), float(joint_mse.max())],
        "printed_vs_recomputed_pose_mse_maxabs": float(np.max(np.abs(printed - pose_mse))),
        "printed_vs_recomputed_joint_mse_maxabs": float(np.max(np.abs(printed - joint_mse))),
        "pose_mse_rows": pose_mse.tolist(),
        "rows_matching_pose_mse": int(np.sum(np.abs(printed - pose_mse) <= MATCH_TOL)),
        "rows_matching_joint_mse": int(np.sum(np.abs(printed - joint_mse) <= MATCH_TOL)),
        "rows_not_matching_pose_mse": [int(i + 1) for i in np.where(np.abs(printed - pose_mse) > MATCH_TOL)[0]],
    }


# ---------------------------------------------------------------------------------- comparison
def generator_summary(errs: list[np.ndarray], maxabs: list[np.ndarray], divs: list, kept: list[int],
                      times_s: list[float], K: int, n_configs: int, fallbacks: int) -> dict:
    """Pose accuracy, diversity, validity and timing of one generator over ``n_configs`` calls.

    ``errs``: per non-fallback call the (k, 6) pose errors; ``maxabs``: their (k,) max |e|;
    ``divs``: per call the diversity (rad); ``kept``: per call the candidates kept (0 on
    fallback); ``times_s``: per call the wall time (s), reported in ms.
    """
    E = np.vstack(errs) if errs else np.zeros((0, 6))
    M = np.concatenate(maxabs) if maxabs else np.zeros(0)
    t = np.asarray(times_s) * 1e3
    return {
        "configs": int(n_configs), "K": K,
        "pose_rmse": float(np.sqrt(np.mean(E**2))) if len(E) else None,
        "pose_mse_mean": float(np.mean(np.mean(E**2, axis=1))) if len(E) else None,
        "pose_maxabs_median": float(np.median(M)) if len(M) else None,
        "pose_maxabs_max": float(np.max(M)) if len(M) else None,
        "frac_maxabs_above_1e-6": float(np.mean(M > 1e-6)) if len(M) else None,
        "diversity": mean_std(divs),
        "fraction_valid": float(np.mean(np.asarray(kept) / K)),
        "fallback_rate": fallbacks / n_configs,
        "time_ms_p50": float(np.percentile(t, 50)), "time_ms_p99": float(np.percentile(t, 99)),
    }


# ---------------------------------------------------------------------------------- closed loop
def episode_terms(r, Q: np.ndarray, R: np.ndarray) -> dict:
    """Eq. (20) split of one episode: tracking sum e'Qe, control sum u'Ru, pose = the rest.

    ``r.e`` : (T, 6) tracking errors, ``r.u`` : (T, 9) applied commands, ``Q`` (6, 6), ``R`` (9, 9).
    """
    track = float(np.einsum("ti,ij,tj->", r.e, Q, r.e))
    ctrl = float(np.einsum("ti,ij,tj->", r.u, R, r.u))
    return {"total_cost": float(r.total_cost), "tracking_error_m": float(r.tracking_error),
            "tracking_term": track, "control_term": ctrl, "pose_term": float(r.total_cost) - track - ctrl}


def closed_loop_summary(per: list[dict]) -> dict:
    """:func:`mean_std` over seeds of each eq. (20) term of :func:`episode_terms`."""
    keys = ("total_cost", "tracking_error_m", "tracking_term", "control_term", "pose_term")
    return {k: mean_std([p[k] for p in per]) for k in keys}
