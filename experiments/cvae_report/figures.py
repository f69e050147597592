"""Figure 4 analogues (PNG, matplotlib Agg): (a) loss curves, (c) pose MSE, (d) position,
(e) orientation, (f) joint variation, from the model card and the Table 1 results.

``card["history"]``: per epoch ``{"epoch", "train", "val"[, "val_recon", "val_pose"]}``;
``t1``: :func:`experiments.cvae_report.run.table1`'s dict (rows of theta (8,) rad, pose (6,) m / rad).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.common import save_figure
from experiments.cvae_report.stats import JOINTS, POSE
from experiments.paper_data import PAPER_FIG4C_RANGE


def figures(card: dict, t1: dict, fig_dir: Path) -> dict:
    """Write the five panels under ``fig_dir``; return ``{tag: path}`` (tags 'a_loss', ..., 'f_joints')."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = {"a_loss": _loss(plt, card.get("history", []), fig_dir / "fig4a_loss.png"),
             "c_mse": _pose_mse(plt, t1, fig_dir / "fig4c_pose_mse.png")}
    for tag, sl, names, unit, title in (("d_position", slice(0, 3), POSE[:3], "m", "(d) position"),
                                        ("e_orientation", slice(3, 6), POSE[3:], "rad", "(e) orientation")):
        paths[tag] = _pose_parts(plt, t1, sl, names, unit, title, fig_dir / f"fig4{tag[0]}_{tag[2:]}.png")
    paths["f_joints"] = _joint_variation(plt, t1, fig_dir / "fig4f_joint_variation.png")
    return paths


def _loss(plt, hist: list[dict], path: Path) -> str:
    """(a) training and validation loss per epoch (log scale), with the validation terms if recorded."""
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
    return save_figure(plt, fig, path)


def _pose_mse(plt, t1: dict, path: Path) -> str:
    """(c) pose MSE per candidate, ours against the paper's rows and Figure 4c's range."""
    rows = t1["rows"]
    idx = np.arange(1, len(rows) + 1)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar(idx, np.array([r["pose_mse"] for r in rows]), color="C0", label="ours (pose MSE)")
    ax.plot(idx, t1["paper"]["pose_mse_rows"][: len(rows)], "ko", ms=4, label="paper Table 1 (recomputed pose MSE)")
    ax.axhspan(*PAPER_FIG4C_RANGE, color="C1", alpha=0.15, label="paper Fig. 4c range")
    ax.axhline(0.02, color="r", ls=":", label="tolerance 0.02")
    ax.set_xlabel("candidate")
    ax.set_ylabel("pose MSE")
    ax.set_title("(c) MSE between predicted and desired end-effector pose")
    ax.legend(fontsize=8)
    return save_figure(plt, fig, path)


def _pose_parts(plt, t1: dict, sl: slice, names, unit: str, title: str, path: Path) -> str:
    """(d) / (e) the candidates' pose components ``sl`` against the desired (Given) pose."""
    rows = t1["rows"]
    idx = np.arange(1, len(rows) + 1)
    S = np.array([r["pose"] for r in rows])
    s0 = np.array(t1["given"]["pose"])
    fig, axs = plt.subplots(1, 3, figsize=(10, 3.4))
    for j, (a, nm) in enumerate(zip(axs, names)):
        k = sl.start + j
        a.plot(idx, S[:, k], "o", label="predicted")
        a.axhline(s0[k], color="k", label="desired")
        a.set_title(f"{nm} ({unit})")
        a.set_xlabel("candidate")
    axs[0].legend(fontsize=8)
    fig.suptitle(f"{title}: predicted vs desired end-effector")
    return save_figure(plt, fig, path)


def _joint_variation(plt, t1: dict, path: Path) -> str:
    """(f) theta - theta_given (rad) per joint, one line per candidate."""
    D = np.array([r["theta"] for r in t1["rows"]]) - np.array(t1["given"]["theta"])
    fig, ax = plt.subplots(figsize=(7, 4))
    for i in range(len(D)):
        ax.plot(np.arange(8), D[i], "-o", ms=3, lw=0.7, alpha=0.7)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(8), JOINTS)
    ax.set_ylabel("theta - theta_given (rad)")
    ax.set_title("(f) Variation in joint angles from the given joint angles (20 candidates)")
    return save_figure(plt, fig, path)
