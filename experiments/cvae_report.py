"""CVAE evaluation (paper Section 5.1: Tables 1-2, Figure 4) and a comparison of the CVAE
sampler with the null-space stand-in, open loop and in the closed loop.

``experiment_cvae(out_dir, ...)`` writes ``REPORT.md``, ``results.json`` and ``figures/*.png``
under ``out_dir`` and returns the results dict; ``main(argv)`` is the command line
(``darc experiment cvae [--json]``, or ``python -m experiments.cvae_report``).

Definitions used throughout:

* pose error ``e = f(theta) - f(theta0)`` (6,), orientation components wrapped to (-pi, pi];
* pose MSE ``mean(e**2)`` over the 6 components (what the sampler filters on, <= 0.02);
* joint MSE ``mean((theta - theta0)**2)`` over the 8 joints (continuous joints wrapped);
* pose RMSE of a generator: ``sqrt(mean(e**2))`` pooled over all kept candidates' 6 components;
* diversity: mean pairwise Euclidean joint distance within one candidate set (wrapped).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from services.domain.robot import FetchModel, wrap_angle
from services.sampler.generators import NullSpaceGenerator
from services.sampler.collision import SelfCollision
from services.sampler.cvae import load_model
from services.sampler.sampler import DEFAULT_MODEL, CVAESampler

JOINTS = ("phi", "theta2", "theta3", "theta4", "theta5", "theta6", "theta7", "theta8")
POSE = ("x", "y", "z", "roll", "pitch", "yaw")
SAMPLE_COUNTS = (10, 30, 60, 100, 200)
HELDOUT_SEED = 2026  # training data used seed 0

#: Paper Table 1: 8 joint angles, s (x, y, z, roll, pitch, yaw), printed MSE ('Given' first, MSE None).
PAPER_TABLE1 = (
    (0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1, 0.987, 0.201, 1.105, 1.266, -0.046, -0.093, None),
    (0.017, 0.177, -0.301, -0.528, -0.454, -0.129, 0.814, 1.788, 1.003, 0.185, 1.103, 1.198, -0.036, -0.064, 0.00101),
    (0.023, 0.174, -0.199, -0.575, -0.497, -0.071, 0.844, 1.868, 1.020, 0.213, 1.018, 1.253, 0.064, -0.033, 0.00411),
    (0.005, 0.251, -0.275, -0.444, -0.428, -0.311, 0.711, 1.860, 1.002, 0.222, 1.114, 1.210, -0.122, -0.039, 0.00586),
    (-0.005, 0.217, -0.197, -0.381, -0.379, -0.236, 0.761, 1.791, 1.044, 0.174, 0.996, 1.224, 0.084, -0.075, 0.00581),
    (0.037, 0.250, -0.155, -0.548, -0.579, -0.265, 0.818, 1.905, 0.990, 0.291, 1.050, 1.183, -0.065, 0.006, 0.00492),
    (0.033, 0.158, -0.251, -0.464, -0.456, -0.140, 0.810, 1.709, 1.018, 0.181, 1.062, 1.159, 0.019, -0.054, 0.00340),
    (0.017, 0.195, -0.110, -0.355, -0.444, -0.246, 0.805, 1.830, 1.048, 0.181, 0.940, 1.267, 0.149, -0.075, 0.01162),
    (0.004, 0.153, -0.169, -0.410, -0.405, -0.193, 0.708, 1.730, 1.055, 0.143, 0.994, 1.167, 0.050, -0.074, 0.00661),
    (0.014, 0.137, -0.181, -0.431, -0.451, -0.114, 0.865, 1.814, 1.040, 0.137, 0.979, 1.294, 0.157, -0.100, 0.01077),
    (-0.005, 0.145, -0.133, -0.379, -0.452, -0.136, 0.829, 1.748, 1.053, 0.127, 0.947, 1.252, 0.175, -0.092, 0.01397),
    (0.011, 0.199, -0.256, -0.352, -0.430, -0.098, 0.818, 1.691, 1.020, 0.196, 1.046, 1.275, 0.082, 0.011, 0.00531),
    (0.005, 0.151, -0.175, -0.410, -0.383, -0.092, 0.781, 1.762, 1.055, 0.144, 0.958, 1.274, 0.163, -0.061, 0.01237),
    (0.035, 0.174, -0.279, -0.572, -0.463, -0.152, 0.817, 1.696, 1.004, 0.201, 1.090, 1.045, -0.040, -0.071, 0.00831),
    (-0.003, 0.245, -0.184, -0.489, -0.475, -0.098, 0.778, 1.845, 1.020, 0.252, 1.015, 1.289, 0.051, 0.041, 0.00661),
    (0.022, 0.273, -0.186, -0.548, -0.523, -0.174, 0.807, 1.832, 0.993, 0.301, 1.041, 1.171, -0.013, 0.045, 0.00721),
    (0.003, 0.112, -0.178, -0.636, -0.455, -0.126, 0.757, 1.812, 1.048, 0.127, 1.007, 1.092, 0.013, -0.131, 0.00900),
    (0.032, 0.238, -0.276, -0.448, -0.512, -0.050, 0.863, 1.701, 0.980, 0.276, 1.087, 1.237, 0.026, 0.086, 0.00734),
    (0.031, 0.166, -0.142, -0.458, -0.479, -0.270, 0.784, 1.727, 1.038, 0.178, 0.999, 1.065, 0.030, -0.099, 0.01009),
    (0.022, 0.180, -0.232, -0.454, -0.477, -0.045, 0.827, 1.798, 1.017, 0.212, 1.040, 1.322, 0.070, 0.020, 0.00576),
    (0.015, 0.182, -0.126, -0.376, -0.479, -0.114, 0.747, 1.762, 1.043, 0.206, 0.975, 1.294, 0.092, 0.028, 0.00908),
)

#: Paper Table 2: samples -> (time mean, time std (s), MSE mean, MSE std).
PAPER_TABLE2 = {10: (0.0011, 0.0001, 0.0215, 0.0057), 30: (0.0027, 0.0004, 0.0177, 0.0049),
                60: (0.0047, 0.0011, 0.0125, 0.0032), 100: (0.0061, 0.0019, 0.0103, 0.0015),
                200: (0.0112, 0.0031, 0.0099, 0.0010)}
PAPER_FIG4C_RANGE = (0.002, 0.014)
PAPER_TABLE1_MSE_RANGE = (0.00101, 0.01397)

QUICK = dict(trials=5, n_configs=20, loop_seeds=1, steps=30)


# ---------------------------------------------------------------------------------- helpers
def pose_errors(model: FetchModel, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N, 6) ``f(theta) - s`` with wrapped orientation (exact Pinocchio FK)."""
    e = model.fk(np.atleast_2d(theta)) - s
    e[:, 3:] = wrap_angle(e[:, 3:])
    return e


