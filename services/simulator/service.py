"""Simulator service: closes the loop. Owns the scenario, the human model and the plant.

Reads ``darc/<robot>/cmd`` (command). Writes ``darc/<robot>/human`` (human_pose) and
``darc/<robot>/state`` (robot_state, with the cost terms of eq. (20) of the step that led to it)
every step k = 0..T (T: the end state, after the last command), and ``darc/<robot>/episode``
at the end.

Wiring only: the clocks (lockstep, realtime with its deadman), missed steps, latencies and the
summary are :class:`services.simulator.loop.EpisodeLoop`; health is ``degraded`` while it runs
at zero velocity for want of a command.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from proto import keys
from services.runtime.config import add_service_args, config_from_args, service_parser, setup_logging
from services.domain.robot import FetchModel
from services.runtime.service import Service
from services.runtime.affinity import SchedFields, add_sched_args
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.domain import cost, human
from services.domain.scenario import SCENARIOS, THETA_GIVEN
from services.simulator.episode import Simulation, SimulationConfig
from services.simulator.loop import MAX_MISSED, EpisodeLoop, Observation, missed_failure
from services.simulator.plant import PLANTS, make_plant
from services.domain.steps import STEP_WINDOW

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimulatorConfig(SchedFields):
    """robot : key prefix. scenario, steps, seed, eta : the episode. clock : lockstep or
    realtime; rate_hz : realtime rate (default 1/dt); cmd_timeout : lockstep wait (s).
    plant : physics (pybullet dynamics: motors, wheels, gravity, contacts; the default) or
    kinematic (the exact integrator of eq. (2), for reproducing the paper); gui : a pybullet
    window. latency : actuation latency of the physics plant in periods; encoder_noise : std
    (rad) of its joint-encoder noise; both 0 by default and seeded by ``seed``. wait_for : services whose liveliness
    tokens must be up before the episode starts. q_weight, r_weight, kappa : weights of the
    cost of eq. (20); alpha, sigma_std, sigma_is_std : the human model (DESIGN decision 4).
    trace : write the per-step arrays (commands, the state step each applied command answered,
    costs, poses) to this .npz at the end.
    step_window : W, a command is applied only if it answers one of the last W + 1 published
    states and its time is not after the newest one's (proto/README.md, Step windows).
    max_missed : an episode that misses more than this fraction of its steps has failed: the
    simulator says so and exits 3 (default 0.5, :data:`~services.simulator.loop.MAX_MISSED`).
    report_wait : longest wait (s) at the episode's end for a subscriber to the episode report
    before it goes out (0, the default: at once; ``darc up`` sets
    ``services.upconfig.REPORT_MATCH_S`` for its own session, which may join late)."""

    robot: str = "fetch"
    scenario: str = "A"
    steps: int = 500
    seed: int = 0
    eta: float = human.ETA
    dt: float = cost.DT
    clock: str = "lockstep"
    rate_hz: float = 0.0
    cmd_timeout: float = 10.0
    plant: str = "physics"
    gui: bool = False
    latency: int = 0
    encoder_noise: float = 0.0
    wait_for: tuple = ("planner", "predictor")
    trace: str = ""
    start_timeout: float = 60.0
    q_weight: float = cost.Q_WEIGHT
    r_weight: float = 1.0
    kappa: float = 1.0
    alpha: tuple = human.ALPHA
    sigma_std: tuple = human.SIGMA_STD
    sigma_is_std: bool = True
    step_window: int = STEP_WINDOW
    max_missed: float = MAX_MISSED
    report_wait: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if not (isinstance(self.max_missed, (int, float)) and 0 <= self.max_missed <= 1):
            raise ValueError(f"max_missed: expected a fraction of the steps in [0, 1] but found {self.max_missed!r}")
        if isinstance(self.step_window, bool) or not isinstance(self.step_window, int) or self.step_window < 0:
            raise ValueError(f"step_window: expected an integer >= 0 but found {self.step_window!r}")
        if isinstance(self.report_wait, bool) or not isinstance(self.report_wait, (int, float)) \
                or not 0 <= self.report_wait <= 3600:
            raise ValueError(f"report_wait: expected seconds in [0, 3600] but found {self.report_wait!r}")
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock: expected 'lockstep' or 'realtime' but found {self.clock!r}")
        if self.plant not in PLANTS + ("pybullet",):
            raise ValueError(f"plant: expected one of {list(PLANTS)} but found {self.plant!r}")
        if self.plant == "kinematic" and (self.latency or self.encoder_noise):
            raise ValueError("latency: the kinematic plant executes commands exactly; latency and encoder_noise "
                             f"need plant = 'physics' but found plant = {self.plant!r}")
        if self.rate_hz < 0:
            raise ValueError(f"rate_hz: expected >= 0 but found {self.rate_hz}")
        self.episode()  # validates scenario and steps with the world's own messages
        if not (isinstance(self.eta, (int, float)) and 0 <= self.eta < float("inf")):
            raise ValueError(f"eta: expected a finite number >= 0 but found {self.eta!r}")

    def episode(self) -> SimulationConfig:
        return SimulationConfig(scenario=self.scenario, steps=self.steps, seed=self.seed, theta_init=THETA_GIVEN,
                                dt=self.dt, eta=self.eta, alpha=tuple(self.alpha), sigma_std=tuple(self.sigma_std),
                                sigma_is_std=self.sigma_is_std, q_weight=self.q_weight, r_weight=self.r_weight,
                                kappa=self.kappa)


def wait_for_services(svc: Service, names, timeout: float) -> bool:
    """Block until the liveliness tokens of ``names`` are all up (or timeout / stop)."""
    end = time.monotonic() + timeout
    want = set(names)
    while not svc.stopping and time.monotonic() < end:
        seen = set()
        for reply in svc.session.liveliness().get(keys.alive(svc.robot, "*"), timeout=0.5):
            if reply.ok is not None:
                seen.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        if want <= seen:
            return True
        svc.wait(0.1)
    return False


def build_plant(cfg: SimulatorConfig, model: FetchModel):
    """The configured plant (services/simulator/plant.py::make_plant)."""
    if cfg.plant == "kinematic":
        return make_plant("kinematic", model, cfg.dt)
    return make_plant(cfg.plant, model, cfg.dt, gui=cfg.gui, latency=cfg.latency,
                      encoder_noise=cfg.encoder_noise, seed=cfg.seed)


def state_msg(obs: Observation, torso: float) -> dict:
    """robot_state fields of ``obs``; ``cost`` (3,) from step 1 on."""
    st = obs.state
    msg = {"step": obs.step, "t": obs.t, "base": st.base, "arm": st.theta[1:], "torso": torso, "ee": st.ee,
           "saturated": bool(st.saturated)}
    if obs.cost is not None:
        msg["cost"] = obs.cost
    return msg


def run_loop(svc: Service, loop: EpisodeLoop, publish: Callable[[Observation], None], period: float) -> None:
    """Step ``loop`` to the end (or until the service stops), publishing every observation and,
    at the end, the end state T with the cost of the last step. Realtime: state k + 1 is published
    on its tick; step k is applied when its own command arrives, if that is before the tick
    (the plant's integration, 1.6 ms for the physics plant, then takes none of the next period),
    else at the tick with whatever the tick decides."""
    next_tick = time.monotonic()
    while not loop.done and not svc.stopping:
        obs = loop.observe()
        publish(obs)
        if loop.clock == "lockstep":  # a step lost before a peer's subscription was in place is sent again
            loop.wait_answer(lambda: svc.stopping, resend=lambda: publish(obs))
        else:  # realtime: the period is integrated as soon as its own command is in, not after the tick
            early = loop.wait_answer(lambda: svc.stopping, until=next_tick + period)
            if early and not svc.stopping:
                loop.advance()
            next_tick = svc.wait_tick(next_tick, period)
            if early:
                continue
        if svc.stopping:
            return
        loop.advance()
    if loop.done:
        publish(loop.observe())


def wait_subscriber(svc: Service, put, timeout: float, slice_s: float = 0.1) -> bool:
    """Wait up to ``timeout`` s, in slices that a stop request ends, until ``put``'s publisher
    has a matching subscriber; True if it has."""
    end = time.monotonic() + timeout
    while not svc.stopping:
        left = end - time.monotonic()
        if left <= 0:
            return False
        if put.wait_matching(min(slice_s, left)):
            return True
    return False


def serve(cfg: SimulatorConfig, transport: TransportConfig) -> dict | None:
    """Run one episode over Zenoh; return the episode summary (None if stopped early)."""
    model = FetchModel()
    plant = build_plant(cfg, model)
    sim = Simulation(cfg.episode(), model, plant)
    period = 1.0 / (cfg.rate_hz or 1.0 / cfg.dt)
    loop = EpisodeLoop(sim, cfg.clock, period, cfg.cmd_timeout, window=cfg.step_window)
    with Service("simulator", cfg.robot, transport, sched=cfg.scheduling()) as svc:
        svc.install_signal_handlers()
        svc.status = loop.status
        contacts = getattr(plant, "contacts", None)
        if contacts is not None:
            svc.counters = lambda: {f"contacts_{k}": float(v) for k, v in contacts().items()}
        put_state = svc.publisher(keys.state(cfg.robot), "robot_state")
        put_human = svc.publisher(keys.human(cfg.robot), "human_pose")
        put_episode = svc.publisher(keys.episode(cfg.robot), "episode", express=False)
        svc.subscribe(keys.command(cfg.robot), "command", loop.receive, inline=True)

        def publish(obs: Observation) -> None:
            put_human({"step": obs.step, "t": obs.t, "pose": obs.human})
            put_state(state_msg(obs, model.torso))

        svc.ready()
        if cfg.wait_for and not wait_for_services(svc, cfg.wait_for, cfg.start_timeout):
            log.error("services %s not up within %.0f s", list(cfg.wait_for), cfg.start_timeout)
            return None
        # No settling pause: a service declares its token after its subscriptions, on the same
        # link, so with wait_for its subscriptions are in place here; a lockstep step lost to a
        # later peer is sent again (run_loop), and a realtime one is a missed step, counted.
        run_loop(svc, loop, publish, period)
        summary = loop.summary()
        if contacts is not None:
            summary["contacts"] = {k: float(v) for k, v in contacts().items()}
        if cfg.report_wait > 0 and not wait_subscriber(svc, put_episode, cfg.report_wait):
            log.info("no subscriber to the episode report within %.0f s; publishing it anyway", cfg.report_wait)
        for _ in range(3):  # a late subscriber may still join: repeat the final report
            put_episode(summary)
            if svc.wait(0.2):
                break
        log.info("episode: %s", summary)
        if loop.late_at:
            more = f" (first {len(loop.late_at)} of {loop.late})" if loop.late > len(loop.late_at) else ""
            log.info("missed steps%s (state -> command ms, or never): %s", more, loop.describe_late())
    if hasattr(plant, "close"):
        plant.close()
    result = sim.result()
    if cfg.trace:
        np.savez(cfg.trace, u_applied=result.u, u_commanded=loop.commanded[: sim.t], answered=loop.answered[: sim.t],
                 cost=result.cost,
                 ee=result.ee, theta=result.theta, r=result.r)
    summary["_result"] = result
    return summary


def add_args(p: argparse.ArgumentParser) -> None:
    """The simulator's flags (config fields default to SUPPRESS: only typed flags override the file)."""
    add_service_args(p, "simulator")
    p.add_argument("--robot", help="robot key prefix (default fetch)")
    p.add_argument("--scenario", choices=SCENARIOS, help="trajectory (default A)")
    p.add_argument("--steps", type=int, help="control steps T (default 500)")
    p.add_argument("--seed", type=int, help="the human's seed (default 0)")
    p.add_argument("--eta", type=float, help="disturbance strength (default 0.3)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="lockstep (default) or realtime")
    p.add_argument("--rate", dest="rate_hz", type=float, help="realtime rate in Hz (default 1/dt)")
    p.add_argument("--plant", choices=PLANTS + ("pybullet",),
                   help="physics (pybullet dynamics, default) or kinematic (exact eq. (2)); pybullet = physics")
    p.add_argument("--latency", type=int, help="physics plant: actuation latency in periods (default 0)")
    p.add_argument("--encoder-noise", dest="encoder_noise", type=float,
                   help="physics plant: joint-encoder noise std in rad (default 0), seeded by --seed")
    p.add_argument("--gui", action="store_true", help="pybullet window")
    p.add_argument("--wait-for", dest="wait_for", type=lambda s: tuple(x for x in s.split(",") if x),
                   help="comma-separated services whose liveliness tokens must be up before step 0")
    p.add_argument("--q", dest="q_weight", type=float, help="Q = q I6 in the cost of eq. (20) (default 1500)")
    p.add_argument("--trace", help="write per-step arrays to this .npz")
    p.add_argument("--max-missed", dest="max_missed", type=float,
                   help=f"fail (exit 3) when more than this fraction of the steps is missed (default {MAX_MISSED:g})")
    add_sched_args(p)
    add_transport_args(p)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> int:
    setup_logging("simulator", args.verbose)
    cfg = config_from_args(SimulatorConfig, args, "simulator", parser)
    summary = serve(cfg, transport_from_args(args, "simulator"))
    if summary is None:
        return 1
    summary.pop("_result", None)
    log.info("done: %s", summary)
    failed = missed_failure(summary, cfg.max_missed)
    if failed:
        log.error("%s", failed)
        return 3
    return 0


def main(argv=None) -> int:
    p = service_parser("darc simulator", __doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv), p)

