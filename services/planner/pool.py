"""Plan requests (the ``plan`` queryable) evaluated in a worker pool. No Zenoh here.

:func:`plan_reply` turns a validated ``plan_request`` into ``plan_reply`` fields; omitted
fields take the planner's configured defaults. :class:`PlanPool` runs it on ``thread`` or
``process`` workers: candidates are drawn (or taken from the request) in the calling thread,
then evaluated by a worker, so a process worker needs no Zenoh session.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from services.domain.errors import DarcValueError
from services.domain.robot import NPOSE, NTHETA, FetchModel
from services.planner.core import Planner, PlannerConfig, candidate_seed, get_method
from services.domain.cost import CostWeights
from services.domain.human import Disturbance

_local = threading.local()


def planner_config_for(base: PlannerConfig, req: dict) -> PlannerConfig:
    kw = {}
    if "H" in req:
        kw["H"] = req["H"]
    if "method" in req:
        kw["method"] = req["method"]
    for k in ("kappa", "w_theta"):
        if k in req:
            kw[k] = req[k]
    return replace(base, **kw) if kw else base


_WD_CACHE: dict = {}


def _weights_dist(cfg: PlannerConfig, req: dict) -> tuple[CostWeights, Disturbance]:
    """Validated weights and disturbance of a request (cached: validating Q, R, Sigma costs
    more than planning)."""
    key = (cfg,) + tuple(req[k].tobytes() if k in req else None for k in ("Q", "R", "alpha", "Sigma"))
    hit = _WD_CACHE.get(key)
    if hit is None:
        if len(_WD_CACHE) > 256:
            _WD_CACHE.clear()
        hit = _WD_CACHE[key] = _build_weights_dist(cfg, req)
    return hit


def _build_weights_dist(cfg: PlannerConfig, req: dict) -> tuple[CostWeights, Disturbance]:
    w = cfg.weights()
    Q = req.get("Q", w.Q)
    R = req.get("R", w.R)
    weights = CostWeights(Q=Q, R=R, kappa=cfg.kappa, w_theta=cfg.w_theta)
    d = cfg.disturbance()
    dist = Disturbance(alpha=req.get("alpha", d.alpha), Sigma=req.get("Sigma", d.Sigma))
    return weights, dist


def _planner(cfg: PlannerConfig, weights: CostWeights, dist: Disturbance) -> Planner:
    """A cached Planner per (thread or process, parameters)."""
    cache = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = {}
        _local.model = FetchModel()
    key = (cfg, weights.Q.tobytes(), weights.R.tobytes(), dist.alpha.tobytes(), dist.Sigma.tobytes())
    pl = cache.get(key)
    if pl is None:
        if len(cache) > 32:
            cache.clear()
        pl = cache[key] = Planner(cfg, model=_local.model, weights=weights, disturbance=dist)
    return pl


def evaluate_request(cfg: PlannerConfig, req: dict, window: np.ndarray, cand: np.ndarray) -> dict:
    """Worker side: plan on explicit candidates ``cand`` (N, 8); returns plan_reply fields."""
    weights, dist = _weights_dist(cfg, req)
    pl = _planner(cfg, weights, dist)
    base = req["base"]
    res = pl.plan(req["theta0"], base[:2], window, candidates=cand)
    out = {"u": res.u, "u_seq": res.u_seq, "theta_bar": res.theta_bar, "J_star": res.J_star,
           "index": res.index, "method": cfg.method, "exceeds_limits": res.exceeds_limits,
           "timings": {k: v * 1e3 for k, v in res.timings.items()}}
    if "id" in req:
        out["id"] = req["id"]
    return out


def reference_for(cfg: PlannerConfig, req: dict, forecast: dict | None) -> np.ndarray:
    if "reference" in req:
        ref = req["reference"]
        if ref.shape != (cfg.H + 1, NPOSE):
            raise DarcValueError(f"plan_request.reference: expected shape ({cfg.H + 1}, 6) for H = {cfg.H} but found {ref.shape}")
        return ref
    if forecast is None:
        raise DarcValueError("plan_request.reference: omitted, and the planner has no forecast yet to use instead")
    from services.planner.control import window_from_forecast

    return window_from_forecast(forecast, cfg.H)


def plan_reply(base: PlannerConfig, req: dict, forecast: dict | None, generator, submit=None) -> dict:
    """Full plan_request -> plan_reply fields. ``submit(fn, *args)`` runs the evaluation (a pool)."""
    cfg = planner_config_for(base, req)
    window = reference_for(cfg, req, forecast)
    theta0 = req["theta0"]
    meth = get_method(cfg.method)
    if "candidates" in req:
        cand = req["candidates"]
    elif meth.pose_optimisation:
        cs = generator.generate(theta0, meth.n_candidates, candidate_seed(0, 0))
        cand = cs.theta if cs.fallback or not cfg.include_current else np.vstack([theta0[None], cs.theta])
    else:
        cand = theta0[None]
    if submit is None:
        return evaluate_request(cfg, req, window, cand)
    return submit(evaluate_request, cfg, req, window, cand).result()


def warm_plan(planner: Planner, model: FetchModel) -> None:
    """One plan at the 'Given' configuration on 3 explicit candidates: loads the compiled
    kernels and fills ``planner``'s caches. plan() with explicit candidates keeps no state."""
    from services.domain.scenario import THETA_GIVEN

    theta0 = np.array(THETA_GIVEN)
    window = np.repeat(model.fk(theta0)[None], planner.config.H + 1, axis=0)
    planner.plan(theta0, np.zeros(2), window, candidates=theta0[None] + np.linspace(-0.01, 0.01, 3)[:, None])