def joint_delta(model: FetchModel, theta: np.ndarray, theta0: np.ndarray) -> np.ndarray:
    d = np.atleast_2d(theta) - theta0
    c = model.limits.continuous
    d[:, c] = wrap_angle(d[:, c])
    return d


def diversity(model: FetchModel, theta: np.ndarray) -> float | None:
    """Mean pairwise joint distance within a set (None for fewer than 2 candidates)."""
    n = len(theta)
    if n < 2:
        return None
    d = theta[:, None, :] - theta[None, :, :]
    c = model.limits.continuous
    d[..., c] = wrap_angle(d[..., c])
    dist = np.linalg.norm(d, axis=2)
    return float(dist[np.triu_indices(n, 1)].mean())


def mean_std(x) -> dict:
    x = np.asarray([v for v in x if v is not None], dtype=float)
    if len(x) == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(len(x))}


def _fmt(v, nd=4):
    if v is None:
        return "n/a"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    a = abs(v)
    if a != 0 and (a < 10 ** (-nd) or a >= 1e5):
        return f"{v:.{max(nd - 1, 2)}e}"
    return f"{v:.{nd}f}"


def _pm(d, nd=4):
    return f"{_fmt(d['mean'], nd)} ± {_fmt(d['std'], nd)}" if d["mean"] is not None else "n/a"


