"""``darc bench sampler``: time of one candidate-set draw (decode + limits + pose filter +
best-K + self-collision, optionally DLS refinement) on the paper's 'Given' configuration."""

from __future__ import annotations

import os
import time

import numpy as np

from services.domain.robot import FetchModel, wrap_angle
from services.runtime.affinity import pin_one_core
from services.sampler.sampler import CVAESampler
from services.domain.scenario import THETA_GIVEN


def bench_sampler(samples=(100, 200), repeats: int = 300, k: int = 20) -> dict:
    pinned = pin_one_core()
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None  # at the start: a shared machine's timings need it
    model = FetchModel()
    theta0 = np.array(THETA_GIVEN)
    s0 = model.fk(theta0)
    results = []
    for n in samples:
        for refine in (False, True):
            for collision in (True, False):
                smp = CVAESampler(fetch_model=model, n_samples=n, k=k, refine=refine, self_collision=collision)
                for i in range(10):
                    smp.generate(theta0, k, i)
                ts = np.empty(repeats)
                errs = []
                for i in range(repeats):
                    t = time.perf_counter()
                    cs = smp.generate(theta0, k, 1000 + i)
                    ts[i] = time.perf_counter() - t
                    e = model.fk(cs.theta) - s0
                    e[:, 3:] = wrap_angle(e[:, 3:])
                    errs.append(e)
                e = np.concatenate(errs)
                results.append({"samples": n, "refine": refine, "self_collision": collision,
                                "p50_ms": round(float(np.median(ts) * 1e3), 4),
                                "p99_ms": round(float(np.percentile(ts, 99) * 1e3), 4),
                                "pose_rmse": float(np.sqrt(np.mean(e**2)))})
    return {"results": results, "k": k, "repeats": repeats, "pinned_one_core": pinned, "loadavg": load}
