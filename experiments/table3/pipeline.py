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
from experiments.table3.run import Cache, cell_config, execute, table5
from experiments.table3.stats import aggregate_table3, aggregate_table4, claims, table4_claims, targets, timing


def run_report(args, sel: dict, command: str) -> dict:
    """Run the parts asked for, write ``<out>/results.json`` and ``<out>/REPORT.md``; return the results."""
    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(None if args.no_cache else out / "cache")
    dispatcher = _dispatcher(args)
    res: dict = {}
    try:
        _run_parts(args, sel, cache, dispatcher, out, res)
    finally:
        if dispatcher is not None:
            res["dispatch_counts"] = dict(dispatcher.counts)
            dispatcher.close()
    res["meta"] = _meta(args, sel, command, time.perf_counter() - t_start, dispatcher, res)
    _write(out, res, args.json)
    return res


def _dispatcher(args: argparse.Namespace):
    """A Zenoh Dispatcher with at least ``--min-workers`` workers, or None for local dispatch."""
    if args.dispatch != "zenoh":
        return None
    from experiments.worker import DISPATCH_PORT, Dispatcher
    from services.runtime.transport import TransportConfig

    listen = tuple(args.listen or ()) or (() if args.connect else (f"tcp/127.0.0.1:{DISPATCH_PORT}",))
    dispatcher = Dispatcher(TransportConfig(listen=listen, connect=tuple(args.connect or ())), robot=args.robot)
    live = dispatcher.wait_workers(args.min_workers)
    print(f"dispatching to {len(live)} worker(s): {live}", file=sys.stderr)
    return dispatcher


def _run_parts(args, sel: dict, cache: Cache, dispatcher, out: Path, res: dict) -> None:
    """Fill ``res`` with the parts asked for, in the order table3, table4, table5, figures."""
    parts = sel["parts"]
    specs, results = [], []
    if "table3" in parts or "figures" in parts:
        for variant in sel["variants"]:
            sv, rv = _run_table3(args, sel, cache, dispatcher, res, variant)
            if variant == "paper":
                specs, results = sv, rv
        if "paper" not in sel["variants"] and "figures" in parts:  # the figures are the paper variant's
            specs, results = _run_table3(args, sel, cache, dispatcher, {}, "paper")
    if "table4" in parts:
        specs4 = table4_specs(args.t4_trials or args.trials, args.steps, sel["trajs"], T4_HORIZONS, args.generator)
        t4 = aggregate_table4(specs4, execute(specs4, cache, args.via, args.workers, dispatcher,
                                              not args.no_progress, "table4"))
        res["table4"] = {"cells": t4, "claims": table4_claims(t4)}
    if "table5" in parts:
        res["table5"] = {"cells": table5(args.t5_repeats), "note": TABLE5_NOTE.format(repeats=args.t5_repeats)}
    if "figures" in parts and args.via == "local":  # the services' episode report carries no traces
        res["figures"] = figures(specs, results, out / "figures")


def _run_table3(args, sel: dict, cache: Cache, dispatcher, res: dict, variant: str = "paper") -> tuple[list[dict], list[dict]]:
    """Run (or take from the cache) the Table 3 grid of one planner variant; put its cells,
    claims, issue 14's targets and timing into ``res["table3"]`` / ``res["timing"]`` (paper) or
    ``res["table3_<variant>"]`` (its timing inside)."""
    specs = table3_specs(args.trials, args.steps, sel["methods"], sel["trajs"], sel["qs"], sel["etas"], args.generator,
                         variant=variant)
    n_run = sum(1 for s in specs if not cache.has(s, args.via))
    t0 = time.perf_counter()
    results = execute(specs, cache, args.via, args.workers, dispatcher, not args.no_progress, f"table3 {variant}")
    wall = time.perf_counter() - t0
    cells = aggregate_table3(specs, results)
    out = {"variant": variant, "cells": cells, "claims": claims(cells),
           "claims_alt": claims(cells, "total_alt") if args.via == "local" else [], "targets": targets(cells)}
    workers = args.workers if dispatcher is None else len(dispatcher.workers)
    tm = timing(specs, results, args.steps, workers, n_run, wall)
    if variant == "paper":
        res["table3"] = out
        res["discussion"] = DISCUSSION
        res["timing"] = tm
    else:
        res[f"table3_{variant}"] = out | {"timing": tm}
    return specs, results


def _meta(args, sel: dict, command: str, wall: float, dispatcher, res: dict) -> dict:
    return {"command": command, "wall_s": wall, "trials": args.trials,
            "steps": args.steps, "workers": args.workers if dispatcher is None else len(res.get("dispatch_counts", {})),
            "via": args.via, "dispatch": args.dispatch, "cpus": os.cpu_count(), "parts": sel["parts"],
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
        res["figures"] = figures([s for s, _ in pairs], [r for _, r in pairs], out / "figures")
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "REPORT.md").write_text(render(res, out))
    print(f"re-rendered {out / 'REPORT.md'}", file=sys.stderr)
    return 0