# ---------------------------------------------------------------------------------- Table 1
def table1(net, model: FetchModel, theta0: np.ndarray, seed: int = 0) -> dict:
    sm = CVAESampler(net, fetch_model=model, n_samples=100, k=20, refine=False)
    cs = sm.generate(theta0, 20, seed)
    s0 = model.fk(theta0)
    e = pose_errors(model, cs.theta, s0)
    s = model.fk(cs.theta)
    dj = joint_delta(model, cs.theta, theta0)
    rows = []
    for i in range(len(cs.theta)):
        rows.append({"sample": i + 1, "theta": cs.theta[i].tolist(), "pose": s[i].tolist(),
                     "pose_mse": float(np.mean(e[i] ** 2)), "pose_maxabs": float(np.max(np.abs(e[i]))),
                     "joint_mse": float(np.mean(dj[i] ** 2))})
    # The paper's own rows: recompute both candidate definitions of its 'MSE' column.
    P = np.array([r[:14] for r in PAPER_TABLE1], dtype=float)
    pj = P[1:, :8] - P[0, :8]
    pe = P[1:, 8:] - P[0, 8:]
    pe[:, 3:] = wrap_angle(pe[:, 3:])
    printed = np.array([r[14] for r in PAPER_TABLE1[1:]], dtype=float)
    paper_pose_mse = np.mean(pe**2, axis=1)
    paper_joint_mse = np.mean(pj**2, axis=1)
    pm = [r["pose_mse"] for r in rows]
    jm = [r["joint_mse"] for r in rows]
    return {
        "seed": seed, "n_samples": 100, "K": 20, "refine": False, "counts": dict(sm.last_counts),
        "fallback": bool(cs.fallback), "note": cs.note,
        "given": {"theta": theta0.tolist(), "pose": s0.tolist(), "paper_pose": P[0, 8:].tolist()},
        "rows": rows,
        "pose_mse_range": [float(min(pm)), float(max(pm))], "pose_mse_median": float(np.median(pm)),
        "joint_mse_range": [float(min(jm)), float(max(jm))], "joint_mse_median": float(np.median(jm)),
        "joint_spread_std": np.std(cs.theta, axis=0).tolist(),
        "paper": {
            "printed_mse_range": list(PAPER_TABLE1_MSE_RANGE), "fig4c_range": list(PAPER_FIG4C_RANGE),
            "recomputed_pose_mse_range": [float(paper_pose_mse.min()), float(paper_pose_mse.max())],
            "recomputed_joint_mse_range": [float(paper_joint_mse.min()), float(paper_joint_mse.max())],
            "printed_vs_recomputed_pose_mse_maxabs": float(np.max(np.abs(printed - paper_pose_mse))),
            "printed_vs_recomputed_joint_mse_maxabs": float(np.max(np.abs(printed - paper_joint_mse))),
            "pose_mse_rows": paper_pose_mse.tolist(),
            "rows_matching_pose_mse": int(np.sum(np.abs(printed - paper_pose_mse) <= 5e-5)),
            "rows_matching_joint_mse": int(np.sum(np.abs(printed - paper_joint_mse) <= 5e-5)),
            "rows_not_matching_pose_mse": [int(i + 1) for i in np.where(np.abs(printed - paper_pose_mse) > 5e-5)[0]],
        },
    }


# ---------------------------------------------------------------------------------- Table 2
def table2(net, model: FetchModel, theta0: np.ndarray, trials: int = 100, counts=SAMPLE_COUNTS) -> dict:
    s0 = model.fk(theta0)
    out = []
    for n in counts:
        K = min(20, n)
        sm = CVAESampler(net, fetch_model=model, n_samples=n, k=K, refine=False)
        sm.generate(theta0, K, 10**6)  # warm-up (compiled kernels, caches); not timed
        times, mses, kept, fb = [], [], [], 0
        for t in range(trials):
            t0 = time.perf_counter()
            cs = sm.generate(theta0, K, 1000 * n + t)
            times.append(time.perf_counter() - t0)
            if cs.fallback:
                fb += 1
                kept.append(0)
                continue
            kept.append(len(cs.theta))
            mses.append(float(np.mean(pose_errors(model, cs.theta, s0) ** 2)))
        out.append({"samples": n, "K": K, "trials": trials, "time_s": mean_std(times), "pose_mse": mean_std(mses),
                    "kept": mean_std(kept), "fallbacks": fb,
                    "paper": dict(zip(("time_mean", "time_std", "mse_mean", "mse_std"), PAPER_TABLE2.get(n, (None,) * 4)))})
    return {"rows": out, "seeds": "1000 * samples + trial", "timed": "CVAESampler.generate (decode, limit and "
            "pose filter, selection, self-collision check), after one untimed warm-up call"}


# ---------------------------------------------------------------------------------- comparison
def heldout_configs(model: FetchModel, n: int, seed: int = HELDOUT_SEED, coll: SelfCollision | None = None):
    coll = coll or SelfCollision(model)
    rng = np.random.default_rng(seed)
    got, drawn = [], 0
    while sum(len(g) for g in got) < n:
        th = model.random_theta(rng, max(2 * n, 16))
        drawn += len(th)
        got.append(th[~coll.colliding(th)])
    th = np.vstack(got)[:n]
    return th, drawn


