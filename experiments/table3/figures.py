"""Figures 5 and 6 of Section 5.2 (PNG, matplotlib Agg) from the episodes' traces.

Both use the cells at Q = 1500 I6, eta = 0.3. Traces (experiments.episodes, TRACE_POLICY):
``ee_xyz``, ``r_xyz`` : (3, T + 1) end-effector and human positions (m); ``cost_steps`` : (T,)
the summand of eq. (20) per step. Time axis: step x dt = 0.1 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.common import save_figure
from experiments.episodes import FIG5_METHODS, FIG5_TRIALS
from experiments.paper_data import METHOD_ORDER
from experiments.table3.grid import traj_of

DT = 0.1
COLORS = {"PO-HU": "tab:blue", "NPO-NHU": "tab:red"}


def figures(specs: list[dict], results: list[dict], out: Path) -> list[str]:
    """Write Figure 5 and Figure 6 (A_N, plus B_N) under ``out``; return the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    sel: dict[tuple[str, str], list[tuple[int, dict]]] = {}
    for s, r in zip(specs, results):
        if s["q"] == 1500.0 and s["eta"] == 0.3:
            sel.setdefault((traj_of(s), s["method"]), []).append((s["seed"], r))
    made = []
    p = _figure5(plt, sel, out / "fig5_tracking.png")
    if p:
        made.append(p)
    for tr, fname in (("A_N", "fig6_cost.png"), ("B_N", "fig6b_cost_B_N.png")):  # the paper: A_N
        p = _figure6(plt, sel, tr, out / fname)
        if p:
            made.append(p)
    return made


def _figure5(plt, sel: dict, path: Path) -> str | None:
    """Rows: trajectories; columns: x, y, z of human and end effector, then the mean tracking error."""
    order = [t for t in ("A_N", "B_N", "A_P", "B_P") if any((t, m) in sel for m in FIG5_METHODS)]
    if not order:
        return None
    fig, axes = plt.subplots(len(order), 4, figsize=(17, 2.8 * len(order)), squeeze=False, sharex=True)
    for i, tr in enumerate(order):
        for j, ax_name in enumerate("xyz"):
            _axis_tracks(axes[i][j], sel, tr, j)
            axes[i][j].set_ylabel(f"{tr}  {ax_name} (m)")
            if i == len(order) - 1:
                axes[i][j].set_xlabel("t (s)")
            if i == 0 and j == 0:
                axes[i][j].legend(fontsize=7)
        _axis_error(axes[i][3], sel, tr)
        if i == len(order) - 1:
            axes[i][3].set_xlabel("t (s)")
    fig.suptitle("Figure 5: tracking in x, y, z (Q = 1500 I6, eta = 0.3, up to 10 trials)")
    return save_figure(plt, fig, path)


def _axis_tracks(ax, sel: dict, tr: str, j: int) -> None:
    """Coordinate ``j`` (0 = x) of the human and the end effector, up to FIG5_TRIALS seeds per method."""
    human_done = False
    for m in FIG5_METHODS:
        for seed, r in sorted(sel.get((tr, m), []), key=lambda x: x[0])[:FIG5_TRIALS]:
            if "ee_xyz" not in r:
                continue
            tt = np.arange(len(r["ee_xyz"][j])) * DT
            if not human_done or m == FIG5_METHODS[0]:
                ax.plot(tt, r["r_xyz"][j], color="0.3", lw=0.6, alpha=0.6,
                        label="human (realised)" if seed == 0 and m == FIG5_METHODS[0] else None)
            ax.plot(tt, r["ee_xyz"][j], color=COLORS.get(m, "k"), lw=0.8, alpha=0.6, ls="--",
                    label=m if seed == 0 else None)
        human_done = True


def _axis_error(ax, sel: dict, tr: str) -> None:
    """|p_ee - p_human| (mm) per step, mean over the seeds, per method."""
    for m in FIG5_METHODS:
        errs = [np.linalg.norm(np.array(r["ee_xyz"]) - np.array(r["r_xyz"]), axis=0)
                for _, r in sel.get((tr, m), []) if "ee_xyz" in r]
        if errs:
            e = np.mean(errs, axis=0) * 1e3
            ax.plot(np.arange(len(e)) * DT, e, color=COLORS.get(m, "k"), lw=0.8, label=f"{m} (mean {e[1:].mean():.2f} mm)")
    ax.set_ylabel("|p_ee - p_human| (mm), mean")
    ax.legend(fontsize=7)


def _figure6(plt, sel: dict, tr: str, path: Path) -> str | None:
    """Instantaneous (log scale) and accumulated cost of eq. (20) per step, mean over trials."""
    ms = [m for m in METHOD_ORDER if (tr, m) in sel]
    if not ms:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4))
    for m in ms:
        arr = np.array([r["cost_steps"] for _, r in sel[(tr, m)] if "cost_steps" in r])
        if not len(arr):
            continue
        mean = arr.mean(axis=0)
        tt = np.arange(1, len(mean) + 1)
        a1.plot(tt, mean, lw=0.8, label=m)
        a2.plot(tt, np.cumsum(mean), lw=1.0, label=m)
    a1.set_yscale("log")
    a1.set_xlabel("step t")
    a1.set_ylabel("instantaneous cost (eq. 20 summand), mean over trials")
    a2.set_xlabel("step t")
    a2.set_ylabel("accumulated cost")
    a2.legend(fontsize=8)
    fig.suptitle(f"Figure 6{'' if tr == 'A_N' else ' (extra)'}: {tr}, Q = 1500 I6, R = I9, eta = 0.3")
    return save_figure(plt, fig, path)
