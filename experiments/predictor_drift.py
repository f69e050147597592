"""DESIGN decision 6 measured in the closed loop: how the drift alpha enters in P mode.

'add' (paper-literal): the planner subtracts D alpha from the LSTM forecast's increments, as
it does for the nominal path. 'mean' (forecast-as-mean): the LSTM learned the realised path,
drift included, so its forecast is taken as the mean path and alpha is zeroed in the planner
(Sigma kept). Same seeds for both (paired)."""

from __future__ import annotations

import numpy as np

from services.domain.robot import FetchModel
from services.planner.core import PlannerConfig
from services.inprocess import EpisodeConfig, run_episode


def compare_drift(seeds=range(5), scenarios=("A", "B"), etas=(0.3, 0.6), method="PO-HU", H=4, steps=500) -> dict:
    model = FetchModel()
    cells = []
    for sc in scenarios:
        for eta in etas:
            row = {"scenario": sc, "eta": eta}
            for drift in ("add", "mean"):
                pc = PlannerConfig(method=method, H=H, eta=eta, drift=drift, variant="paper")  # as measured (DECISIONS §6)
                res = [run_episode(EpisodeConfig(scenario=sc, steps=steps, seed=s, planner=pc, predictor="lstm"), model)
                       for s in seeds]
                c = np.array([r.total_cost for r in res])
                row[drift] = {"cost_mean": float(c.mean()), "cost_std": float(c.std(ddof=1)) if len(c) > 1 else 0.0,
                              "tracking_error_mm": float(np.mean([r.tracking_error for r in res]) * 1e3)}
            row["better"] = "mean" if row["mean"]["cost_mean"] < row["add"]["cost_mean"] else "add"
            cells.append(row)
    better = {c["better"] for c in cells}
    return {"method": method, "H": H, "steps": steps, "seeds": list(seeds), "cells": cells,
            "default": "mean" if better == {"mean"} else ("add" if better == {"add"} else "mixed")}


def render_markdown(res: dict) -> str:
    lines = [f"Closed loop, {res['method']}, H = {res['H']}, LSTM forecast, seeds {res['seeds']} (mean C_total, tracking error):", "",
             "| scenario | eta | add (paper) | mean (forecast-as-mean) | better |", "|---|---|---|---|---|"]
    for c in res["cells"]:
        a, m = c["add"], c["mean"]
        lines.append(f"| {c['scenario']}_P | {c['eta']} | {a['cost_mean']:.1f} ± {a['cost_std']:.1f} ({a['tracking_error_mm']:.2f} mm) | "
                     f"{m['cost_mean']:.1f} ± {m['cost_std']:.1f} ({m['tracking_error_mm']:.2f} mm) | {c['better']} |")
    lines += ["", f"Default kept for P mode: `{res['default']}`."]
    return "\n".join(lines)
