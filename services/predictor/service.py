"""Predictor service: forecasts of the human's next poses.

Reads ``darc/<robot>/human`` (human_pose). Writes ``darc/<robot>/forecast`` (forecast) for every
observed pose: the last observation and the next F poses. Backends (services/predictor/forecast.py):
``lstm`` (Appendix A, F = 6; hold fallback during its 10-pose warm-up, ``warm=false``),
``nominal`` (the known path of the scenario, for the paper's N experiments; F = ``horizon``),
``constant_velocity`` and ``hold``.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from proto import keys
from services.runtime.config import add_service_args, config_from_args, service_parser, setup_logging
from services.domain.robot import FetchModel
from services.runtime.service import Service
from services.runtime.affinity import SchedFields, add_sched_args
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.domain import cost, human
from services.domain.errors import Rejected
from services.domain.human import Disturbance
from services.domain.steps import STEP_WINDOW, EpisodeClock
from services.predictor.forecast import BACKENDS, make_predictor
from services.domain.scenario import SCENARIOS, initial_ee, scenario_human

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictorConfig(SchedFields):
    """robot : key prefix. backend : lstm, nominal, constant_velocity or hold. scenario, steps,
    alpha, dt : the known path for ``nominal`` (the same as the simulator's). horizon : poses
    per forecast for ``nominal`` (the LSTM always gives 6). history : poses kept. step_window :
    W, human poses more than W steps ahead of the last one, or older than it, are rejected
    (``future``, ``stale``) unless a new episode starts (services/domain/steps.py)."""

    robot: str = "fetch"
    backend: str = "nominal"
    scenario: str = "A"
    steps: int = 500
    alpha: tuple = human.ALPHA
    dt: float = cost.DT
    horizon: int = 24
    history: int = 32
    step_window: int = STEP_WINDOW

    def __post_init__(self):
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {list(BACKENDS)} but found {self.backend!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario: expected one of {list(SCENARIOS)} but found {self.scenario!r}")
        for name in ("steps", "horizon", "history", "step_window"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1 but found {v!r}")


def build_predictor(cfg: PredictorConfig):
    if cfg.backend == "nominal":
        dist = Disturbance(alpha=np.asarray(cfg.alpha, dtype=float), Sigma=np.zeros((3, 3)))  # the nominal needs alpha only
        nominal = scenario_human(cfg.scenario, cfg.steps, dist, cfg.dt, initial_ee(FetchModel())).nominal
        return make_predictor("nominal", nominal=nominal, horizon=cfg.horizon)
    return make_predictor(cfg.backend)


def serve(cfg: PredictorConfig, transport: TransportConfig) -> None:
    predictor = build_predictor(cfg)
    hist: deque = deque(maxlen=cfg.history)
    episode = EpisodeClock(cfg.dt, cfg.step_window)
    with Service("predictor", cfg.robot, transport, sched=cfg.scheduling()) as svc:
        put = svc.publisher(keys.forecast(cfg.robot), "forecast")

        last: list[dict] = []  # the last forecast published, for a resent step

        def on_human(msg: dict) -> None:
            k = msg["step"]
            if episode.admit("human pose", k, msg["t"], time.monotonic()):  # Rejected outside the window
                hist.clear()  # a new episode (or a restart of the simulator)
            elif hist and k == hist[-1][0]:
                if last and np.array_equal(msg["pose"], hist[-1][1]):  # the simulator resent the step (lockstep):
                    put(last[0])  # the forecast may have been lost before a subscriber was in place
                    return
                raise Rejected("stale", f"human pose {k}: expected a step after {k} (the last one forecast) but "
                                        "found it again with another pose")
            hist.append((k, msg["pose"]))
            fc = predictor.forecast(np.array([p for _, p in hist]), msg["step"])
            last[:] = [{"step": msg["step"], "t": msg["t"], "observed": msg["pose"], "poses": fc.poses,
                        "source": fc.source.split()[0], "warm": bool(fc.warm)}]
            put(last[0])

        svc.subscribe(keys.human(cfg.robot), "human_pose", on_human, inline=True)  # fast: no thread hop
        svc.run()


def add_args(p: argparse.ArgumentParser) -> None:
    """The predictor's flags (config fields default to SUPPRESS: only typed flags override the file)."""
    add_service_args(p, "predictor")
    p.add_argument("--robot", help="robot key prefix (default fetch)")
    p.add_argument("--backend", choices=BACKENDS, help="forecast source (default nominal: the known path)")
    p.add_argument("--scenario", choices=SCENARIOS, help="the known path of 'nominal' (the simulator's scenario)")
    p.add_argument("--steps", type=int, help="episode length of the known path (the simulator's steps)")
    p.add_argument("--horizon", type=int, help="poses per forecast for 'nominal' (the LSTM always gives 6)")
    add_sched_args(p)
    add_transport_args(p)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> int:
    setup_logging("predictor", args.verbose)
    cfg = config_from_args(PredictorConfig, args, "predictor", parser)
    serve(cfg, transport_from_args(args, "predictor"))
    return 0


def main(argv=None) -> int:
    p = service_parser("darc predictor", __doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv), p)
