"""The Section 5.2 report run end to end: the parts in order, then results.json, REPORT.md, figures.

``args`` is the namespace of :func:`experiments.table3.cli.add_args`, ``sel`` its parsed comma
lists (:func:`experiments.table3.cli.selection`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from experiments.table3.figures import figures
from experiments.table3.grid import T4_HORIZONS, table3_specs, table4_specs
from experiments.table3.render import DISCUSSION, TABLE5_NOTE, render
from experiments.table3.run import Cache, Executor, SchedulerError, cell_config, table5
from experiments.table3.stats import aggregate_table3, aggregate_table4, claims, table4_claims, targets, timing


def run_report(args, sel: dict, command: str) -> dict:
    """Run the parts asked for, write ``<out>/results.json`` and ``<out>/REPORT.md``; return the results."""
    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(None if args.no_cache else out / "cache")
    res: dict = {}
    with Executor(args.via, args.workers, args.scheduler, not args.no_progress) as ex:
        _run_parts(args, sel, cache, ex, out, res)
    res["meta"] = _meta(args, sel, command, time.perf_counter() - t_start, ex)
    res["meta"]["runs"] = cache.runs()  # the runs that computed this cache's episodes
    _write(out, res, args.json)
    return res


def _grid(args, sel: dict) -> dict[str, list[dict]]:
    """The episode specs of the parts asked for: ``{"table3 <variant>": [...], "table4": [...]}``
    (the paper variant's Table 3 also when only the figures, which are its, ask for it)."""
    parts, grid = sel["parts"], {}
    if "table3" in parts or "figures" in parts:
        variants = list(sel["variants"])
        if "figures" in parts and "paper" not in variants:
            variants.append("paper")
        for v in variants:
            grid[f"table3 {v}"] = table3_specs(args.trials, args.steps, sel["methods"], sel["trajs"], sel["qs"],
                                               sel["etas"], args.generator, variant=v)
    if "table4" in parts:
        grid["table4"] = table4_specs(args.t4_trials or args.trials, args.steps, sel["trajs"], T4_HORIZONS,
                                      args.generator)
    return grid


def _run_parts(args, sel: dict, cache: Cache, ex: Executor, out: Path, res: dict) -> None:
    """Fill ``res`` with the parts asked for. All their episodes run as one grid (one Dask
    submission: Table 4 shares Table 3's H = 8 / 4 episodes, the variants share LSTM forecasts)."""
    parts, grid = sel["parts"], _grid(args, sel)
    specs = {json.dumps(s, sort_keys=True): s for g in grid.values() for s in g}  # each episode once
    n_run = {name: sum(1 for s in g if not cache.has(s, args.via)) for name, g in grid.items()}
    n_grid = sum(1 for s in specs.values() if not cache.has(s, args.via))
    t0 = time.perf_counter()
    ex.run(list(specs.values()), cache, "grid")
    wall = time.perf_counter() - t0
    res["grid"] = {"episodes": len(specs), "episodes_run": n_grid, "wall_s": wall}
    got = {name: [cache.get(s, args.via) for s in g] for name, g in grid.items()}
    for v in sel["variants"]:
        _table3_part(args, grid[f"table3 {v}"], got[f"table3 {v}"], res, v, ex.n_workers, n_run[f"table3 {v}"],
                     (n_grid, wall))
    if "table4" in parts:
        t4 = aggregate_table4(grid["table4"], got["table4"])
        res["table4"] = {"cells": t4, "claims": table4_claims(t4)}
    if "table5" in parts:
        res["table5"] = {"cells": table5(args.t5_repeats), "note": TABLE5_NOTE.format(repeats=args.t5_repeats)}
    if "figures" in parts and args.via == "local":  # the services' episode report carries no traces
        res["figures"] = _relative(figures(grid["table3 paper"], got["table3 paper"], out / "figures"), out)


def _table3_part(args, specs: list[dict], results: list[dict], res: dict, variant: str, workers: int, n_run: int,
                 grid_run: tuple[int, float]) -> None:
    """Put one variant's Table 3 cells, claims, issue 14's targets and timing into
    ``res["table3"]`` / ``res["timing"]`` (paper) or ``res["table3_<variant>"]`` (its timing inside)."""
    cells = aggregate_table3(specs, results)
    out = {"variant": variant, "cells": cells, "claims": claims(cells),
           "claims_alt": claims(cells, "total_alt") if args.via == "local" else [], "targets": targets(cells)}
    tm = timing(specs, results, args.steps, workers, n_run, grid_run[1], grid_run=grid_run[0])
    if variant == "paper":
        res["table3"] = out
        res["discussion"] = DISCUSSION
        res["timing"] = tm
    else:
        res[f"table3_{variant}"] = out | {"timing": tm}


def _relative(paths: list[str], out: Path) -> list[str]:
    """Figure paths as results.json records them: relative to the output directory
    (``figures/fig5_tracking.png``), never a directory of the machine (the default ``--out`` is
    absolute)."""
    return [Path(p).relative_to(out).as_posix() for p in paths]


def _meta(args, sel: dict, command: str, wall: float, ex: Executor) -> dict:
    loads = ex.loads
    return {"command": command, "wall_s": wall, "trials": args.trials,
            "steps": args.steps, "workers": ex.n_workers, "executor": ex.label,
            "via": args.via, "cpus": os.cpu_count(), "parts": sel["parts"],
            "load": {"before": loads[0], "max": max(loads), "after": loads[-1], "samples": len(loads)} if loads else None,
            "methods": sel["methods"], "trajs": sel["trajs"], "qs": sel["qs"], "etas": sel["etas"],
            "variants": sel["variants"],
            "generator": args.generator, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}


def _write(out: Path, res: dict, as_json: bool) -> None:
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "REPORT.md").write_text(render(res, out))
    if as_json:
        print(json.dumps(res, default=float))
    else:
        print(f"wrote {out / 'REPORT.md'} and {out / 'results.json'} in {res['meta']['wall_s']:.0f} s", file=sys.stderr)


def rerender(out: Path) -> int:
    """Re-render REPORT.md (and the figures, from the cache) from ``<out>/results.json``; runs no episode."""
    res = json.loads((out / "results.json").read_text())
    meta = res["meta"]
    if "figures" in meta.get("parts", ()) and (out / "cache").is_dir():  # without the cache, keep the figures
        cache = Cache(out / "cache")
        specs = table3_specs(meta["trials"], meta["steps"], meta["methods"], meta["trajs"], meta["qs"], meta["etas"],
                             meta["generator"])
        pairs = [(s, cache.cell(cell_config(s, meta["via"]))["results"].get(str(s["seed"]))) for s in specs]
        pairs = [(s, r) for s, r in pairs if r is not None]
        res["figures"] = _relative(figures([s for s, _ in pairs], [r for _, r in pairs], out / "figures"), out)
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "REPORT.md").write_text(render(res, out))
    print(f"re-rendered {out / 'REPORT.md'}", file=sys.stderr)
    return 0
