"""The paper's Tables 3 and 4 on both plants: the kinematic plant (eq. (2) executed exactly)
and the physics plant (pybullet: motors, wheels, gravity, contacts).

    darc experiment physics --trials 30 --steps 500 --workers 2

Table 4: PO-HU tracking error against H in {1, 4, 6, 8} on A_N and B_N, both plants.
Table 3: all six methods on A_N and B_N, Q = 1500 I6, eta 0.3 and 0.6, on the physics plant
(the kinematic columns are the main report's). Every episode is cached as it completes
(``--out``/cache.jsonl), so an interrupted run resumes where it stopped. Writes
``--out``/results.json and REPORT.md.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from experiments.paper_data import METHOD_ORDER, PAPER_TABLE4
from experiments.stats import paired_t

T4_HORIZONS = (1, 4, 6, 8)
TRAJS = ("A", "B")
ETAS = (0.3, 0.6)
DEFAULT_OUT = "experiments/paper/physics"


# ---------------------------------------------------------------------------- running
def spec(table: str, plant: str, scenario: str, method: str, H: int, eta: float, seed: int, steps: int,
         variant: str) -> dict:
    return {"table": table, "plant": plant, "scenario": scenario, "method": method, "H": H, "eta": eta,
            "seed": seed, "steps": steps, "variant": variant}


def key(s: dict) -> str:
    return json.dumps(s, sort_keys=True)


def specs(trials: int, steps: int, variant: str) -> list[dict]:
    out = [spec("t4", plant, sc, "PO-HU", H, 0.3, seed, steps, variant)
           for plant in ("kinematic", "physics") for sc in TRAJS for H in T4_HORIZONS for seed in range(trials)]
    out += [spec("t3", "physics", sc, m, 8, eta, seed, steps, variant)
            for sc in TRAJS for eta in ETAS for m in METHOD_ORDER for seed in range(trials)]
    return out


def run_one(s: dict) -> dict:
    """One in-process episode (nominal reference, Q = 1500 I6) on the spec's plant."""
    from services.domain.robot import FetchModel
    from services.inprocess import EpisodeConfig, run_episode
    from services.planner.core import PlannerConfig
    from services.simulator.plant import make_plant

    model = FetchModel()
    pc = PlannerConfig(method=s["method"], H=s["H"], eta=s["eta"], variant=s["variant"])
    opts = {"seed": s["seed"]} if s["plant"] == "physics" else {}
    plant = make_plant(s["plant"], model, pc.dt, **opts)
    t0 = time.perf_counter()
    r = run_episode(EpisodeConfig(scenario=s["scenario"], steps=s["steps"], seed=s["seed"], planner=pc), model, plant)
    contacts = plant.contacts() if hasattr(plant, "contacts") else {}
    if hasattr(plant, "close"):
        plant.close()
    return {"total_cost": r.total_cost, "tracking_error_m": r.tracking_error, "saturated": r.saturated,
            "wall_s": time.perf_counter() - t0, **{f"contacts_{k}": float(v) for k, v in contacts.items()}}


def run_all(todo: list[dict], cache: Path, workers: int) -> None:
    """Run ``todo`` on ``workers`` processes, appending each result to ``cache`` as it completes."""
    from tqdm import tqdm

    with ProcessPoolExecutor(max_workers=workers) as ex, cache.open("a") as fh:
        futs = {ex.submit(run_one, s): s for s in todo}
        for f in tqdm(as_completed(futs), total=len(futs), desc="episodes", unit="ep"):
            fh.write(json.dumps({"spec": futs[f], "result": f.result()}) + "\n")
            fh.flush()


def load_cache(cache: Path) -> dict[str, dict]:
    if not cache.exists():
        return {}
    rows = (json.loads(line) for line in cache.read_text().splitlines() if line.strip())
    return {key(r["spec"]): r["result"] for r in rows}


# ---------------------------------------------------------------------------- statistics
def cell(done: dict, table: str, plant: str, sc: str, method: str, H: int, eta: float, trials: int, steps: int,
         variant: str, metric: str) -> np.ndarray:
    """(trials,) values of ``metric`` for one cell, by seed (paired across methods and plants)."""
    return np.array([done[key(spec(table, plant, sc, method, H, eta, s, steps, variant))][metric]
                     for s in range(trials)])


def summarise(done: dict, trials: int, steps: int, variant: str) -> dict:
    t4 = {f"{sc}_N": {plant: {str(H): _ms(cell(done, "t4", plant, sc, "PO-HU", H, 0.3, trials, steps, variant,
                                                "tracking_error_m") * 1e3) for H in T4_HORIZONS}
                      for plant in ("kinematic", "physics")} for sc in TRAJS}
    t3 = {}
    for sc in TRAJS:
        for eta in ETAS:
            costs = {m: cell(done, "t3", "physics", sc, m, 8, eta, trials, steps, variant, "total_cost")
                     for m in METHOD_ORDER}
            t3[f"{sc}_N|1500|{eta}"] = {m: {**_ms(c), "vs_PO-HU": paired_t(c, costs["PO-HU"])} for m, c in costs.items()}
    return {"table4_mm": t4, "table3_physics": t3, "claims": claims(t3)}


