"""Simulator service: closes the loop. Owns the scenario, the human model and the plant.

Reads ``darc/<robot>/cmd`` (command). Writes ``darc/<robot>/human`` (human_pose),
``darc/<robot>/state`` (robot_state) every step and ``darc/<robot>/episode`` at the end.

Clocks:
- ``lockstep``: publish step k, wait for the command answering step k (up to ``cmd_timeout``;
  then zero velocity, counted missed), apply it. Deterministic: for experiments.
- ``realtime``: a wall clock at ``rate_hz``; each tick applies the newest command if it is
  fresh (received within 2 periods), otherwise zero velocity (deadman), and counts a missed
  step when the command answering the previous state has not arrived.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import asdict, dataclass

import numpy as np

from proto import keys
from services.runtime.config import from_file_and_args
from services.domain.robot import FetchModel
from services.runtime.service import Service
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args
from services.domain import cost, human
from services.domain.scenario import THETA_GIVEN
from services.simulator.episode import Simulation, SimulationConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimulatorConfig:
    """robot : key prefix. scenario, steps, seed, eta : the episode. clock : lockstep or
    realtime; rate_hz : realtime rate (default 1/dt); cmd_timeout : lockstep wait (s).
    plant : kinematic or pybullet (gui for a window). wait_for : services whose liveliness
    tokens must be up before the episode starts. q_weight, r_weight, kappa : weights of the
    cost of eq. (20); alpha, sigma_std, sigma_is_std : the human model (DESIGN decision 4).
    trace : write the per-step arrays (commands, costs, poses) to this .npz at the end.
    rerun : record the episode to this .rrd; rerun_spawn : stream it to a spawned viewer."""

    robot: str = "fetch"
    scenario: str = "A"
    steps: int = 500
    seed: int = 0
    eta: float = human.ETA
    dt: float = cost.DT
    clock: str = "lockstep"
    rate_hz: float = 0.0
    cmd_timeout: float = 10.0
    plant: str = "pybullet"
    gui: bool = False
    wait_for: tuple = ("planner", "predictor")
    trace: str = ""
    rerun: str = ""
    rerun_spawn: bool = False
    start_timeout: float = 60.0
    q_weight: float = cost.Q_WEIGHT
    r_weight: float = 1.0
    kappa: float = 1.0
    alpha: tuple = human.ALPHA
    sigma_std: tuple = human.SIGMA_STD
    sigma_is_std: bool = True

    def __post_init__(self):
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock: expected 'lockstep' or 'realtime' but found {self.clock!r}")
        if self.plant not in ("kinematic", "pybullet"):
            raise ValueError(f"plant: expected 'kinematic' or 'pybullet' but found {self.plant!r}")
        if self.rate_hz < 0:
            raise ValueError(f"rate_hz: expected >= 0 but found {self.rate_hz}")

    def episode(self) -> SimulationConfig:
        return SimulationConfig(scenario=self.scenario, steps=self.steps, seed=self.seed, theta_init=THETA_GIVEN,
                                dt=self.dt, eta=self.eta, alpha=tuple(self.alpha), sigma_std=tuple(self.sigma_std),
                                sigma_is_std=self.sigma_is_std, q_weight=self.q_weight, r_weight=self.r_weight,
                                kappa=self.kappa)


class CommandBox:
    """Newest command, with a wait for the one answering a given step."""

    def __init__(self):
        self._cv = threading.Condition()
        self.latest: dict | None = None
        self.recv_time = 0.0
        self.by_step: dict[int, float] = {}

    def put(self, msg: dict) -> None:
        now = time.monotonic()
        with self._cv:
            if self.latest is None or msg["step"] >= self.latest["step"]:
                self.latest, self.recv_time = msg, now
            self.by_step.setdefault(msg["step"], now)
            self._cv.notify_all()

    def wait_for(self, step: int, timeout: float, stopping) -> dict | None:
        end = time.monotonic() + timeout
        with self._cv:
            while not (self.latest is not None and self.latest["step"] == step):
                left = end - time.monotonic()
                if left <= 0 or stopping():
                    return None
                self._cv.wait(min(left, 0.1))
            return self.latest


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


def make_plant(cfg: SimulatorConfig, model: FetchModel):
    if cfg.plant == "pybullet":
        from services.simulator.pybullet_plant import PybulletPlant

        return PybulletPlant(model, dt=cfg.dt, gui=cfg.gui)
    from services.simulator.plant import KinematicPlant

    return KinematicPlant(model, dt=cfg.dt)


def state_msg(step: int, t: float, st, torso: float) -> dict:
    return {"step": step, "t": t, "base": st.base, "arm": st.theta[1:], "torso": torso, "ee": st.ee,
            "saturated": bool(st.saturated)}


def serve(cfg: SimulatorConfig, transport: TransportConfig) -> dict | None:
    """Run one episode over Zenoh; return the episode summary (None if stopped early)."""
    model = FetchModel()
    plant = make_plant(cfg, model)
    sim = Simulation(cfg.episode(), model, plant)
    box = CommandBox()
    viz = None
    forecasts: dict[int, np.ndarray] = {}
    if cfg.rerun or cfg.rerun_spawn:
        from services.viz.rerun_log import RerunLogger

        viz = RerunLogger(model, path=cfg.rerun or None, spawn=cfg.rerun_spawn)
    with Service("simulator", cfg.robot, transport) as svc:
        svc.install_signal_handlers()
        put_state = svc.publisher(keys.state(cfg.robot), "robot_state")
        put_human = svc.publisher(keys.human(cfg.robot), "human_pose")
        put_episode = svc.publisher(keys.episode(cfg.robot), "episode", express=False)
        svc.subscribe(keys.command(cfg.robot), "command", box.put, inline=True)
        if viz is not None:
            svc.subscribe(keys.forecast(cfg.robot), "forecast",
                          lambda m: forecasts.__setitem__(m["step"], m["poses"]), inline=True)
        svc.ready()
        if cfg.wait_for and not wait_for_services(svc, cfg.wait_for, cfg.start_timeout):
            log.error("services %s not up within %.0f s", list(cfg.wait_for), cfg.start_timeout)
            return None
        svc.wait(0.5)  # let the peers' subscriptions reach us
        published: dict[int, float] = {}
        late = 0
        degraded = 0
        method = None
        commanded = np.full((cfg.steps, 9), np.nan)
        period = 1.0 / (cfg.rate_hz or 1.0 / cfg.dt)
        next_tick = time.monotonic()
        while not sim.done and not svc.stopping:
            k = sim.t
            st, r = sim.observe()
            t = k * cfg.dt
            put_human({"step": k, "t": t, "pose": r})
            published[k] = time.monotonic()
            put_state(state_msg(k, t, st, model.torso))
            if cfg.clock == "lockstep":
                cmd = box.wait_for(k, cfg.cmd_timeout, lambda: svc.stopping)
                if cmd is None and not svc.stopping:
                    log.warning("no command for step %d within %.1f s: zero velocity", k, cfg.cmd_timeout)
            else:
                next_tick = svc.wait_tick(next_tick, period)
                with box._cv:
                    cmd, recv = box.latest, box.recv_time
                if cmd is not None and time.monotonic() - recv > 2 * period:
                    cmd = None  # deadman: nothing fresh within 2 periods
                late += int(k not in box.by_step)  # the answer to state k missed its period
            if svc.stopping:
                break
            if cmd is not None:
                method = cmd["method"]
                degraded += int(bool(cmd.get("degraded", False)))
                commanded[k] = cmd["u"]
                sim.apply(cmd["u"], cmd["theta_bar"])
            else:
                sim.apply(None, None)
            if viz is not None:
                tr, ctl, pose = sim.terms[k]
                viz.log_step(k, st.theta, st.base, r, st.ee,
                             cost_terms={"tracking": tr, "control": ctl, "pose": pose, "total": tr + ctl + pose},
                             forecast=forecasts.pop(k, None),
                             candidates=cmd.get("candidates") if cmd else None,
                             J_candidates=cmd.get("J_candidates") if cmd else None,
                             chosen=cmd["theta_bar"] if cmd else None, J_best=cmd["J_star"] if cmd else None)
        lat = np.array([box.by_step[k] - published[k] for k in published if k in box.by_step]) * 1e3
        summary = {"scenario": cfg.scenario, "seed": cfg.seed, "steps": sim.t, "total_cost": sim.total_cost(),
                   "tracking_error": sim.tracking_error(), "saturated_steps": sim.saturated,
                   "missed": late if cfg.clock == "realtime" else sim.missed,
                   "degraded_steps": degraded, "done": sim.done}
        if method:
            summary["method"] = method
        if len(lat):
            summary["latency_p50_ms"] = float(np.median(lat))
            summary["latency_p99_ms"] = float(np.percentile(lat, 99))
        for _ in range(3):  # the launcher may be a late subscriber: repeat the final report
            put_episode(summary)
            if svc.wait(0.2):
                break
        log.info("episode: %s", summary)
        if hasattr(plant, "close"):
            plant.close()
        if viz is not None:
            viz.close()
        sim_result = sim.result()
        if cfg.trace:
            np.savez(cfg.trace, u_applied=sim_result.u, u_commanded=commanded[: sim.t], cost=sim_result.cost,
                     ee=sim_result.ee, theta=sim_result.theta, r=sim_result.r)
        summary["_result"] = sim_result
        return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="darc simulator", description=__doc__.splitlines()[0])
    p.add_argument("--config", help="TOML file with a [simulator] table")
    p.add_argument("--robot")
    p.add_argument("--scenario", choices=("A", "B"))
    p.add_argument("--steps", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--eta", type=float)
    p.add_argument("--clock", choices=("lockstep", "realtime"))
    p.add_argument("--rate", dest="rate_hz", type=float)
    p.add_argument("--plant", choices=("kinematic", "pybullet"))
    p.add_argument("--gui", action="store_true", default=None)
    p.add_argument("--wait-for", dest="wait_for", type=lambda s: tuple(x for x in s.split(",") if x))
    p.add_argument("--q", dest="q_weight", type=float)
    p.add_argument("--trace", help="write per-step arrays to this .npz")
    p.add_argument("--rerun", help="record the episode to this .rrd file")
    p.add_argument("--rerun-spawn", dest="rerun_spawn", action="store_true", default=None, help="stream to a Rerun viewer")
    p.add_argument("-v", "--verbose", action="store_true")
    add_transport_args(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s simulator %(levelname)s %(message)s")
    over = {k: getattr(args, k) for k in ("robot", "scenario", "steps", "seed", "eta", "clock", "rate_hz", "plant",
                                          "gui", "wait_for", "q_weight", "trace", "rerun", "rerun_spawn")}
    cfg = from_file_and_args(SimulatorConfig, args.config, "simulator", over)
    summary = serve(cfg, transport_from_args(args, "simulator"))
    if summary is None:
        return 1
    summary.pop("_result", None)
    log.info("done: %s", summary)
    return 0
