"""Sampler service: candidate joint configurations on a queryable.

Serves ``darc/<robot>/sampler/candidates`` (candidate_request -> candidate_reply). The
generator is the CVAE (``--generator cvae``, trained weights from models/) or the null-space
stand-in (``nullspace``). A request's ``seed`` makes the draw reproducible.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass

import numpy as np

from proto import keys
from proto.schema import MAX_ROWS, ProtoError
from services.runtime.config import add_service_args, config_from_args, service_parser, setup_logging
from services.domain.robot import FetchModel
from services.runtime.service import Service
from services.runtime.affinity import SchedFields, add_sched_args
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.sampler.generators import GENERATORS, make_generator
from services.domain.scenario import THETA_GIVEN

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SamplerConfig(SchedFields):
    """robot : key prefix. generator : 'cvae' (refined onto the exact pose), 'cvae-raw' or
    'nullspace'. k : default candidates per request. workers : queryable threads."""

    robot: str = "fetch"
    generator: str = "cvae"
    k: int = 20
    workers: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.generator not in GENERATORS:
            raise ValueError(f"generator: expected one of {list(GENERATORS)} but found {self.generator!r}")


def serve(cfg: SamplerConfig, transport: TransportConfig) -> None:
    model = FetchModel()
    gen = make_generator(cfg.generator, model)
    with Service("sampler", cfg.robot, transport, sched=cfg.scheduling()) as svc:

        def on_request(msg: dict):
            t0 = time.perf_counter()
            k = msg.get("k", cfg.k)
            if not 1 <= k <= MAX_ROWS:  # before any work: a reply holds at most MAX_ROWS candidates
                raise ProtoError("range", f"candidate_request.k: expected 1 <= k <= {MAX_ROWS} but found {k}")
            cs = gen.generate(msg["theta0"], k, msg.get("seed"))
            out = {"id": msg["id"], "theta": cs.theta, "pose_error": cs.pose_error, "fallback": bool(cs.fallback),
                   "note": cs.note[:4000], "timings": {"generate": (time.perf_counter() - t0) * 1e3}}
            return "candidate_reply", out

        svc.queryable(keys.candidates(cfg.robot), "candidate_request", on_request, workers=cfg.workers)
        t0 = time.perf_counter()
        gen.generate(np.array(THETA_GIVEN), cfg.k, 0)  # load the compiled kernels before declaring ready
        log.info("generator %s warmed up in %.2f s", cfg.generator, time.perf_counter() - t0)
        svc.run()


def add_args(p: argparse.ArgumentParser) -> None:
    """The sampler's flags (config fields default to SUPPRESS: only typed flags override the file)."""
    add_service_args(p, "sampler")
    p.add_argument("--robot", help="robot key prefix (default fetch)")
    p.add_argument("--generator", choices=GENERATORS,
                   help="candidates: cvae (refined onto the exact pose, default), cvae-raw (the paper's filter) or nullspace")
    p.add_argument("--k", type=int, help="default candidates per request (default 20)")
    p.add_argument("--workers", type=int, help="queryable worker threads (default 1)")
    add_sched_args(p)
    add_transport_args(p)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> int:
    setup_logging("sampler", args.verbose)
    cfg = config_from_args(SamplerConfig, args, "sampler", parser)
    serve(cfg, transport_from_args(args, "sampler"))
    return 0


def main(argv=None) -> int:
    p = service_parser("darc sampler", __doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv), p)
