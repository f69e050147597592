"""Plan requests (the ``plan`` queryable) evaluated in a worker pool. No Zenoh here.

:func:`plan_reply` turns a validated ``plan_request`` into ``plan_reply`` fields; omitted
fields take the planner's configured defaults. :class:`PlanPool` runs it on ``thread`` or
``process`` workers: candidates are drawn (or taken from the request) in the calling thread,
then evaluated by a worker, so a process worker needs no Zenoh session.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from proto.schema import ProtoError
from services.domain.errors import DarcValueError
from services.runtime.affinity import demote_this_thread
from services.domain.robot import NPOSE, NTHETA, THETA_NAMES, FetchModel, wrap_angle
from services.planner.core import VARIANT_FIELDS, Planner, PlannerConfig, candidate_seed, get_method
from services.domain.cost import CostWeights
from services.domain.human import Disturbance

_local = threading.local()


MAX_HORIZON = 64
"""Default largest H of a plan request (``PlannerServiceConfig.max_horizon``)."""
HEADING_TOL = 1e-9
"""|wrap(base[2] - theta0[0])| allowed: both are the heading phi (rad)."""


@functools.lru_cache(maxsize=1)
def _limits():
    return FetchModel().limits


def _check_limits(name: str, theta: np.ndarray) -> None:
    """ProtoError ``range`` unless every row of ``theta`` (N, 8) keeps its bounded joints within
    the robot's limits (the heading and the continuous joints have none)."""
    lim = _limits()
    b = ~lim.continuous
    bad = (theta[:, b] < lim.lower[b]) | (theta[:, b] > lim.upper[b])
    if np.any(bad):
        row, col = (int(i) for i in np.argwhere(bad)[0])
        j = int(np.flatnonzero(b)[col])
        where = f"[{row}, {j}]" if name.endswith("candidates") else f"[{j}]"
        raise ProtoError("range", f"{name}{where} ({THETA_NAMES[j]}): expected within [{lim.lower[j]:.4f}, "
                                  f"{lim.upper[j]:.4f}] rad but found {theta[row, j]:.6g}")


def check_request(base: PlannerConfig, req: dict, max_horizon: int = MAX_HORIZON) -> None:
    """The checks of a plan request before any work (ProtoError ``range``): 1 <= H <=
    ``max_horizon`` (H the request's, else the configured one, also when the reference is the
    planner's forecast); ``theta0`` and explicit ``candidates`` within the joint limits; and
    ``base[2]`` equal to ``theta0[0]`` (both are the heading) within :data:`HEADING_TOL` after
    wrapping."""
    H = req.get("H", base.H)
    if not 1 <= H <= max_horizon:
        raise ProtoError("range", f"plan_request.H: expected 1 <= H <= {max_horizon} (the planner's max_horizon) "
                                  f"but found {H}")
    theta0 = req["theta0"]
    _check_limits("plan_request.theta0", theta0[None])
    dphi = float(wrap_angle(req["base"][2] - theta0[0]))
    if abs(dphi) > HEADING_TOL:
        raise ProtoError("range", f"plan_request.base[2]: expected the heading theta0[0] = {theta0[0]:.9g} rad "
                                  f"(within {HEADING_TOL:g} after wrapping) but found {req['base'][2]:.9g}")
    if "candidates" in req:
        _check_limits("plan_request.candidates", req["candidates"])


def planner_config_for(base: PlannerConfig, req: dict) -> PlannerConfig:
    """The request's planner settings (H, method, variant, drift, kappa, w_theta over ``base``);
    a value the planner refuses is a ProtoError ``range`` naming it. A variant other than the
    base's comes with its own definition (:data:`~services.planner.core.VARIANT_FIELDS` as
    that variant sets them), not the base's overrides. ``drift`` says what the request's
    reference holds of the mean drift (a nominal path: 'add'; a forecast: 'mean')."""
    kw = {}
    for k in ("H", "method", "drift"):
        if k in req:
            kw[k] = req[k]
    if "variant" in req and req["variant"] != base.variant:
        kw["variant"] = req["variant"]
        kw.update({f: None for f in VARIANT_FIELDS})
    for k in ("kappa", "w_theta"):
        if k in req:
            kw[k] = req[k]
    try:
        return replace(base, **kw) if kw else base
    except DarcValueError as exc:
        raise ProtoError("range", f"plan_request: {exc}") from None


_WD_CACHE: dict = {}