def compare_generators(gens: dict, model: FetchModel, configs: np.ndarray, K: int = 20,
                       coll: SelfCollision | None = None) -> dict:
    coll = coll or SelfCollision(model)
    res = {}
    for name, g in gens.items():
        g.generate(configs[0], K, 10**6)  # warm-up
        errs, times, kept, divs, maxabs = [], [], [], [], []
        fb = drops_coll = drops_lim = drops_pose = kept_coll = 0
        for i, th0 in enumerate(configs):
            t0 = time.perf_counter()
            cs = g.generate(th0, K, i)
            times.append(time.perf_counter() - t0)
            lc = getattr(g, "last_counts", None)
            if lc:
                drops_coll += lc["collision"]
                drops_lim += lc["off_limits"]
                drops_pose += lc["pose"]
            if cs.fallback:
                fb += 1
                kept.append(0)
                continue
            kept.append(len(cs.theta))
            e = pose_errors(model, cs.theta, model.fk(th0))
            errs.append(e)
            maxabs.append(np.max(np.abs(e), axis=1))
            divs.append(diversity(model, cs.theta))
            kept_coll += int(coll.colliding(cs.theta).sum())
        E = np.vstack(errs) if errs else np.zeros((0, 6))
        M = np.concatenate(maxabs) if maxabs else np.zeros(0)
        t = np.asarray(times) * 1e3
        res[name] = {
            "configs": int(len(configs)), "K": K,
            "pose_rmse": float(np.sqrt(np.mean(E**2))) if len(E) else None,
            "pose_mse_mean": float(np.mean(np.mean(E**2, axis=1))) if len(E) else None,
            "pose_maxabs_median": float(np.median(M)) if len(M) else None,
            "pose_maxabs_max": float(np.max(M)) if len(M) else None,
            "frac_maxabs_above_1e-6": float(np.mean(M > 1e-6)) if len(M) else None,
            "diversity": mean_std(divs),
            "fraction_valid": float(np.mean(np.asarray(kept) / K)),
            "fallback_rate": fb / len(configs),
            "time_ms_p50": float(np.percentile(t, 50)), "time_ms_p99": float(np.percentile(t, 99)),
            "self_collision_drops": int(drops_coll) if hasattr(g, "last_counts") else None,
            "off_limit_drops": int(drops_lim) if hasattr(g, "last_counts") else None,
            "pose_drops": int(drops_pose) if hasattr(g, "last_counts") else None,
            "kept_in_self_collision": kept_coll,
        }
    return res


def closed_loop(gens: dict, model: FetchModel, seeds, steps: int) -> dict:
    from services.planner.core import Planner, PlannerConfig
    from services.inprocess import EpisodeConfig, run_episode

    runs = [("NPO-HU", "NPO-HU", None)] + [(f"PO-HU + {name}", "PO-HU", g) for name, g in gens.items()]
    out = {}
    for label, meth, g in runs:
        pc = PlannerConfig(method=meth, H=8, q_weight=1500.0, eta=0.3)
        w = pc.weights()
        per = []
        for s in seeds:
            pl = Planner(pc, model=model, seed=s, generator=g)
            t0 = time.perf_counter()
            r = run_episode(EpisodeConfig(scenario="A", steps=steps, seed=s, planner=pc), model, planner=pl)
            wall = time.perf_counter() - t0
            track = float(np.einsum("ti,ij,tj->", r.e, w.Q, r.e))
            ctrl = float(np.einsum("ti,ij,tj->", r.u, w.R, r.u))
            per.append({"seed": int(s), "total_cost": float(r.total_cost), "tracking_error_m": float(r.tracking_error),
                        "tracking_term": track, "control_term": ctrl,
                        "pose_term": float(r.total_cost) - track - ctrl, "wall_s": wall,
                        "plan_p50_ms": float(np.median(r.timings) * 1e3)})
        out[label] = {"method": meth, "generator": label.split(" + ")[-1] if g is not None else None,
                      "total_cost": mean_std([p["total_cost"] for p in per]),
                      "tracking_error_m": mean_std([p["tracking_error_m"] for p in per]),
                      "tracking_term": mean_std([p["tracking_term"] for p in per]),
                      "control_term": mean_std([p["control_term"] for p in per]),
                      "pose_term": mean_std([p["pose_term"] for p in per]),
                      "per_seed": per}
    return {"scenario": "A", "steps": steps, "seeds": [int(s) for s in seeds],
            "planner": {"H": 8, "Q": "1500 I6", "eta": 0.3, "R": "I9", "kappa": 1.0, "tau": 0.1}, "runs": out}


