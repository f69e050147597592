"""Planner service: Algorithm 1 over Zenoh.

Reads ``darc/<robot>/state`` (robot_state), ``darc/<robot>/forecast`` (forecast) and
``darc/<robot>/human`` (human_pose, for the constant-velocity fallback). Queries
``darc/<robot>/sampler/candidates``. Writes ``darc/<robot>/cmd`` (command). Serves the stateless
``darc/<robot>/planner/plan`` queryable (plan_request -> plan_reply; msgpack or JSON).

For every state k the planner waits (``forecast_timeout``) for the forecast of step k, builds
the window ``[r(k), forecast(k+1..k+H)]``, draws the candidates from the sampler with the seed
``candidate_seed(seed, k)`` and publishes the command for step k. Without a sampler reply it
plans on the current configuration alone; without a forecast it extrapolates the last two
observed human poses at constant velocity; either marks the command and health 'degraded'.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import threading
import time
from dataclasses import dataclass, fields

import numpy as np

from proto import keys
from services.runtime.config import from_file_and_args
from services.domain.robot import NPOSE, NTHETA, FetchModel
from services.runtime.service import QueryFailed, Service
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.domain.candidates import CandidateSet
from services.planner.control import window_constant_velocity, window_from_forecast
from services.planner.core import Planner, PlannerConfig
from services.planner.pool import PlanPool, plan_reply, planner_config_for, warm_plan
from services.planner.prefetch import CandidatePrefetch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlannerServiceConfig:
    """robot : key prefix. seed : episode seed (candidate draws). Planner settings as
    :class:`~services.planner.core.PlannerConfig`. sampler_timeout, forecast_timeout : seconds
    to wait for a sampler reply and for the forecast of the current step. pool, workers : the
    plan queryable's worker pool ('thread' or 'process', size) — see ``darc bench pool``.
    publish_candidates : put the candidate set and its J* in every command (for viewers).
    speculate : draw step k+1's candidates right after step k's command, for the configuration
    the plant reaches if it follows it (used only on an exact match; see planner/prefetch.py)."""

    robot: str = "fetch"
    seed: int = 0
    method: str = PlannerConfig.method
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
    solver: str = PlannerConfig.solver
    include_current: bool = PlannerConfig.include_current
    drift: str = PlannerConfig.drift
    sampler_timeout: float = 2.0
    forecast_timeout: float = 2.0
    pool: str = "thread"
    workers: int = 1
    publish_candidates: bool = False
    speculate: bool = True

    def planner(self) -> PlannerConfig:
        names = {f.name for f in fields(PlannerConfig)}
        kw = {f.name: getattr(self, f.name) for f in fields(self) if f.name in names}
        kw["tau"] = self.dt
        return PlannerConfig(**kw)


class RemoteGenerator:
    """Candidate generator that asks the sampler service (same contract as the in-process ones).

    While the sampler's liveliness token is down (``alive`` cleared) it does not wait for a
    reply: the set is theta0 alone at once, marked as a fallback."""

    def __init__(self, svc: Service, robot: str, timeout: float, alive: threading.Event | None = None):
        self.svc, self.robot, self.timeout = svc, robot, timeout
        self.alive = alive
        self.available = True
        self._ids = itertools.count(1)  # request ids (two draw threads may ask at once)

    def generate(self, theta0: np.ndarray, K: int, rng) -> CandidateSet:
        seed = int(rng) if isinstance(rng, (int, np.integer)) else int(np.random.default_rng(rng).integers(2**31))
        n = next(self._ids)
        try:
            if self.alive is not None and not self.alive.is_set():
                raise QueryFailed("no sampler on the network (liveliness token absent)")
            rep = self.svc.query(keys.candidates(self.robot),
                                 {"id": f"{self.svc.name}-{n}", "theta0": theta0, "k": int(K), "seed": seed},
                                 "candidate_request", "candidate_reply", timeout=self.timeout)
        except QueryFailed as exc:
            if self.available:
                log.warning("sampler unavailable, planning without pose optimisation: %s", exc)
            self.available = False
            self.svc.degraded_reason = f"sampler: {exc}"
            return CandidateSet(theta0[None].copy(), np.zeros(1), True, f"sampler unavailable ({exc}); current configuration only")
        if not self.available:
            log.info("sampler back: pose optimisation resumed")
        self.available = True
        return CandidateSet(rep["theta"], rep["pose_error"], rep["fallback"], rep.get("note", ""))


class Inputs:
    """Latest forecast per step and the last two observed human poses."""

    def __init__(self):
        self.cv = threading.Condition()
        self.forecasts: dict[int, dict] = {}
        self.latest_forecast: dict | None = None
        self.human: list[dict] = []

    def on_forecast(self, msg: dict) -> None:
        with self.cv:
            self.forecasts[msg["step"]] = msg
            for k in [k for k in self.forecasts if k < msg["step"] - 50]:
                del self.forecasts[k]
            if self.latest_forecast is None or msg["step"] >= self.latest_forecast["step"]:
                self.latest_forecast = msg
            self.cv.notify_all()

    def on_human(self, msg: dict) -> None:
        with self.cv:
            self.human = (self.human + [msg])[-2:]
            self.cv.notify_all()

    def wait_forecast(self, step: int, timeout: float, stopping, alive: threading.Event | None = None) -> dict | None:
        """The forecast of ``step``; None after ``timeout`` or at once while the predictor's
        liveliness token is down."""
        end = time.monotonic() + timeout
        with self.cv:
            while step not in self.forecasts:
                left = end - time.monotonic()
                if left <= 0 or stopping() or (alive is not None and not alive.is_set()):
                    return None
                self.cv.wait(min(left, 0.05))
            return self.forecasts[step]


def serve(cfg: PlannerServiceConfig, transport: TransportConfig, ready: threading.Event | None = None) -> None:
    model = FetchModel()
    pc = cfg.planner()
    inputs = Inputs()
    with Service("planner", cfg.robot, transport) as svc:
        svc.install_signal_handlers()
        gen = RemoteGenerator(svc, cfg.robot, cfg.sampler_timeout, alive=svc.watch_alive("sampler"))
        predictor_alive = svc.watch_alive("predictor")
        planner = Planner(pc, model=model, generator=gen, seed=cfg.seed)
        put_cmd = svc.publisher(keys.command(cfg.robot), "command")
        pool = PlanPool(cfg.pool, cfg.workers, pc, generator=gen)

        prefetch = CandidatePrefetch(planner, model, cfg.dt, speculate=cfg.speculate)
        last_put: list[float] = []  # duration of the previous command's encode + put (ms)

        def on_state(msg: dict) -> None:
            k = msg["step"]
            t0 = time.perf_counter()
            theta0 = np.concatenate([[msg["base"][2]], msg["arm"]])
            planner.step = k
            # the candidates depend on theta0 only: drawn since the last command (speculation) or
            # now, while the forecast is on its way
            fut = prefetch.for_state(k, theta0)
            fc = inputs.wait_forecast(k, cfg.forecast_timeout, lambda: svc.stopping, predictor_alive)
            notes = []
            if fc is not None:
                win = window_from_forecast(fc, pc.H)
            else:
                with inputs.cv:
                    win = window_constant_velocity(inputs.human, pc.H)
                if win is None:
                    svc.reject("no_reference", f"state {k}: no forecast and no human pose yet; no command")
                    if fut is not None:
                        fut.result()
                    return
                notes.append("predictor unavailable: constant-velocity extrapolation")
                svc.degraded_reason = "predictor"
            t1 = time.perf_counter()
            cs = fut.result() if fut is not None else None
            t2 = time.perf_counter()
            res = planner.plan(theta0, msg["base"][:2], win, pregenerated=cs)
            sampler_down = res.fallback and not gen.available
            if sampler_down:
                notes.append(res.note)
            degraded = fc is None or sampler_down
            if not degraded:
                svc.degraded_reason = ""
            timings = {k2: v * 1e3 for k2, v in res.timings.items()}
            timings["wait_forecast"] = (t1 - t0) * 1e3
            timings["wait_candidates"] = (t2 - t1) * 1e3
            if "_t_recv" in msg:
                timings["queue"] = (time.monotonic() - msg["_t_recv"]) * 1e3 - (time.perf_counter() - t0) * 1e3
            cmd = {"step": k, "t": msg["t"], "u": res.u, "theta_bar": res.theta_bar,
                   "J_star": float(res.J_star[res.index]), "method": pc.method, "degraded": degraded,
                   "note": "; ".join(notes), "timings": timings}
            if cfg.publish_candidates:
                cmd["candidates"], cmd["J_candidates"] = res.candidates, res.J_star
            if last_put:
                timings["put_prev"] = last_put[0]
            tp = time.perf_counter()
            put_cmd(cmd)
            last_put[:] = [(time.perf_counter() - tp) * 1e3]
            prefetch.after_command(k, theta0, res.u)

        def on_plan(msg: dict):
            with inputs.cv:
                fc = inputs.latest_forecast
            return "plan_reply", pool.plan(msg, fc)

        svc.subscribe(keys.forecast(cfg.robot), "forecast", inputs.on_forecast, inline=True)
        svc.subscribe(keys.human(cfg.robot), "human_pose", inputs.on_human, inline=True)
        svc.subscribe(keys.state(cfg.robot), "robot_state", on_state, latest_only=True)  # plan on the newest state
        svc.queryable(keys.plan(cfg.robot), "plan_request", on_plan, workers=max(1, cfg.workers))
        log.info("plan pool warmed up in %.2f s", pool.warm_up())
        warm_plan(planner, model)  # the control path's Planner too
        if ready is not None:
            ready.set()
        svc.run()
        pool.close()
        prefetch.close()
        log.info("candidate speculation: %s", prefetch.stats())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="darc planner", description=__doc__.splitlines()[0])
    p.add_argument("--config", help="TOML file with a [planner] table")
    p.add_argument("--robot")
    p.add_argument("--seed", type=int)
    p.add_argument("--method")
    p.add_argument("--horizon", "-H", dest="H", type=int)
    p.add_argument("--q", dest="q_weight", type=float)
    p.add_argument("--eta", type=float)
    p.add_argument("--solver", choices=("closed_form", "qp"))
    p.add_argument("--pool", choices=("thread", "process"))
    p.add_argument("--workers", type=int)
    p.add_argument("--drift", choices=("add", "mean"), help="DESIGN decision 6 ('mean' with the LSTM)")
    p.add_argument("--publish-candidates", dest="publish_candidates", action="store_true", default=None,
                   help="put the candidate set and its J* in every command (for viewers: darc up --record)")
    p.add_argument("--no-speculate", dest="speculate", action="store_false", default=None,
                   help="draw candidates only when the state arrives (no speculative draw for the next step)")
    p.add_argument("--sampler-timeout", dest="sampler_timeout", type=float)
    p.add_argument("--forecast-timeout", dest="forecast_timeout", type=float)
    p.add_argument("-v", "--verbose", action="store_true")
    add_transport_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s planner %(levelname)s %(message)s")
    over = {k: getattr(args, k) for k in ("robot", "seed", "method", "H", "q_weight", "eta", "solver", "pool", "workers",
                                          "sampler_timeout", "forecast_timeout", "drift", "publish_candidates", "speculate")}
    cfg = from_file_and_args(PlannerServiceConfig, args.config, "planner", over)
    serve(cfg, transport_from_args(args, "planner"))
    return 0