def warm_request(cfg: PlannerConfig, hold: float = 0.0) -> None:
    """Warm this thread's cached Planner for ``cfg`` (:func:`warm_plan`). ``hold`` keeps the
    worker busy that long so that a process pool given ``size`` of these at once starts all
    its processes."""
    weights, dist = _weights_dist(cfg, {})
    warm_plan(_planner(cfg, weights, dist), _local.model)
    if hold:
        time.sleep(hold)


class PlanPool:
    """Worker pool for plan requests: ``kind`` 'thread' (``size`` threads; Pinocchio holds the
    GIL, the numba kernels release it) or 'process' (``size`` processes). A request's candidate
    set is evaluated by one worker in one batched call (splitting a set over workers measured
    slower: ``darc bench pool``)."""

    def __init__(self, kind: str, size: int, base: PlannerConfig, generator):
        if kind not in ("thread", "process"):
            raise DarcValueError(f"pool: expected 'thread' or 'process' but found {kind!r}")
        if size < 1:
            raise DarcValueError(f"workers: expected >= 1 but found {size}")
        self.kind, self.size, self.base, self.generator = kind, size, base, generator
        self._ex = ProcessPoolExecutor(max_workers=size) if kind == "process" else None
        self._slots = threading.Semaphore(size)

    def warm_up(self) -> float:
        """Plan one synthetic request in this process (thread kind) or in every worker process
        (process kind) so the first real request does not pay for loading the compiled kernels
        (~1.2 s measured: at 1000 queries/s that backlog alone overflowed the query queue).
        Returns the seconds it took."""
        t0 = time.perf_counter()
        if self._ex is None:
            warm_request(self.base)
        else:
            barrier = [self._ex.submit(warm_request, self.base, 0.2) for _ in range(self.size)]
            for f in barrier:
                f.result()
        return time.perf_counter() - t0

    def plan(self, req: dict, forecast: dict | None) -> dict:
        """Thread kind: evaluated in the calling thread, at most ``size`` at a time (the
        queryable runs ``size`` worker threads); process kind: in a worker process."""
        if self._ex is not None:
            return plan_reply(self.base, req, forecast, self.generator, self._ex.submit)
        with self._slots:
            return plan_reply(self.base, req, forecast, self.generator)

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(cancel_futures=True)