# ---------------------------------------------------------------------------------- figures
def figures(card: dict, t1: dict, fig_dir: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    hist = card.get("history", [])
    ep = [h["epoch"] for h in hist]

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ep, [h["train"] for h in hist], label="train loss")
    ax.plot(ep, [h["val"] for h in hist], label="validation loss")
    for key, lab in (("val_recon", "val reconstruction"), ("val_pose", "val pose term")):
        if hist and key in hist[0]:
            ax.plot(ep, [h[key] for h in hist], "--", lw=1, label=lab)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title("(a) CVAE training / validation loss")
    ax.legend()
    fig.tight_layout()
    paths["a_loss"] = _save(fig, fig_dir / "fig4a_loss.png", plt)

    rows = t1["rows"]
    idx = np.arange(1, len(rows) + 1)
    pm = np.array([r["pose_mse"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar(idx, pm, color="C0", label="ours (pose MSE)")
    ax.plot(idx, t1["paper"]["pose_mse_rows"][: len(rows)], "ko", ms=4, label="paper Table 1 (recomputed pose MSE)")
    ax.axhspan(*PAPER_FIG4C_RANGE, color="C1", alpha=0.15, label="paper Fig. 4c range")
    ax.axhline(0.02, color="r", ls=":", label="tolerance 0.02")
    ax.set_xlabel("candidate")
    ax.set_ylabel("pose MSE")
    ax.set_title("(c) MSE between predicted and desired end-effector pose")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths["c_mse"] = _save(fig, fig_dir / "fig4c_pose_mse.png", plt)

    S = np.array([r["pose"] for r in rows])
    s0 = np.array(t1["given"]["pose"])
    for tag, sl, names, unit, title in (("d_position", slice(0, 3), POSE[:3], "m", "(d) position"),
                                        ("e_orientation", slice(3, 6), POSE[3:], "rad", "(e) orientation")):
        fig, axs = plt.subplots(1, 3, figsize=(10, 3.4))
        for j, (a, nm) in enumerate(zip(axs, names)):
            k = sl.start + j
            a.plot(idx, S[:, k], "o", label="predicted")
            a.axhline(s0[k], color="k", label="desired")
            a.set_title(f"{nm} ({unit})")
            a.set_xlabel("candidate")
        axs[0].legend(fontsize=8)
        fig.suptitle(f"{title}: predicted vs desired end-effector")
        fig.tight_layout()
        paths[tag] = _save(fig, fig_dir / f"fig4{tag[0]}_{tag[2:]}.png", plt)

    D = np.array([r["theta"] for r in rows]) - np.array(t1["given"]["theta"])
    fig, ax = plt.subplots(figsize=(7, 4))
    for i in range(len(D)):
        ax.plot(np.arange(8), D[i], "-o", ms=3, lw=0.7, alpha=0.7)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(8), JOINTS)
    ax.set_ylabel("theta - theta_given (rad)")
    ax.set_title("(f) Variation in joint angles from the given joint angles (20 candidates)")
    fig.tight_layout()
    paths["f_joints"] = _save(fig, fig_dir / "fig4f_joint_variation.png", plt)
    return paths


def _save(fig, path: Path, plt) -> str:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


# ---------------------------------------------------------------------------------- markdown
def render_markdown(res: dict) -> str:
    L = []
    t1, t2, cmp_, cl = res["table1"], res["table2"], res["comparison"], res["closed_loop"]
    L += ["# CVAE sampler evaluation (paper Section 5.1, Tables 1-2, Figure 4)", "",
          f"Command: `{res['command']}`  ", f"Wall time: {res['wall_s']:.1f} s (one process, torch threads 1); "
          f"mode: {'quick' if res['quick'] else 'full'}; settings: {json.dumps(res['settings'])}  ",
          f"Model: `{res['model_path']}` ({res['model']})", ""]

    # ---- Table 1
    p = t1["paper"]
    L += ["## Table 1 analogue: 20 candidates for the 'Given' configuration", "",
          f"Shipped CVAE, 100 samples -> 20, seed {t1['seed']}, no refinement. Sampler counts: {t1['counts']}.", "",
          "**Which MSE?** The caption says 'MSE between generated and given joint angles', the text says "
          "end-effector pose MSE within 0.02. Recomputing from the paper's own Table 1 rows: the pose MSE "
          "(mean over the 6 pose components of each row's s minus the Given row's s) reproduces the printed "
          f"column within 5e-5 (rounding of the 3-decimal poses) in {p['rows_matching_pose_mse']} of 20 rows "
          f"(not in rows {p['rows_not_matching_pose_mse']}: max abs difference "
          f"{_fmt(p['printed_vs_recomputed_pose_mse_maxabs'], 5)}, presumably typos in the paper), the joint MSE in "
          f"{p['rows_matching_joint_mse']} (paper rows' joint MSE {_fmt(p['recomputed_joint_mse_range'][0])}-"
          f"{_fmt(p['recomputed_joint_mse_range'][1])}). So the printed column is the **pose MSE** and the caption's "
          "'joint angles' is a slip; both are reported here.", "",
          "| | pose MSE range | joint MSE range |", "|---|---|---|",
          f"| ours (20 candidates) | {_fmt(t1['pose_mse_range'][0], 5)}-{_fmt(t1['pose_mse_range'][1], 5)} "
          f"(median {_fmt(t1['pose_mse_median'], 5)}) | {_fmt(t1['joint_mse_range'][0], 5)}-{_fmt(t1['joint_mse_range'][1], 5)} "
          f"(median {_fmt(t1['joint_mse_median'], 5)}) |",
          f"| paper Table 1 printed | {PAPER_TABLE1_MSE_RANGE[0]}-{PAPER_TABLE1_MSE_RANGE[1]} | - |",
          f"| paper Table 1 recomputed from its rows | {_fmt(p['recomputed_pose_mse_range'][0], 5)}-{_fmt(p['recomputed_pose_mse_range'][1], 5)} "
          f"| {_fmt(p['recomputed_joint_mse_range'][0], 5)}-{_fmt(p['recomputed_joint_mse_range'][1], 5)} |",
          f"| paper Fig. 4c | {PAPER_FIG4C_RANGE[0]}-{PAPER_FIG4C_RANGE[1]} | - |", ""]
    hdr = "| sample | " + " | ".join(JOINTS) + " | x | y | z | roll | pitch | yaw | pose MSE | joint MSE |"
    L += [hdr, "|" + "---|" * (1 + 8 + 6 + 2)]
    g = t1["given"]
    L.append("| Given (ours f) | " + " | ".join(f"{v:.3f}" for v in g["theta"]) + " | "
             + " | ".join(f"{v:.3f}" for v in g["pose"]) + " | - | - |")
    L.append("| Given (paper s) | " + " | ".join(f"{v:.3f}" for v in g["theta"]) + " | "
             + " | ".join(f"{v:.3f}" for v in g["paper_pose"]) + " | - | - |")
    for r in t1["rows"]:
        L.append(f"| {r['sample']} | " + " | ".join(f"{v:.3f}" for v in r["theta"]) + " | "
                 + " | ".join(f"{v:.3f}" for v in r["pose"]) + f" | {r['pose_mse']:.5f} | {r['joint_mse']:.5f} |")
    L += ["", "Per-joint spread (std over the 20 candidates, rad): "
          + ", ".join(f"{n} {v:.3f}" for n, v in zip(JOINTS, t1["joint_spread_std"])), ""]

    # ---- Table 2
    L += ["## Table 2 analogue: samples vs time and pose MSE (Given, 100 trials)", "",
          f"Timed: {t2['timed']}. Pose MSE = mean over the kept candidates (K = min(20, samples)) of a trial, "
          "then mean ± std over trials (fallback trials, if any, excluded and counted). Seeds: "
          f"{t2['seeds']}.", "",
          "| samples | K | time (s) ours | time (s) paper | pose MSE ours | pose MSE paper | kept | fallbacks |",
          "|---|---|---|---|---|---|---|---|"]
    for r in t2["rows"]:
        pp = r["paper"]
        L.append(f"| {r['samples']} | {r['K']} | {_pm(r['time_s'])} | {pp['time_mean']} ± {pp['time_std']} | "
                 f"{_pm(r['pose_mse'])} | {pp['mse_mean']} ± {pp['mse_std']} | {_pm(r['kept'], 1)} | {r['fallbacks']} |")
    L += ["", "Note: the paper's 10-sample MSE (0.0215) exceeds its own 0.02 tolerance, so its Table 2 MSE is "
          "probably over unfiltered samples or another population; ours is over kept (filtered) candidates, so "
          "it cannot exceed 0.02.", ""]

    # ---- Figures
    L += ["## Figure 4 analogues", ""]
    for k, v in res["figures"].items():
        L.append(f"* ({k[0]}) `{os.path.relpath(v, res['out_dir'])}`")
    L += ["* (b) not produced: the paper's 'training and validation accuracy' of a CVAE that outputs continuous "
          "joint angles is not defined anywhere in the paper (no threshold or metric is given), so it is not "
          "invented here.", ""]

    # ---- comparison
    L += [f"## Generator comparison on {cmp_['n_configs']} held-out configurations", "",
          f"Configurations uniform within limits, seed {cmp_['seed']} (training used seed 0), self-colliding "
          f"ones rejected ({cmp_['drawn']} drawn for {cmp_['n_configs']}). K = 20 requested, call seed = config index. "
          "Pose error measured with Pinocchio FK against f(theta0).", "",
          "| generator | pose RMSE | mean pose MSE | max-abs median | max-abs max | frac. max-abs > 1e-6 | diversity (rad) | "
          "fraction valid | fallback rate | p50 ms | p99 ms | self-coll. drops | kept in self-coll. |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in cmp_["generators"].items():
        L.append(f"| {name} | {_fmt(r['pose_rmse'], 5)} | {_fmt(r['pose_mse_mean'], 5)} | {_fmt(r['pose_maxabs_median'], 5)} | "
                 f"{_fmt(r['pose_maxabs_max'], 5)} | {_fmt(r['frac_maxabs_above_1e-6'], 4)} | {_pm(r['diversity'], 3)} | {r['fraction_valid']:.3f} | "
                 f"{r['fallback_rate']:.3f} | {r['time_ms_p50']:.3f} | {r['time_ms_p99']:.3f} | "
                 f"{_fmt(r['self_collision_drops'])} | {r['kept_in_self_collision']} |")
    L += ["", "Diversity = mean pairwise joint distance within one set (mean ± std over sets). The null-space "
          "generator does no self-collision check (drops n/a); 'kept in self-coll.' checks every kept candidate "
          "independently (CVAE + refine checks collisions before the DLS refinement, so refinement can move a "
          "candidate into collision; a refined candidate that leaves the joint limits is returned unrefined, which "
          "is what the 'frac. max-abs > 1e-6' column counts). CVAE drops for limits / pose over all calls: "
          + "; ".join(f"{n}: {r['off_limit_drops']} off limits, {r['pose_drops']} pose MSE > 0.02"
                      for n, r in cmp_["generators"].items() if r["off_limit_drops"] is not None), ""]

    # ---- closed loop
    L += [f"## Closed loop: trajectory {cl['scenario']}, {cl['steps']} steps, seeds {cl['seeds']}", "",
          f"Planner: {json.dumps(cl['planner'])}; cost C_total per eq. (20). Mean ± std over seeds.", "",
          "| run | C_total | tracking error (m) | e'Qe term | u'Ru term | kappa pose term |", "|---|---|---|---|---|---|"]
    for name, r in cl["runs"].items():
        L.append(f"| {name} | {_pm(r['total_cost'], 2)} | {_pm(r['tracking_error_m'], 4)} | {_pm(r['tracking_term'], 2)} | "
                 f"{_pm(r['control_term'], 2)} | {_pm(r['pose_term'], 3)} |")
    L += ["", res["verdict"], ""]
    return "\n".join(L)


def _verdict(cl: dict) -> str:
    runs = cl["runs"]
    ref = runs["NPO-HU"]["total_cost"]["mean"]
    po = {k: v["total_cost"]["mean"] for k, v in runs.items() if k != "NPO-HU"}
    better = [k for k, v in po.items() if v < ref]
    s = (f"**Verdict:** NPO-HU (no pose optimisation) C_total = {ref:.2f}; "
         + ", ".join(f"{k} = {v:.2f}" for k, v in po.items()) + ". ")
    if not better:
        s += ("Pose optimisation with **none** of the generators beats NPO-HU here. A likely reason (not tuned "
              "away): eq. (20) charges the executed pose change through |u_bar|^2_R with u_bar = dtheta / tau, "
              "i.e. |dtheta|^2 / tau^2 = 100 |dtheta|^2 at tau = 0.1 s, while the planner's J* only charges "
              "kappa |dtheta|^2 with kappa = 1, so the planner underprices switching poses.")
    else:
        s += "Pose optimisation beats NPO-HU with: " + ", ".join(better) + "."
    # Measured decomposition of eq. (20), for the reason above.
    ref_u = runs["NPO-HU"]["control_term"]["mean"]
    tau = cl["planner"]["tau"]
    parts = []
    for k, v in runs.items():
        if k == "NPO-HU":
            continue
        pt = v["pose_term"]["mean"]
        if abs(pt) < 1e-9:
            parts.append(f"{k}: kappa pose term 0, i.e. the planner never chose a pose other than the current "
                         "one (its candidates' pose errors make them lose to theta0 in J*), so it equals NPO-HU")
        else:
            parts.append(f"{k}: u'Ru term +{v['control_term']['mean'] - ref_u:.1f} over NPO-HU vs kappa pose "
                         f"term {pt:.3f} (x 1/tau^2 = {pt / tau**2:.1f})")
    if parts:
        s += " Measured: " + "; ".join(parts) + "."
    return s


# ---------------------------------------------------------------------------------- main entry
def experiment_cvae(out_dir="experiments/cvae", trials: int = 100, n_configs: int = 1000, loop_seeds: int = 3,
                    steps: int = 500, quick: bool = False, model_path=None, command: str | None = None) -> dict:
    """Run Tables 1-2, Figure 4 analogues, the generator comparison and the closed loop;
    write REPORT.md, results.json, figures/*.png under ``out_dir``; return the results."""
    torch.set_num_threads(1)
    wall0 = time.perf_counter()
    if quick:
        trials, n_configs, loop_seeds, steps = QUICK["trials"], QUICK["n_configs"], QUICK["loop_seeds"], QUICK["steps"]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from services.domain.scenario import THETA_GIVEN

    mp = Path(model_path) if model_path is not None else DEFAULT_MODEL
    net = load_model(mp)
    card_path = (mp if mp.is_dir() else mp.parent) / "card.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    model = FetchModel()
    coll = SelfCollision(model)
    theta0 = np.array(THETA_GIVEN, dtype=float)

    t1 = table1(net, model, theta0, seed=0)
    t2 = table2(net, model, theta0, trials=trials)
    figs = figures(card, t1, out / "figures")

    configs, drawn = heldout_configs(model, n_configs, HELDOUT_SEED, coll)
    gens = {"CVAE": CVAESampler(net, fetch_model=model, refine=False),
            "CVAE + refine": CVAESampler(net, fetch_model=model, refine=True),
            "null-space": NullSpaceGenerator(model)}
    cmp_ = {"n_configs": int(len(configs)), "seed": HELDOUT_SEED, "drawn": int(drawn),
            "generators": compare_generators(gens, model, configs, 20, coll)}
    cl = closed_loop(gens, model, range(loop_seeds), steps)

    res = {"command": command or "python -m experiments.cvae_report" + (" --quick" if quick else ""),
           "quick": bool(quick), "out_dir": str(out), "model_path": str(mp), "model": card.get("model", ""),
           "settings": {"trials": trials, "n_configs": n_configs, "loop_seeds": loop_seeds, "steps": steps},
           "table1": t1, "table2": t2, "figures": figs, "comparison": cmp_, "closed_loop": cl,
           "fig4b": "not produced: 'accuracy' of the CVAE is undefined in the paper"}
    res["verdict"] = _verdict(cl)
    res["wall_s"] = time.perf_counter() - wall0
    (out / "REPORT.md").write_text(render_markdown(res) + "\n")
    (out / "results.json").write_text(json.dumps(res, indent=1, allow_nan=False) + "\n")
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="darc experiment cvae", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print results.json instead of the markdown report")
    p.add_argument("--out", default="experiments/cvae", help="output directory")
    p.add_argument("--trials", type=int, default=100, help="Table 2 trials per sample count")
    p.add_argument("--configs", type=int, default=1000, help="held-out configurations for the comparison")
    p.add_argument("--loop-seeds", type=int, default=3, help="closed-loop seeds")
    p.add_argument("--steps", type=int, default=500, help="closed-loop steps")
    p.add_argument("--quick", action="store_true", help=f"tiny run for tests ({QUICK})")
    p.add_argument("--model", default=None, help="cvae.pt (default models/cvae/cvae.pt)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("trials", "configs", "loop_seeds", "steps"):
        if getattr(args, name) < 1:
            print(f"--{name.replace('_', '-')}: expected an integer >= 1 but found {getattr(args, name)}", file=sys.stderr)
            return 2
    cmd = "python -m experiments.cvae_report " + " ".join(argv if argv is not None else sys.argv[1:])
    res = experiment_cvae(args.out, trials=args.trials, n_configs=args.configs, loop_seeds=args.loop_seeds,
                          steps=args.steps, quick=args.quick, model_path=args.model, command=cmd.strip())
    if args.json:
        print(json.dumps(res, allow_nan=False))
    else:
        print(render_markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
