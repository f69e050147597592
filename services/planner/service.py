"""Planner service: Algorithm 1 over Zenoh.

Reads ``darc/<robot>/state`` (robot_state), ``darc/<robot>/forecast`` (forecast) and
``darc/<robot>/human`` (human_pose, for the constant-velocity fallback). Queries
``darc/<robot>/sampler/candidates``. Writes ``darc/<robot>/cmd`` (command). Serves the stateless
``darc/<robot>/planner/plan`` queryable (plan_request -> plan_reply; msgpack or JSON).

For every state k the planner takes the forecast of step k (lockstep: it waits up to
``forecast_timeout`` for it) or, in realtime, the newest forecast that covers step k, shifted
to it (waiting only when there is none), builds the window ``[r(k), forecast(k+1..k+H)]``, draws the candidates from the sampler with the seed
``candidate_seed(seed, k)`` and publishes the command for step k. Without a sampler reply it
plans on the current configuration alone; without a forecast it extrapolates the last two
observed human poses at constant velocity; either marks the command and health 'degraded'
until that source works again. That logic is :class:`~services.planner.control.ControlStep`
(no Zenoh); this module decodes, calls it, encodes and publishes.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import logging
import threading
import time
from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from proto import keys
from services.runtime.config import add_service_args, config_from_args, service_parser, setup_logging
from services.domain.robot import FetchModel
from services.runtime.service import QueryFailed, Service
from services.runtime.affinity import SchedFields, add_sched_args
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.domain.candidates import CandidateSet
from services.planner.control import FORECAST_POLICIES, ControlStep, SourceHealth
from services.planner.core import Planner, PlannerConfig
from services.planner.pool import MAX_HORIZON, PlanPool, warm_plan
from services.domain.steps import STEP_WINDOW
from services.planner.prefetch import CandidatePrefetch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlannerServiceConfig(SchedFields):
    """robot : key prefix. seed : episode seed (candidate draws). Planner settings as
    :class:`~services.planner.core.PlannerConfig`. sampler_timeout, forecast_timeout : seconds
    to wait for a sampler reply and for the forecast of the current step. pool, workers : the
    plan queryable's worker pool ('thread' or 'process', size) — see ``darc bench pool``.
    publish_candidates : put the candidate set and its J* in every command (for viewers).
    speculate : draw step k+1's candidates right after step k's command, for the configuration
    the plant reaches if it follows it (used only on an exact match; see planner/prefetch.py).
    max_horizon : largest H a plan request may ask for (checked before any work). step_window :
    W, the steps around the current episode step in which states, forecasts and human poses
    are taken (services/domain/steps.py; proto/README.md, Step windows). clock : the episode's
    clock, lockstep or realtime. forecast : exact (wait for the forecast of the state's own
    step), newest (plan at once on the newest forecast that covers it, shifted; wait only when
    there is none) or auto (the default: exact in lockstep, newest in realtime; see
    :class:`~services.planner.control.ControlStep`). candidate_wait : seconds after a state's
    arrival that its step waits for its candidate set before it plans on the current
    configuration alone (0: as long as the draw takes; ``darc up`` sets a quarter of the
    period in realtime); with it and ``speculate`` in realtime, a speculative miss plans at once
    without a draw (the sampler is off the control path). speculate_tol : the largest difference
    (rad) from the predicted configuration at which the speculative set is used (0: exact;
    see planner/prefetch.py). rt_priority, nice, cpus, switch_interval : the process's scheduling
    (:class:`~services.runtime.affinity.Scheduling`)."""

    robot: str = "fetch"
    seed: int = 0
    method: str = PlannerConfig.method
    variant: str = PlannerConfig.variant
    H: int = PlannerConfig.H
    q_weight: float = PlannerConfig.q_weight
    r_weight: float = PlannerConfig.r_weight
    kappa: float = PlannerConfig.kappa
    w_theta: float = PlannerConfig.w_theta
    eta: float = PlannerConfig.eta
    alpha: tuple = PlannerConfig.alpha
    sigma_std: tuple = PlannerConfig.sigma_std
    sigma_is_std: bool = PlannerConfig.sigma_is_std
    dt: float = PlannerConfig.dt
    evaluator: str = PlannerConfig.evaluator
    solver: str | None = PlannerConfig.solver
    include_current: bool = PlannerConfig.include_current
    drift: str = PlannerConfig.drift
    sampler_timeout: float = PlannerConfig.dt / 2
    forecast_timeout: float = PlannerConfig.dt / 2
    pool: str = "thread"
    workers: int = 1
    publish_candidates: bool = False
    speculate: bool = True
    max_horizon: int = MAX_HORIZON
    step_window: int = STEP_WINDOW
    clock: str = "lockstep"
    forecast: str = "auto"
    candidate_wait: float = 0.0
    speculate_tol: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock: expected 'lockstep' or 'realtime' but found {self.clock!r}")
        if self.forecast not in ("auto",) + FORECAST_POLICIES:
            raise ValueError(f"forecast: expected one of {['auto', *FORECAST_POLICIES]} but found {self.forecast!r}")
        self.planner()  # validates method, H, dt, eta, ... with the planner's own messages
        for name in ("max_horizon", "step_window"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1 but found {v!r}")
        if self.H > self.max_horizon:
            raise ValueError(f"H: expected at most max_horizon = {self.max_horizon} but found {self.H}")
        for name, unit in (("candidate_wait", "seconds"), ("speculate_tol", "radians")):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 <= v < float("inf")):
                raise ValueError(f"{name}: expected a finite number of {unit} >= 0 but found {v!r}")
        for name in ("sampler_timeout", "forecast_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < float("inf")):
                raise ValueError(f"{name}: expected a finite number of seconds > 0 but found {v!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers: expected an integer >= 1 but found {self.workers!r}")

    def forecast_policy(self) -> str:
        """exact or newest (``forecast``, with auto resolved by ``clock``)."""
        if self.forecast != "auto":
            return self.forecast
        return "exact" if self.clock == "lockstep" else "newest"

    def planner(self) -> PlannerConfig:
        names = {f.name for f in fields(PlannerConfig)}
        kw = {f.name: getattr(self, f.name) for f in fields(self) if f.name in names}
        return PlannerConfig(**kw)  # tau, and solver when None, as the variant says (paper: tau = dt)


class RemoteGenerator:
    """Candidate generator that asks the sampler service (same contract as the in-process ones).

    While the sampler's liveliness token is down (``alive`` cleared) it does not wait for a
    reply: the set is theta0 alone at once, marked as a fallback. Every draw is reported:
    ``report(error)`` with the failure, or ``report("")`` when the sampler answered (the
    control step's :class:`~services.planner.control.SourceHealth`)."""

    def __init__(self, svc: Service, robot: str, timeout: float, alive: threading.Event | None = None,
                 report: Callable[[str], None] = lambda error: None):
        self.svc, self.robot, self.timeout = svc, robot, timeout
        self.alive, self.report = alive, report
        self._ids = itertools.count(1)  # request ids (two draw threads may ask at once)

    def generate(self, theta0: np.ndarray, K: int, rng) -> CandidateSet:
        """theta0 : (8,), K : candidates wanted, rng : seed -> CandidateSet (K' <= K, 8)."""
        seed = int(rng) if isinstance(rng, (int, np.integer)) else int(np.random.default_rng(rng).integers(2**31))
        n = next(self._ids)
        try:
            if self.alive is not None and not self.alive.is_set():
                raise QueryFailed("no sampler on the network (liveliness token absent)")
            rep = self.svc.query(keys.candidates(self.robot),
                                 {"id": f"{self.svc.name}-{n}", "theta0": theta0, "k": int(K), "seed": seed},
                                 "candidate_request", "candidate_reply", timeout=self.timeout)
        except QueryFailed as exc:
            self.report(str(exc))
            return CandidateSet(theta0[None].copy(), np.zeros(1), True, f"sampler unavailable ({exc}); current configuration only")
        self.report("")
        return CandidateSet(rep["theta"], rep["pose_error"], rep["fallback"], rep.get("note", ""))


class TimedPut:
    """``put(command)`` that first adds the previous put's duration (ms) as ``timings['put_prev']``."""

    def __init__(self, put: Callable[[dict], None]):
        self.put = put
        self.last_ms: float | None = None

    def __call__(self, cmd: dict) -> None:
        if self.last_ms is not None:
            cmd["timings"]["put_prev"] = self.last_ms
        t0 = time.perf_counter()
        self.put(cmd)
        self.last_ms = (time.perf_counter() - t0) * 1e3


def serve(cfg: PlannerServiceConfig, transport: TransportConfig, ready: threading.Event | None = None) -> None:
    """Wire a :class:`~services.planner.control.ControlStep` (the control path) and a
    :class:`~services.planner.pool.PlanPool` (the plan queryable) to Zenoh until stopped."""
    model = FetchModel()
    pc = cfg.planner()
    health = SourceHealth()
    with Service("planner", cfg.robot, transport, sched=cfg.scheduling()) as svc:
        svc.install_signal_handlers()
        gen = RemoteGenerator(svc, cfg.robot, cfg.sampler_timeout, alive=svc.watch_alive("sampler"),
                              report=functools.partial(health.report, "sampler"))
        planner = Planner(pc, model=model, generator=gen, seed=cfg.seed)
        realtime = cfg.clock == "realtime"
        prefetch = CandidatePrefetch(planner, model, cfg.dt, speculate=cfg.speculate, tolerance=cfg.speculate_tol,
                                     draw_on_miss=not (realtime and cfg.speculate and cfg.candidate_wait))
        core = ControlStep(planner, prefetch, health=health, forecast_timeout=cfg.forecast_timeout,
                           publish_candidates=cfg.publish_candidates, predictor_alive=svc.watch_alive("predictor"),
                           stopping=lambda: svc.stopping, window=cfg.step_window, forecast=cfg.forecast_policy(),
                           candidate_wait=cfg.candidate_wait or None)
        svc.status = core.status
        put_cmd = TimedPut(svc.publisher(keys.command(cfg.robot), "command"))
        pool = PlanPool(cfg.pool, cfg.workers, pc, generator=gen, max_horizon=cfg.max_horizon)

        def on_state(msg: dict) -> None:
            res = core.step(msg, publish=put_cmd)
            if res.reject is not None:
                svc.reject(*res.reject)

        def on_plan(msg: dict):
            return "plan_reply", pool.plan(msg, core.latest_forecast())

        svc.subscribe(keys.forecast(cfg.robot), "forecast", core.on_forecast, inline=True)
        svc.subscribe(keys.human(cfg.robot), "human_pose", core.on_human, inline=True)
        svc.subscribe(keys.state(cfg.robot), "robot_state", on_state, latest_only=True)  # plan on the newest state
        svc.queryable(keys.plan(cfg.robot), "plan_request", on_plan, workers=max(1, cfg.workers), demote=True)
        log.info("plan pool warmed up in %.2f s", pool.warm_up())
        warm_plan(planner, model)  # the control path's Planner too
        if ready is not None:
            ready.set()
        svc.run()
        pool.close()
        prefetch.close()
        log.info("candidate speculation: %s; late candidate sets: %d", prefetch.stats(), core.late)


def add_args(p: argparse.ArgumentParser) -> None:
    """The planner's flags (config fields default to SUPPRESS: only typed flags override the file)."""
    from services.planner.core import METHODS, VARIANTS

    add_service_args(p, "planner")
    p.add_argument("--robot", help="robot key prefix (default fetch)")
    p.add_argument("--seed", type=int, help="episode seed of the candidate draws (default 0)")
    p.add_argument("--method", choices=tuple(METHODS), help="Table 3 method (default PO-HU)")
    p.add_argument("--variant", choices=tuple(VARIANTS),
                   help="darc (default: pose changes priced and spread, limits seen) or paper (Algorithm 1 as printed)")
    p.add_argument("--horizon", "-H", dest="H", type=int, help="planning horizon H (default 8)")
    p.add_argument("--q", dest="q_weight", type=float, help="tracking weight: Q = q I6 (default 1500)")
    p.add_argument("--eta", type=float, help="disturbance strength of the human model (default 0.3)")
    p.add_argument("--solver", choices=("closed_form", "qp"),
                   help="closed_form (eq. (9)) or qp (CasADi, velocity and joint limits); default: the variant's")
    p.add_argument("--pool", choices=("thread", "process"), help="worker pool of the plan queryable (default thread)")
    p.add_argument("--workers", type=int, help="plan queryable workers (default 1)")
    p.add_argument("--drift", choices=("add", "mean"), help="DESIGN decision 6 ('mean' with the LSTM; default add)")
    p.add_argument("--publish-candidates", dest="publish_candidates", action="store_true",
                   help="put the candidate set and its J* in every command (for viewers: darc up --record)")
    p.add_argument("--no-speculate", dest="speculate", action="store_false",
                   help="draw candidates only when the state arrives (no speculative draw for the next step)")
    p.add_argument("--sampler-timeout", dest="sampler_timeout", type=float, help="wait for a sampler reply (s)")
    p.add_argument("--forecast-timeout", dest="forecast_timeout", type=float, help="wait for this step's forecast (s)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="the episode's clock (default lockstep)")
    p.add_argument("--forecast", choices=("auto",) + FORECAST_POLICIES,
                   help="exact: wait for the state's own forecast; newest: the newest that covers it, shifted; "
                        "auto (default): exact in lockstep, newest in realtime")
    add_sched_args(p)
    add_transport_args(p)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> int:
    setup_logging("planner", args.verbose)
    cfg = config_from_args(PlannerServiceConfig, args, "planner", parser)
    serve(cfg, transport_from_args(args, "planner"))
    return 0


def main(argv=None) -> int:
    p = service_parser("darc planner", __doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv), p)