def _weights_dist(cfg: PlannerConfig, req: dict) -> tuple[CostWeights, Disturbance]:
    """Validated weights and disturbance of a request (cached: validating Q, R, Sigma costs
    more than planning)."""
    key = (cfg,) + tuple(req[k].tobytes() if k in req else None for k in ("Q", "R", "alpha", "Sigma"))
    hit = _WD_CACHE.get(key)
    if hit is None:
        if len(_WD_CACHE) > 256:
            _WD_CACHE.clear()
        try:
            hit = _WD_CACHE[key] = _build_weights_dist(cfg, req)
        except DarcValueError as exc:  # Q, R not PSD / PD, Sigma not PSD, kappa < 0, ...
            raise ProtoError("range", f"plan_request: {exc}") from None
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
            raise ProtoError("shape", f"plan_request.reference: expected shape ({cfg.H + 1}, 6) for H = {cfg.H} but "
                                      f"found {ref.shape}")
        return ref
    if forecast is None:
        raise ProtoError("missing_field", f"plan_request.reference: omitted, and the planner has no forecast yet to "
                                          f"use instead (no predictor running); send reference: H + 1 = {cfg.H + 1} rows "
                                          f"[x, y, z, roll, pitch, yaw], r(0) then r~(1..{cfg.H}) (proto/README.md), "
                                          f"or let darc plan build one: darc plan --scenario A --step 0 --json ...")
    from services.planner.control import window_from_forecast

    return window_from_forecast(forecast, cfg.H)


def plan_reply(base: PlannerConfig, req: dict, forecast: dict | None, generator, submit=None,
               max_horizon: int = MAX_HORIZON) -> dict:
    """Full plan_request -> plan_reply fields. ``submit(fn, *args)`` runs the evaluation (a pool).
    A request the contract refuses raises ProtoError with its reason (:func:`check_request`:
    ``range``; a reference of the wrong shape: ``shape``; no reference and no forecast:
    ``missing_field``), before any planning."""
    check_request(base, req, max_horizon)
    cfg = planner_config_for(base, req)
    window = reference_for(cfg, req, forecast)
    _weights_dist(cfg, req)  # Q, R, Sigma checked here, in the calling thread
    cand, note = request_candidates(cfg, req, generator)
    out = evaluate_request(cfg, req, window, cand) if submit is None else \
        submit(evaluate_request, cfg, req, window, cand).result()
    if req.get("detail"):
        out.update(degraded=bool(note), note=note, candidates=cand)
    return out


def request_candidates(cfg: PlannerConfig, req: dict, generator) -> tuple[np.ndarray, str]:
    """(candidates (N, 8), note) of a plan request: the request's own set; for a
    pose-optimisation method a draw with seed ``candidate_seed(0, 0)``, theta0 first when
    ``include_current``; else theta0 alone. ``note`` is '' unless the draw fell back to theta0
    alone (no sampler, or no candidate survived): then it says why (the reply is degraded)."""
    theta0 = req["theta0"]
    meth = get_method(cfg.method)
    if "candidates" in req:
        return req["candidates"], ""
    if not meth.pose_optimisation:
        return theta0[None], ""
    cs = generator.generate(theta0, meth.n_candidates, candidate_seed(0, 0))
    if cs.fallback:
        return cs.theta, cs.note or "no candidate from the sampler; current configuration only"
    return (cs.theta if not cfg.include_current else np.vstack([theta0[None], cs.theta])), ""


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
    """Worker pool for plan requests: ``kind`` 'thread' (``size`` threads; the numba kernels
    release the GIL, the Python between them holds it) or 'process' (``size`` processes). A request's candidate
    set is evaluated by one worker in one batched call (splitting a set over workers measured
    slower: ``darc bench pool``)."""

    def __init__(self, kind: str, size: int, base: PlannerConfig, generator, max_horizon: int = MAX_HORIZON):
        if kind not in ("thread", "process"):
            raise DarcValueError(f"pool: expected 'thread' or 'process' but found {kind!r}")
        if size < 1:
            raise DarcValueError(f"workers: expected >= 1 but found {size}")
        self.kind, self.size, self.base, self.generator = kind, size, base, generator
        self.max_horizon = max_horizon
        # worker processes run plan queries, off the control path: normal policy even in a real-time planner
        self._ex = ProcessPoolExecutor(max_workers=size, initializer=demote_this_thread) if kind == "process" else None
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
            return plan_reply(self.base, req, forecast, self.generator, self._ex.submit, self.max_horizon)
        with self._slots:
            return plan_reply(self.base, req, forecast, self.generator, max_horizon=self.max_horizon)

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(cancel_futures=True)