def _ms(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "std": float(np.std(x, ddof=1)) if len(x) > 1 else 0.0,
            "median": float(np.median(x)), "max": float(np.max(x)), "n": int(len(x))}


def claims(t3: dict) -> list[dict]:
    """The paper's Table 3 orderings, checked per cell on the physics plant (mean C_total)."""
    pairs = (("PO-HU", "NPO-HU"), ("PO-HU", "pPO-HU"), ("PO-HU", "PO-HU-1"), ("PO-HU", "PO-NHU"),
             ("NPO-HU", "NPO-NHU"))
    out = []
    for a, b in pairs:
        held = [c for c, row in t3.items() if row[a]["mean"] < row[b]["mean"]]
        out.append({"claim": f"{a} < {b}", "held": len(held), "cells": len(t3), "where": held})
    lowest = [c for c, row in t3.items() if min(row, key=lambda m: row[m]["mean"]) == "PO-HU"]
    out.append({"claim": "PO-HU lowest of the six", "held": len(lowest), "cells": len(t3), "where": lowest})
    return out


# ---------------------------------------------------------------------------- rendering
def render(res: dict, meta: dict) -> str:
    lines = [f"# The paper's Tables 3 and 4 on the physics plant ({meta['variant']} variant)", "",
             f"Command: `{meta['command']}` ({meta['trials']} paired trials x {meta['steps']} steps per cell, "
             f"wall {meta['wall_min']:.1f} min for the episodes run this time on {meta['workers']} workers).", "",
             "## Table 4: PO-HU mean tracking error (mm) against H (Q = 1500 I6, eta = 0.3)", "",
             "| traj | plant | " + " | ".join(f"H = {H}" for H in T4_HORIZONS) + " |",
             "|---|---|" + "---|" * len(T4_HORIZONS)]
    for traj, plants in res["table4_mm"].items():
        for plant, row in plants.items():
            lines.append(f"| {traj} | {plant} | " + " | ".join(f"{row[str(H)]['mean']:.2f} ± {row[str(H)]['std']:.2f}"
                                                             for H in T4_HORIZONS) + " |")
        paper = PAPER_TABLE4[traj]  # the paper gives no unit; its values read as metres
        lines.append(f"| {traj} | paper (Gazebo) | " + " | ".join(f"{paper[H][0] * 1e3:.0f} ± {paper[H][1] * 1e3:.0f}"
                                                                 for H in T4_HORIZONS) + " |")
    lines += ["", "## Table 3 on the physics plant: C_total (eq. 20), mean ± std; p of the paired t-test against PO-HU", "",
              "| cell | " + " | ".join(METHOD_ORDER) + " |", "|---|" + "---|" * len(METHOD_ORDER)]
    for c, row in res["table3_physics"].items():
        lines.append(f"| {c} | " + " | ".join(
            f"{row[m]['mean']:.1f} ± {row[m]['std']:.1f}" + ("" if m == "PO-HU" else f" (p {row[m]['vs_PO-HU']['p']:.2g})")
            for m in METHOD_ORDER) + " |")
    lines += ["", "## The paper's orderings on the physics plant", "", "| claim | held | where |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {c['held']} of {c['cells']} | {', '.join(c['where']) or '-'} |" for c in res["claims"]]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- command line
def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=30, help="paired trials per cell (default 30)")
    p.add_argument("--steps", type=int, default=500, help="control steps per episode (default 500)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--variant", choices=("paper", "darc"), default="paper",
                   help="planner variant (default paper: the literal method, as in the paper's columns)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder with the resumable cache (default {DEFAULT_OUT})")


def run(args: argparse.Namespace) -> int:
    from experiments.common import check_positive, command_line

    check_positive(args, ("trials", "steps", "workers"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "cache.jsonl"
    done = load_cache(cache)
    todo = [s for s in specs(args.trials, args.steps, args.variant) if key(s) not in done]
    t0 = time.perf_counter()
    if todo:
        run_all(todo, cache, args.workers)
    wall = (time.perf_counter() - t0) / 60
    res = summarise(load_cache(cache), args.trials, args.steps, args.variant)
    meta = {"command": command_line("darc experiment physics", args, add_args), "trials": args.trials, "steps": args.steps,
            "workers": args.workers, "variant": args.variant, "wall_min": wall, "episodes_run": len(todo)}
    (out / "results.json").write_text(json.dumps({"meta": meta, **res}, indent=1))
    (out / "REPORT.md").write_text(render(res, meta))
    print(f"wrote {out / 'REPORT.md'} ({len(todo)} episodes run, {wall:.1f} min)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="darc experiment physics", description=__doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
