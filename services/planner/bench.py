"""``darc bench planner``: time of evaluating a candidate set (Jacobians + B + Riccati + argmin).

Grid of the paper's Table 5: N in {1, 20, 100} candidates, H in {4, 8, 12, 16, 20, 24}.
Runs on one core (the process is pinned to CPU 0 where the OS allows it).
"""

from __future__ import annotations

import os
import time

import numpy as np

from services.common.robot import FetchModel
from services.planner.core import Planner, PlannerConfig
from services.planner.candidates import NullSpaceGenerator
from services.simulator.episode import THETA_GIVEN

CANDIDATES = (1, 20, 100)
HORIZONS = (4, 8, 12, 16, 20, 24)


def pin_one_core() -> bool:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        return True
    except (AttributeError, OSError):
        return False


def bench_planner(candidates=CANDIDATES, horizons=HORIZONS, repeats: int = 300,
                  evaluator: str = "compiled", seed: int = 0) -> dict:
    """Return ``{"results": [{"candidates", "horizon", "p50_ms", "p99_ms"}, ...], ...}``."""
    pinned = pin_one_core()
    model = FetchModel()
    rng = np.random.default_rng(seed)
    theta0 = np.array(THETA_GIVEN)
    gen = NullSpaceGenerator(model)
    pool = gen.generate(theta0, max(candidates), rng).theta
    while len(pool) < max(candidates):
        pool = np.vstack([pool, gen.generate(theta0, max(candidates), rng).theta])
    s0 = model.fk(theta0)
    results = []
    for H in horizons:
        planner = Planner(PlannerConfig(H=H, evaluator=evaluator), model=model)
        win = s0 + np.cumsum(rng.normal(0, 0.01, (H + 1, 6)), axis=0)
        for N in candidates:
            cand = pool[:N]
            for _ in range(10):
                planner.evaluate(cand, theta0, np.zeros(2), win)
            ts = np.empty(repeats)
            for i in range(repeats):
                t = time.perf_counter()
                planner.evaluate(cand, theta0, np.zeros(2), win)
                ts[i] = time.perf_counter() - t
            results.append({"candidates": N, "horizon": H,
                            "p50_ms": round(float(np.median(ts) * 1e3), 4),
                            "p99_ms": round(float(np.percentile(ts, 99) * 1e3), 4)})
    return {"results": results, "evaluator": evaluator, "repeats": repeats, "pinned_one_core": pinned}
