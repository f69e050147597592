"""``darc experiment table3``: the paper's Section 5.2 (Tables 3, 4, 5, Figures 5, 6) regenerated.

    darc experiment table3 [--trials 100] [--steps 500] [--workers N] [--json]
                           [--via local|services] [--dispatch local|zenoh --connect/--listen EP]
                           [--parts table3,table4,table5,figures] [--out DIR]

Grid (Table 3): the 6 methods x {A_P, B_P, A_N, B_N} x Q in {1500 I6, 1100 I6} x eta in {0.3, 0.6};
P = LSTM forecast with H = 4 (drift 'mean', services.planner.core.default_drift), N = the known nominal
path with H = 8; R = I9, kappa = w_theta = 1, |Theta| = 20. Trial i uses seed i in every method
(paired). C_total is eq. (20) as the simulator accounts it (run_episode's total_cost).

Every episode is a JSON spec (experiments.episodes). A *cell* is a spec without its seed; its
finished episodes are cached under ``<out>/cache/<sha1 of the cell config>.json`` keyed by seed,
so a run resumes where it stopped and more trials reuse the ones already run. Episodes run on
a process pool (``--workers``, spawn start method, one BLAS thread each), through the services
(``--via services``: one ``darc up`` per episode, lockstep, kinematic plant), or on ``darc worker``
processes anywhere on the Zenoh network (``--dispatch zenoh``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from experiments.episodes import FIG5_METHODS, FIG5_TRIALS, TRACE_POLICY, make_spec
from experiments.paper_data import (METHOD_ORDER, PAPER_TABLE3, PAPER_TABLE3_MARKS, PAPER_TABLE4, PAPER_TABLE5,
                                    TRAJ_ORDER)
from experiments.stats import paired_t, sign_flip

DEFAULT_OUT = Path(__file__).resolve().parent / "paper"
TRAJS = {"A_P": ("A", "lstm", 4), "B_P": ("B", "lstm", 4), "A_N": ("A", "nominal", 8), "B_N": ("B", "nominal", 8)}
QS = (1500.0, 1100.0)
ETAS = (0.3, 0.6)
T4_HORIZONS = (1, 4, 6, 8)
T5_HORIZONS = (4, 8, 12, 16, 20, 24)
T5_METHODS = ("PO-HU", "NPO-HU", "PO-NHU")
CACHE_VERSION = 1
PARTS = ("table3", "table4", "table5", "figures")


# ---------------------------------------------------------------------------- grid and cache
def table3_specs(trials: int, steps: int, methods=METHOD_ORDER, trajs=TRAJ_ORDER, qs=QS, etas=ETAS,
                 generator: str = "cvae") -> list[dict]:
    out = []
    for tr in trajs:
        sc, pred, H = TRAJS[tr]
        for q in qs:
            for eta in etas:
                for m in methods:
                    for seed in range(trials):
                        out.append(make_spec(sc, pred, m, H, q, eta, seed, steps, generator))
    return out


def table4_specs(trials: int, steps: int, trajs=TRAJ_ORDER, horizons=T4_HORIZONS, generator: str = "cvae") -> list[dict]:
    out = []
    for tr in trajs:
        sc, pred, _ = TRAJS[tr]
        for H in horizons:
            for seed in range(trials):
                out.append(make_spec(sc, pred, "PO-HU", H, 1500.0, 0.3, seed, steps, generator))
    return out


def traj_of(spec: dict) -> str:
    return f"{spec['scenario']}_{'N' if spec['predictor'] == 'nominal' else 'P'}"


def cell_config(spec: dict, via: str) -> dict:
    c = {k: v for k, v in spec.items() if k != "seed"}
    c.update(via=via, cache_version=CACHE_VERSION, trace_policy=TRACE_POLICY)
    return c


def cell_hash(cfg: dict) -> str:
    return hashlib.sha1(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]


class Cache:
    """Per-cell JSON files ``{"config": ..., "results": {seed: result}}``, written atomically."""

    def __init__(self, root: Path | None):
        self.root = Path(root) if root else None
        self.mem: dict[str, dict] = {}
        if self.root:
            self.root.mkdir(parents=True, exist_ok=True)

    def cell(self, cfg: dict) -> dict:
        h = cell_hash(cfg)
        if h not in self.mem:
            data = {"config": cfg, "results": {}}
            if self.root and (self.root / f"{h}.json").exists():
                data = json.loads((self.root / f"{h}.json").read_text())
            self.mem[h] = data
        return self.mem[h]

    def save(self, cfg: dict) -> None:
        if not self.root:
            return
        h = cell_hash(cfg)
        tmp = self.root / f".{h}.json.tmp{os.getpid()}"
        tmp.write_text(json.dumps(self.mem[h]))
        tmp.replace(self.root / f"{h}.json")


# ---------------------------------------------------------------------------- execution
def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:
        pass


def _task_local(spec: dict) -> dict:
    from experiments.episodes import run_local

    return run_local(spec)


def _task_services(spec: dict) -> dict:
    from experiments.episodes import run_services

    return run_services(spec)


def execute(specs: list[dict], cache: Cache, via: str = "local", workers: int = 1, dispatcher=None,
            progress: bool = True, desc: str = "episodes") -> list[dict]:
    """Results of ``specs`` (same order), running only those not in the cache."""
    cfgs = [cell_config(s, via) for s in specs]
    todo = [i for i, (s, c) in enumerate(zip(specs, cfgs)) if str(s["seed"]) not in cache.cell(c)["results"]]
    remaining: dict[str, int] = {}
    for i in todo:
        h = cell_hash(cfgs[i])
        remaining[h] = remaining.get(h, 0) + 1
    if todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=desc, disable=not progress, file=sys.stderr, dynamic_ncols=True)
        task = _task_services if via == "services" else _task_local
        sub = [specs[i] for i in todo]
        pool = None
        if dispatcher is not None:
            it = ((todo[j], r) for j, r in dispatcher.map(sub))
        elif workers <= 1:
            it = ((i, task(specs[i])) for i in todo)
        else:
            import multiprocessing as mp

            os.environ.setdefault("OMP_NUM_THREADS", "1")  # inherited by the spawned workers
            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker)
            it = ((todo[j], r) for j, r in pool.imap_unordered(_indexed, [(j, task, s) for j, s in enumerate(sub)]))
        try:
            for i, r in it:
                c = cfgs[i]
                cache.cell(c)["results"][str(specs[i]["seed"])] = r
                h = cell_hash(c)
                remaining[h] -= 1
                if remaining[h] == 0:
                    cache.save(c)
                bar.update(1)
        finally:
            bar.close()
            if pool is not None:
                pool.terminate()
                pool.join()
            for c in {cell_hash(c): c for c in cfgs}.values():  # keep partial cells too (resumable)
                if remaining.get(cell_hash(c), 0) > 0:
                    cache.save(c)
    return [cache.cell(c)["results"][str(s["seed"])] for s, c in zip(specs, cfgs)]


def _indexed(arg):
    j, task, spec = arg
    return j, task(spec)


# ---------------------------------------------------------------------------- aggregation
def _ms(v) -> dict:
    v = np.asarray(v, dtype=float)
    return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


TERMS = ("total_cost", "tracking", "control", "pose", "control_tracking_only", "control_pose_only", "total_alt",
         "tracking_error")


def aggregate_table3(specs: list[dict], results: list[dict]) -> dict:
    """{cell_key: {method: stats}} with a paired test against PO-HU per method."""
    cells: dict[str, dict[str, dict]] = {}
    for s, r in zip(specs, results):
        key = f"{traj_of(s)}|{s['q']:g}|{s['eta']:g}"
        cells.setdefault(key, {}).setdefault(s["method"], {})[s["seed"]] = r
    out = {}
    for key, by_m in cells.items():
        row = {}
        ref = by_m.get("PO-HU")
        for m, by_seed in by_m.items():
            seeds = sorted(by_seed)
            st = {t: _ms([by_seed[k][t] for k in seeds]) for t in TERMS if t in by_seed[seeds[0]]}
            st["wall_s"] = _ms([by_seed[k]["wall_s"] for k in seeds])
            st["pose_changes"] = _ms([by_seed[k].get("pose_changes", 0) for k in seeds])
            st["saturated"] = _ms([by_seed[k].get("saturated", 0) for k in seeds])
            if ref is not None and m != "PO-HU":
                common = [k for k in seeds if k in ref]
                x = [by_seed[k]["total_cost"] for k in common]
                y = [ref[k]["total_cost"] for k in common]
                st["vs_PO-HU"] = {**paired_t(x, y), "sign_flip_p": sign_flip(x, y),
                                  "frac_lower": float(np.mean(np.asarray(x) < np.asarray(y))) if common else float("nan")}
                if "total_alt" in by_seed[seeds[0]]:
                    xa = [by_seed[k]["total_alt"] for k in common]
                    ya = [ref[k]["total_alt"] for k in common]
                    st["vs_PO-HU_alt"] = paired_t(xa, ya)
            row[m] = st
        out[key] = row
    return out


def aggregate_table4(specs: list[dict], results: list[dict]) -> dict:
    out: dict[str, dict] = {}
    for s, r in zip(specs, results):
        out.setdefault(traj_of(s), {}).setdefault(str(s["H"]), []).append(r["tracking_error"])
    return {t: {H: _ms(v) for H, v in d.items()} for t, d in out.items()}


def table5(repeats: int = 500, horizons=T5_HORIZONS, methods=T5_METHODS) -> dict:
    """Per-candidate time of Planner.plan / Planner.evaluate (this process, one core).

    For each (H, method): ``repeats`` plans from the paper's 'Given' pose on the A path (the
    step counter advances, so every plan draws a new CVAE candidate set). ``evaluate`` is steps
    4-10 of Algorithm 1 (FK, Jacobians, B, Riccati, J*, argmin) for the whole set, ``total`` adds
    candidate generation and the control; both divided by the number of candidates evaluated
    (21 = 20 CVAE + the current pose for the PO methods, 1 for NPO).
    """
    from services.domain.robot import FetchModel
    from services.inprocess import make_planner
    from services.planner.core import PlannerConfig
    from services.domain.scenario import THETA_GIVEN, reference_window, scenario_human, initial_ee

    model = FetchModel()
    theta0 = np.array(THETA_GIVEN)
    res: dict = {}
    for H in horizons:
        for m in methods:
            pc = PlannerConfig(method=m, H=H)
            human = scenario_human("A", 60, pc.disturbance(), pc.dt, initial_ee(model))
            pl = make_planner(pc, model, seed=0)
            ev, tot, ncand = [], [], []
            for i in range(repeats + 10):
                t = 10 + i % 40
                win = reference_window(human.nominal, human.nominal[t], t, H)
                r = pl.plan(theta0, np.zeros(2), win)
                if i >= 10:
                    n = len(r.candidates)
                    ev.append(r.timings["evaluate"] / n)
                    tot.append(r.timings["total"] / n)
                    ncand.append(n)
            res.setdefault(str(H), {})[m] = {"evaluate_per_candidate_s": _ms(ev), "plan_per_candidate_s": _ms(tot),
                                             "candidates": float(np.mean(ncand))}
    return res


# ---------------------------------------------------------------------------- claims
def claims(t3: dict, metric: str = "total_cost") -> list[dict]:
    def mean(row, m):
        return row[m][metric]["mean"] if m in row and metric in row[m] else float("nan")

    checks = []

    def add(name, paper, per_cell):
        ok = [k for k, v in per_cell.items() if v]
        checks.append({"claim": name, "paper": paper, "cells_holding": len(ok), "cells": len(per_cell),
                       "holds_in": sorted(ok), "reproduces": bool(per_cell) and len(ok) == len(per_cell)})

    full = {k: r for k, r in t3.items() if all(m in r for m in METHOD_ORDER)}
    add("PO-HU(20) has the lowest mean C_total", "all 16 cells",
        {k: all(mean(r, "PO-HU") <= mean(r, m) for m in METHOD_ORDER) for k, r in full.items()})
    add("every pose-optimising method (PO-HU, PO-HU-1, pPO-HU, PO-NHU) beats both NPO methods", "all 16 cells",
        {k: max(mean(r, m) for m in ("PO-HU", "PO-HU-1", "pPO-HU", "PO-NHU")) < min(mean(r, "NPO-HU"), mean(r, "NPO-NHU"))
         for k, r in full.items()})
    add("PO-HU < NPO-HU (pose optimisation helps)", "all 16 cells",
        {k: mean(r, "PO-HU") < mean(r, "NPO-HU") for k, r in full.items()})
    add("PO-HU < PO-NHU (human uncertainty helps with pose optimisation)", "all 16 cells",
        {k: mean(r, "PO-HU") < mean(r, "PO-NHU") for k, r in full.items()})
    add("NPO-HU < NPO-NHU (human uncertainty helps without pose optimisation)", "all 16 cells",
        {k: mean(r, "NPO-HU") < mean(r, "NPO-NHU") for k, r in full.items()})
    add("NPO-NHU has the highest mean C_total", "all 16 cells",
        {k: all(mean(r, "NPO-NHU") >= mean(r, m) for m in METHOD_ORDER) for k, r in full.items()})
    add("PO-HU(1) < NPO-HU", "all 16 cells", {k: mean(r, "PO-HU-1") < mean(r, "NPO-HU") for k, r in full.items()})
    add("pPO-HU < NPO-HU", "all 16 cells", {k: mean(r, "pPO-HU") < mean(r, "NPO-HU") for k, r in full.items()})
    add("PO-HU(20) < PO-HU(1)", "all 16 cells", {k: mean(r, "PO-HU") < mean(r, "PO-HU-1") for k, r in full.items()})
    add("PO-HU(20) < pPO-HU", "all 16 cells", {k: mean(r, "PO-HU") < mean(r, "pPO-HU") for k, r in full.items()})
    nk = {}
    for k, r in full.items():
        tr, q, eta = k.split("|")
        if tr.endswith("_N"):
            pk = f"{tr[0]}_P|{q}|{eta}"
            if pk in full:
                nk[k] = mean(r, "PO-HU") < mean(full[pk], "PO-HU")
    add("known path (N) cheaper than LSTM forecast (P), PO-HU", "all 8 pairs", nk)
    return checks


def table4_claims(t4: dict) -> list[dict]:
    out = []
    for tr, d in t4.items():
        hs = sorted(d, key=int)
        means = [d[h]["mean"] for h in hs]
        out.append({"traj": tr, "H1_lowest": bool(means[0] == min(means)),
                    "increasing_with_H": bool(all(a <= b for a, b in zip(means, means[1:])))})
    return out


# ---------------------------------------------------------------------------- figures
def figures(specs: list[dict], results: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    made = []
    sel = {}
    for s, r in zip(specs, results):
        if s["q"] == 1500.0 and s["eta"] == 0.3:
            sel.setdefault((traj_of(s), s["method"]), []).append((s["seed"], r))
    # Figure 5
    order = [t for t in ("A_N", "B_N", "A_P", "B_P") if any((t, m) in sel for m in FIG5_METHODS)]
    if order:
        fig, axes = plt.subplots(len(order), 4, figsize=(17, 2.8 * len(order)), squeeze=False, sharex=True)
        colors = {"PO-HU": "tab:blue", "NPO-NHU": "tab:red"}
        for i, tr in enumerate(order):
            for j, ax_name in enumerate("xyz"):
                ax = axes[i][j]
                human_done = False
                for m in FIG5_METHODS:
                    for seed, r in sorted(sel.get((tr, m), []), key=lambda x: x[0])[:FIG5_TRIALS]:
                        if "ee_xyz" not in r:
                            continue
                        tt = np.arange(len(r["ee_xyz"][j])) * 0.1
                        if not human_done or m == FIG5_METHODS[0]:
                            ax.plot(tt, r["r_xyz"][j], color="0.3", lw=0.6, alpha=0.6,
                                    label="human (realised)" if seed == 0 and m == FIG5_METHODS[0] else None)
                        ax.plot(tt, r["ee_xyz"][j], color=colors.get(m, "k"), lw=0.8, alpha=0.6, ls="--",
                                label=m if seed == 0 else None)
                    human_done = True
                ax.set_ylabel(f"{tr}  {ax_name} (m)")
                if i == len(order) - 1:
                    ax.set_xlabel("t (s)")
                if i == 0 and j == 0:
                    ax.legend(fontsize=7)
            ax = axes[i][3]
            for m in FIG5_METHODS:
                errs = [np.linalg.norm(np.array(r["ee_xyz"]) - np.array(r["r_xyz"]), axis=0)
                        for _, r in sel.get((tr, m), []) if "ee_xyz" in r]
                if errs:
                    e = np.mean(errs, axis=0) * 1e3
                    ax.plot(np.arange(len(e)) * 0.1, e, color=colors.get(m, "k"), lw=0.8, label=f"{m} (mean {e[1:].mean():.2f} mm)")
            ax.set_ylabel("|p_ee - p_human| (mm), mean")
            ax.legend(fontsize=7)
            if i == len(order) - 1:
                ax.set_xlabel("t (s)")
        fig.suptitle("Figure 5: tracking in x, y, z (Q = 1500 I6, eta = 0.3, up to 10 trials)")
        fig.tight_layout()
        p = out / "fig5_tracking.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(str(p))
    # Figure 6 (the paper: A_N); B_N as well, where the ordering differs
    for tr, fname in (("A_N", "fig6_cost.png"), ("B_N", "fig6b_cost_B_N.png")):
        ms = [m for m in METHOD_ORDER if (tr, m) in sel]
        if not ms:
            continue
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
        fig.tight_layout()
        p = out / fname
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(str(p))
    return made


# ---------------------------------------------------------------------------- report
def _fmt(st, nd=2):
    return f"{st['mean']:.{nd}f} ± {st['std']:.{nd}f}"


def _mark(st):
    v = st.get("vs_PO-HU")
    if not v or not math.isfinite(v.get("p", float("nan"))):
        return ""
    return " **" if v["p"] < 0.01 else (" *" if v["p"] < 0.05 else "")


def _supplement(res: dict, out: Path | None) -> list[str]:
    """Generator comparison (raw CVAE vs refined) when ``<out>/generator-cvae-raw`` holds a run."""
    f = out / "generator-cvae-raw" / "results.json" if out else None
    if not f or not f.exists() or "table3" not in res:
        return []
    sup = json.loads(f.read_text())
    L = ["## Candidate generator: raw CVAE vs refined CVAE\n",
         f"`{sup['meta']['command']}` ({sup['meta']['trials']} trials, {sup['meta']['steps']} steps; full report in "
         "`generator-cvae-raw/REPORT.md`). Raw CVAE candidates keep the paper's filter only and miss the current "
         "end-effector pose by millimetres, so their J* carries that pose error.\n",
         "| cell | method | C_total refined (pose changes) | C_total raw (pose changes) |", "|---|---|---|---|"]
    for key, row in sup["table3"]["cells"].items():
        main_row = res["table3"]["cells"].get(key, {})
        for m in METHOD_ORDER:
            if m in row and m in main_row:
                a, b = main_row[m], row[m]
                L.append(f"| {key} | {m} | {a['total_cost']['mean']:.1f} ({a['pose_changes']['mean']:.1f}) | "
                         f"{b['total_cost']['mean']:.1f} ({b['pose_changes']['mean']:.1f}) |")
    L.append("\nWith the raw CVAE on A the current pose always wins (0 pose changes), so every PO method equals "
             "its NPO counterpart; on B its few switches (away from the wrist limit) bring PO-HU below NPO-HU, and the refined "
             "candidates (exact pose) do better still.\n")
    return L


def render(res: dict, out: Path | None = None) -> str:
    L = []
    meta = res["meta"]
    L.append("# DARC Section 5.2 reproduction (Tables 3-5, Figures 5-6)\n")
    L.append(f"Command: `{meta['command']}`  \nWall time: {meta['wall_s']:.0f} s ({meta['wall_s'] / 60:.1f} min), "
             f"{meta['workers']} worker process(es), via `{meta['via']}`, dispatch `{meta['dispatch']}`; "
             f"machine: {meta['cpus']} CPUs (shared).  \n"
             f"**Trials per cell: {meta['trials']}** (the paper: 100), steps per episode: {meta['steps']} (paper: 500). "
             f"Seeds 0..{meta['trials'] - 1}, the same in every method (paired).\n")
    L.append("Settings: R = I9, kappa = w_theta = 1, |Theta| = 20 (+ the current pose, `include_current`), "
             "CVAE candidates refined onto the exact pose (`generator=cvae`), P = LSTM forecast, H = 4, drift "
             "'mean'; N = known nominal path, H = 8, drift 'add'. Sigma_w per DESIGN decision 4 (per-step std). "
             "C_total is eq. (20) as the simulator accounts it: u(t) is the command the plant applied "
             "(u*(0) + u_bar, clipped to the velocity limits), theta(t) the configuration the plan started from.\n")
    if "table3" in res:
        L.append("## Table 3: C_total, ours vs the paper (mean ± std over trials)\n")
        L.append("Each cell: **ours** / paper. Marks on ours: paired t-test against PO-HU(20) over the same seeds, "
                 "`*` p < 0.05, `**` p < 0.01 (with few trials the test has little power). Paper's "
                 "markers (†/‡/§ 'larger difference') shown as ◆.\n")
        L.append("| traj | Q | eta | " + " | ".join(METHOD_ORDER) + " |")
        L.append("|---" * (3 + len(METHOD_ORDER)) + "|")
        t3 = res["table3"]["cells"]
        for key, row in t3.items():
            tr, q, eta = key.split("|")
            pap = PAPER_TABLE3.get((tr, float(q), float(eta)), {})
            marks = PAPER_TABLE3_MARKS.get((tr, float(q), float(eta)), ())
            cells = []
            for m in METHOD_ORDER:
                if m not in row:
                    cells.append("-")
                    continue
                pm = pap.get(m)
                ps = f"{pm[0]:.1f} ± {pm[1]:.1f}{' ◆' if m in marks else ''}" if pm else "-"
                cells.append(f"**{_fmt(row[m]['total_cost'], 1)}**{_mark(row[m])} / {ps}")
            L.append(f"| {tr} | {q} I6 | {eta} | " + " | ".join(cells) + " |")
        L.append("")
        L.append("### The three terms of eq. (20) per method (mean over trials)\n")
        L.append("`tracking` = sum e'Qe, `control` = sum u'Ru with u as applied (u*(0) + u_bar), `pose` = sum "
                 "kappa |theta_bar* - theta|^2; `u*(0) only` = sum |u*(0)|^2_R (the tracking part of the command), "
                 "`u_bar only` = sum |u_bar|^2_R; `C_alt` = tracking + u*(0) only + pose: eq. (20) read with "
                 "u(t) = u*(0) (the paper does not say which u it charges). Pose changes = steps whose chosen "
                 "candidate differs from the current pose.\n")
        L.append("| traj | Q | eta | method | C_total | tracking | control | pose | u*(0) only | u_bar only | C_alt | pose changes | tracking error (mm) |")
        L.append("|---" * 13 + "|")
        for key, row in t3.items():
            tr, q, eta = key.split("|")
            for m in METHOD_ORDER:
                if m not in row or "tracking" not in row[m]:
                    continue
                s = row[m]
                L.append(f"| {tr} | {q} | {eta} | {m} | {s['total_cost']['mean']:.1f} | {s['tracking']['mean']:.1f} | "
                         f"{s['control']['mean']:.1f} | {s['pose']['mean']:.2f} | {s['control_tracking_only']['mean']:.1f} | "
                         f"{s['control_pose_only']['mean']:.1f} | {s['total_alt']['mean']:.1f}{_alt_mark(s)} | "
                         f"{s['pose_changes']['mean']:.1f} | {s['tracking_error']['mean'] * 1e3:.2f} |")
        L.append("")
        L.append("## Claims of Section 5.2\n")
        L.append("C_total as accounted (u applied) and, in the last column, C_alt (u = u*(0)).\n")
        L.append("| claim | paper | ours: cells where it holds | reproduces? | with C_alt | where it holds (ours) |")
        L.append("|---|---|---|---|---|---|")
        alt = {c["claim"]: c for c in res["table3"]["claims_alt"]}
        for c in res["table3"]["claims"]:
            a = alt.get(c["claim"])
            L.append(f"| {c['claim']} | {c['paper']} | {c['cells_holding']} / {c['cells']} | "
                     f"{'yes' if c['reproduces'] else 'no'} | {_alt_cells(a)} | "
                     f"{_cells_short(c['holds_in'], c['cells'])} |")
        L.append("")
        L.append(DISCUSSION)
    if "table4" in res:
        L.append("## Table 4: PO-HU mean tracking error vs H (Q = 1500 I6, eta = 0.3)\n")
        L.append("Ours: mean over steps of |p_ee - p_human| (m), then mean ± std over trials. The paper gives no "
                 "unit; its values look like metres. With the LSTM (P), H = 6, 8 exceed the 6-pose forecast: the "
                 "planner holds the last forecast pose (run_episode's window).\n")
        L.append("| traj | " + " | ".join(f"H = {h}" for h in T4_HORIZONS) + " |")
        L.append("|---" * (1 + len(T4_HORIZONS)) + "|")
        for tr in TRAJ_ORDER:
            d = res["table4"]["cells"].get(tr)
            if not d:
                continue
            cells = []
            for h in T4_HORIZONS:
                st = d.get(str(h))
                p = PAPER_TABLE4[tr][h]
                cells.append(f"**{st['mean']:.4f} ± {st['std']:.4f}** / {p[0]:.3f} ± {p[1]:.3f}" if st else "-")
            L.append(f"| {tr} | " + " | ".join(cells) + " |")
        L.append("")
        L.append(TABLE4_NOTE)
        for c in res["table4"]["claims"]:
            L.append(f"- {c['traj']}: H = 1 lowest: {'yes' if c['H1_lowest'] else 'no'}; non-decreasing in H: "
                     f"{'yes' if c['increasing_with_H'] else 'no'}")
        L.append("")
    if "table5" in res:
        L.append("## Table 5: time per candidate vs H (seconds)\n")
        L.append(res["table5"]["note"] + "\n")
        L.append("| H | " + " | ".join(f"{m} evaluate / plan (paper)" for m in T5_METHODS) + " |")
        L.append("|---" * (1 + len(T5_METHODS)) + "|")
        for H in T5_HORIZONS:
            d = res["table5"]["cells"].get(str(H))
            if not d:
                continue
            cells = []
            for m in T5_METHODS:
                e, t = d[m]["evaluate_per_candidate_s"], d[m]["plan_per_candidate_s"]
                p = PAPER_TABLE5[H][m]
                cells.append(f"{e['mean']:.2e} ± {e['std']:.1e} / {t['mean']:.2e} ({p[0]:.4f} ± {p[1]:.5f})")
            L.append(f"| {H} | " + " | ".join(cells) + " |")
        L.append("")
    if "timing" in res:
        tm = res["timing"]
        L.append("## Time per episode and the projected full grid\n")
        L.append(f"Measured wall time per episode of {meta['steps']} steps (mean over this run's episodes, "
                 f"{meta['workers']} worker process(es) sharing the machine):\n")
        L.append("| method | P (LSTM, H = 4) s | N (nominal, H = 8) s |")
        L.append("|---|---|---|")
        for m in METHOD_ORDER:
            d = tm["per_episode_s"].get(m, {})
            L.append(f"| {m} | {d.get('P', float('nan')):.3f} | {d.get('N', float('nan')):.3f} |")
        L.append("")
        L.append(f"Projected Table 3 in full (6 methods x 16 cells x 100 trials x 500 steps = 9600 episodes): "
                 f"**{tm['projected_full_table3_s'] / 60:.1f} min** of compute at 1 process, "
                 f"**{tm['projected_full_table3_s'] / 60 / max(1, tm['workers_for_projection']):.1f} min** with "
                 f"{tm['workers_for_projection']} worker processes (ideal scaling; this run's measured throughput "
                 f"was {tm['episodes_per_s']:.2f} episodes/s over {tm['episodes_run']} episodes run). Table 4 adds "
                 f"{tm['projected_full_table4_extra_episodes']} episodes (H = 1, 6 and H = 8 for P / 4 for N).\n")
    L += _supplement(res, out)
    L.append("## Figures\n")
    for f in res.get("figures", []):
        L.append(f"- `{Path(f).name}`")
    L.append("")
    return "\n".join(L)


def _alt_cells(a) -> str:
    return f"{a['cells_holding']} / {a['cells']}" if a else "n/a (no term split via services)"


def _cells_short(keys, n):
    if len(keys) == n:
        return "all"
    if not keys:
        return "none"
    by = {}
    for k in keys:
        tr, q, eta = k.split("|")
        by.setdefault(tr, []).append(f"{q}/{eta}")
    return "; ".join(f"{tr}: {len(v)}" if len(v) == 4 else f"{tr} ({', '.join(v)})" for tr, v in sorted(by.items()))


def _alt_mark(s):
    v = s.get("vs_PO-HU_alt")
    if not v or not math.isfinite(v.get("p", float("nan"))):
        return ""
    return " **" if v["p"] < 0.01 else (" *" if v["p"] < 0.05 else "")


DISCUSSION = """### What reproduces, what does not, and why

