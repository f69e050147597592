"""``darc bench planner``: time of evaluating a candidate set (Jacobians + B + Riccati + argmin).

Grid of the paper's Table 5: N in {1, 20, 100} candidates, H in {4, 8, 12, 16, 20, 24}.
Runs on one core (the process is pinned to CPU 0 where the OS allows it).
"""

from __future__ import annotations

import os
import time

import numpy as np

from services.domain.robot import FetchModel
from services.planner.core import Planner, PlannerConfig
from services.runtime.affinity import pin_one_core
from services.sampler.generators import NullSpaceGenerator
from services.domain.scenario import THETA_GIVEN

CANDIDATES = (1, 20, 100)
HORIZONS = (4, 8, 12, 16, 20, 24)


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


def _split_eval(args):
    """Process-pool task: evaluate a chunk of candidates (module level so it pickles)."""
    from services.planner.pool import _planner

    cfg, weights, dist, cand, theta0, base, win = args
    return _planner(cfg, weights, dist).evaluate(cand, theta0, base, win).J_star


def bench_pool(repeats: int = 200, n_requests: int = 400, clients: int = 4, seed: int = 0) -> dict:
    """Worker pool vs one batched evaluation (``darc bench pool``).

    single : one plan request (N = 20 and 100, H = 8): the whole set in one call, or split in
    two halves over a 2-thread or 2-process pool. concurrent : ``clients`` threads sending
    ``n_requests`` plan requests in total through :class:`~services.planner.pool.PlanPool`
    ('thread' with 1 or 2 workers, 'process' with 2): requests/s and latency.
    """
    from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

    from services.planner.pool import PlanPool, _planner, _weights_dist

    model = FetchModel()
    rng = np.random.default_rng(seed)
    theta0 = np.array(THETA_GIVEN)
    gen = NullSpaceGenerator(model)
    pool_c = np.vstack([gen.generate(theta0, 100, rng).theta for _ in range(2)])[:100]
    cfg = PlannerConfig(H=8)
    weights, dist = _weights_dist(cfg, {})
    win = model.fk(theta0) + np.cumsum(rng.normal(0, 0.01, (9, 6)), axis=0)
    base = np.zeros(2)
    single = []
    tex, pex = ThreadPoolExecutor(2), ProcessPoolExecutor(2)
    try:
        list(pex.map(_split_eval, [(cfg, weights, dist, pool_c[:10], theta0, base, win)] * 4))  # warm the workers
        for N in (20, 100):
            cand = pool_c[:N]
            halves = [cand[: N // 2], cand[N // 2:]]
            pl = _planner(cfg, weights, dist)

            def batched():
                return pl.evaluate(cand, theta0, base, win).J_star

            def threads():
                pls = [Planner(cfg, model=model) for _ in range(2)] if not hasattr(threads, "pls") else threads.pls
                threads.pls = pls
                futs = [tex.submit(p.evaluate, h, theta0, base, win) for p, h in zip(pls, halves)]
                return np.concatenate([f.result().J_star for f in futs])

            def processes():
                return np.concatenate(list(pex.map(_split_eval, [(cfg, weights, dist, h, theta0, base, win) for h in halves])))

            for name, fn in (("batched", batched), ("thread-split-2", threads), ("process-split-2", processes)):
                assert np.allclose(fn(), batched(), rtol=1e-12)
                ts = np.empty(repeats)
                for i in range(repeats):
                    t = time.perf_counter()
                    fn()
                    ts[i] = time.perf_counter() - t
                single.append({"candidates": N, "horizon": 8, "mode": name,
                               "p50_ms": round(float(np.median(ts) * 1e3), 4),
                               "p99_ms": round(float(np.percentile(ts, 99) * 1e3), 4)})
    finally:
        tex.shutdown()
        pex.shutdown()
    req = {"theta0": theta0, "base": np.zeros(3), "reference": win, "candidates": pool_c[:20]}
    concurrent = []
    for kind, size in (("thread", 1), ("thread", 2), ("process", 2)):
        pp = PlanPool(kind, size, cfg, generator=gen)
        try:
            pp.plan(req, None)
            if kind == "process":
                for _ in range(4):
                    pp.plan(req, None)
            lat = []
            lock = __import__("threading").Lock()

            def client(n):
                for _ in range(n):
                    t = time.perf_counter()
                    pp.plan(req, None)
                    with lock:
                        lat.append(time.perf_counter() - t)

            t0 = time.perf_counter()
            with ThreadPoolExecutor(clients) as ex:
                list(ex.map(client, [n_requests // clients] * clients))
            wall = time.perf_counter() - t0
            concurrent.append({"pool": kind, "workers": size, "clients": clients, "requests": len(lat),
                               "requests_per_s": round(len(lat) / wall, 1),
                               "p50_ms": round(float(np.median(lat) * 1e3), 3),
                               "p99_ms": round(float(np.percentile(lat, 99) * 1e3), 3)})
        finally:
            pp.close()
    return {"single": single, "concurrent": concurrent}