**Pose optimisation pays on trajectory B and costs on trajectory A.** On B, the configuration the
robot starts in runs the wrist_flex joint into its limit around steps 300-400 when it never changes
pose (NPO-HU, NPO-NHU; seed 0: distance to the limit 0, orientation part of the tracking term 586
of 684). Every pose-optimising method keeps clear of the limit (the terminal cost's w_theta
term and the larger J* near the limit steer the choice), so on B PO-HU(20), PO-HU(1), pPO-HU and
PO-NHU all beat both NPO methods by a factor of 4-9 at eta = 0.3, as in the paper. On A no joint
limit is reached, and pose optimisation only adds cost.

**Why switching poses costs in eq. (20).** With the paper's kappa = 1 and tau = dt = 0.1 s,
executing a pose change dtheta costs |u_bar|^2_R = |dtheta / tau|^2 = 100 |dtheta|^2 in eq. (20)'s
control term (plus the pose term kappa |dtheta|^2), while the planner's J* charges only
kappa |dtheta|^2 + w_theta exp(...) for it: J* underestimates by about 100 times what a switch costs
in the metric the table reports. The PO methods switch on 40-60 % of the steps (`pose changes`),
and the `u_bar only` column is the price; the tracking term they save on A is small. That is also
why PO-HU(20) is *not* the cheapest PO variant: with more candidates it finds more (small) J*
improvements and switches more often than PO-HU(1) and pPO-HU, each switch paid at 100x. Reading
eq. (20)'s u(t) as the tracking part u*(0) alone (`C_alt`) removes that charge; the claims table
shows which orderings change then (PO-HU < NPO-HU then holds in every cell). Nothing here is tuned toward
the paper: the weights are the paper's.

**Human uncertainty.** In the N experiments HU removes the mean drift D alpha from the reference
increments, which NHU ignores: NPO-HU < NPO-NHU holds in all A_N cells and in B_N at eta = 0.3
(NHU lags the drifting human, tracking error ~11 mm vs ~7.3 mm). In the P experiments the forecast
is the mean path (drift 'mean', alpha = 0 in the planner), so HU and NHU differ only through
Tr(Sigma D'PD) in J*, a constant that does not change the control law u*(k): NPO-HU and NPO-NHU are
then the same controller and give identical episodes (ties, counted as 'does not hold'); with pose
optimisation the constant differs between candidates, so PO-HU and PO-NHU choose differently;
PO-HU < PO-NHU (claims table) by a few percent in P and by ~2x in N at eta = 0.3.

**eta = 0.6** cells have heavy tails (std of the order of the mean): in a few seeds the
stronger disturbance pushes the arm to a limit for every method; the means there rest on a few
episodes, and 20 trials are not enough to order methods reliably.

**Absolute values.** Our costs are far below the paper's (~70-2000 vs ~600-11000): trajectories
A and B are our own (the paper does not give them, DESIGN decision 5) and Sigma_w is read as
per-step standard deviations (DESIGN decision 4); only orderings are comparable.
"""


TABLE4_NOTE = """Our tracking error hardly depends on H. It is set by the human's one-step random move w(k):
e(k+1) contains w(k), which no controller can anticipate, and E|w| for the per-step standard
deviations eta (0.011, 0.02, 0.013) m at eta = 0.3 is about 7.2 mm (Monte Carlo), close to the 7.3-8.1 mm measured for every H (the P cells a little higher: forecast error).
The paper's growth with H (which it attributes to executing the whole planned sequence, although
it executes only the first input) does not appear in a receding-horizon loop.
"""


def _json_main(out: Path) -> int:
    """Re-render REPORT.md and the figures from results.json and the cache (runs no episode)."""
    res = json.loads((out / "results.json").read_text())
    meta = res["meta"]
    if "figures" in meta.get("parts", ()):
        cache = Cache(out / "cache")
        specs = table3_specs(meta["trials"], meta["steps"], meta["methods"], meta["trajs"], meta["qs"], meta["etas"],
                             meta["generator"])
        pairs = [(s, cache.cell(cell_config(s, meta["via"]))["results"].get(str(s["seed"]))) for s in specs]
        pairs = [(s, r) for s, r in pairs if r is not None]
        res["figures"] = figures([s for s, _ in pairs], [r for _, r in pairs], out / "figures")
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "REPORT.md").write_text(render(res, out))
    print(f"re-rendered {out / 'REPORT.md'}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="darc experiment table3", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="local processes (default: all cores)")
    p.add_argument("--via", choices=("local", "services"), default="local",
                   help="services: every episode through darc up (4 service processes over Zenoh, lockstep)")
    p.add_argument("--dispatch", choices=("local", "zenoh"), default="local",
                   help="zenoh: send episodes to darc worker processes on the network")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help="zenoh dispatch: connect to")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh dispatch: listen on (default tcp/127.0.0.1:7459 when no --connect)")
    p.add_argument("--robot", default="fetch")
    p.add_argument("--min-workers", type=int, default=1, help="zenoh dispatch: wait for this many workers")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma list of {PARTS}")
    p.add_argument("--methods", default=",".join(METHOD_ORDER))
    p.add_argument("--trajs", default=",".join(TRAJ_ORDER))
    p.add_argument("--qs", default="1500,1100")
    p.add_argument("--etas", default="0.3,0.6")
    p.add_argument("--generator", default="cvae", choices=("cvae", "cvae-raw", "nullspace"))
    p.add_argument("--t4-trials", type=int, default=None, help="Table 4 trials (default --trials)")
    p.add_argument("--t5-repeats", type=int, default=500)
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="print results.json to stdout")
    p.add_argument("--report-only", action="store_true", help="re-render REPORT.md from <out>/results.json")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = build_parser().parse_args(argv)
    t_start = time.perf_counter()
    parts = [x for x in a.parts.split(",") if x]
    bad = [x for x in parts if x not in PARTS]
    if bad:
        print(f"darc experiment table3: unknown parts {bad}", file=sys.stderr)
        return 2
    out = Path(a.out)
    if a.report_only:
        return _json_main(out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(None if a.no_cache else out / "cache")
    methods = [m for m in a.methods.split(",") if m]
    trajs = [t for t in a.trajs.split(",") if t]
    qs = [float(x) for x in a.qs.split(",") if x]
    etas = [float(x) for x in a.etas.split(",") if x]
    dispatcher = None
    if a.dispatch == "zenoh":
        from experiments.worker import DISPATCH_PORT, Dispatcher
        from services.runtime.transport import TransportConfig

        listen = tuple(a.listen or ()) or (() if a.connect else (f"tcp/127.0.0.1:{DISPATCH_PORT}",))
        dispatcher = Dispatcher(TransportConfig(listen=listen, connect=tuple(a.connect or ())), robot=a.robot)
        live = dispatcher.wait_workers(a.min_workers)
        print(f"dispatching to {len(live)} worker(s): {live}", file=sys.stderr)
    res: dict = {}
    all_specs, all_results = [], []
    n_run_before = 0
    try:
        if "table3" in parts or "figures" in parts:
            specs = table3_specs(a.trials, a.steps, methods, trajs, qs, etas, a.generator)
            n_run_before = sum(1 for s in specs if str(s["seed"]) not in cache.cell(cell_config(s, a.via))["results"])
            t0 = time.perf_counter()
            results = execute(specs, cache, a.via, a.workers, dispatcher, not a.no_progress, "table3")
            t3_wall = time.perf_counter() - t0
            all_specs += specs
            all_results += results
            cells = aggregate_table3(specs, results)
            res["table3"] = {"cells": cells, "claims": claims(cells), "claims_alt": claims(cells, "total_alt")
                             if a.via == "local" else []}
            res["discussion"] = DISCUSSION
            per = {}
            for s, r in zip(specs, results):
                per.setdefault(s["method"], {}).setdefault("N" if s["predictor"] == "nominal" else "P", []).append(r["wall_s"])
            per_m = {m: {k: float(np.mean(v)) for k, v in d.items()} for m, d in per.items()}
            # projection: 100 trials x 8 cells per mode per method, 500 steps (scaled linearly by steps)
            scale = 500.0 / a.steps
            proj = sum(800 * scale * t for d in per_m.values() for t in d.values())
            if len(per_m) < len(METHOD_ORDER) or any(len(d) < 2 for d in per_m.values()):
                proj = float("nan")
            res["timing"] = {"per_episode_s": per_m, "projected_full_table3_s": proj,
                             "workers_for_projection": max(1, a.workers if dispatcher is None else len(dispatcher.workers)),
                             "episodes_run": n_run_before,
                             "episodes_per_s": n_run_before / t3_wall if n_run_before and t3_wall > 0 else float("nan"),
                             "table3_wall_s": t3_wall,
                             "projected_full_table4_extra_episodes": 4 * 3 * 100}
        if "table4" in parts:
            tr4 = [t for t in trajs]
            specs4 = table4_specs(a.t4_trials or a.trials, a.steps, tr4, T4_HORIZONS, a.generator)
            results4 = execute(specs4, cache, a.via, a.workers, dispatcher, not a.no_progress, "table4")
            t4 = aggregate_table4(specs4, results4)
            res["table4"] = {"cells": t4, "claims": table4_claims(t4)}
        if "table5" in parts:
            res["table5"] = {"cells": table5(a.t5_repeats),
                             "note": (f"Ours: one process on this machine, {a.t5_repeats} plans per entry; "
                                      "`evaluate` = Planner.evaluate (FK + Jacobians + B + Riccati + J* + argmin for the "
                                      "whole set, compiled kernel) / candidates; `plan` = the whole Planner.plan "
                                      "(CVAE candidates + refinement + evaluate + control) / candidates. PO methods evaluate 21 "
                                      "candidates (20 + the current pose), NPO-HU 1. Paper: AMD 5975WX, candidates "
                                      "evaluated in parallel, in seconds.")}
        if "figures" in parts and a.via == "local":  # the services' episode report carries no traces
            res["figures"] = figures(all_specs, all_results, out / "figures")
    finally:
        if dispatcher is not None:
            res["dispatch_counts"] = dict(dispatcher.counts)
            dispatcher.close()
    wall = time.perf_counter() - t_start
    res["meta"] = {"command": "darc experiment table3 " + " ".join(argv), "wall_s": wall, "trials": a.trials,
                   "steps": a.steps, "workers": a.workers if dispatcher is None else len(res.get("dispatch_counts", {})),
                   "via": a.via, "dispatch": a.dispatch, "cpus": os.cpu_count(), "parts": parts,
                   "methods": methods, "trajs": trajs, "qs": qs, "etas": etas, "generator": a.generator,
                   "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "REPORT.md").write_text(render(res, out))
    if a.json:
        print(json.dumps(res, default=float))
    else:
        print(f"wrote {out / 'REPORT.md'} and {out / 'results.json'} in {wall:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
