"""One closed-loop co-transportation episode: the simulation core (human per eq. (1) + plant,
cost of eq. (20)) and the in-process loop that closes it with the planner. The simulator
service drives the same :class:`Simulation` over Zenoh.

Cost per eq. (20): ``C_total = sum_{t=1}^{T} e(t)' Q e(t) + u(t)' R u(t) + kappa |theta_bar*(t) - theta(t)|^2``
with ``u`` the command the plant applied (after its saturation) and ``theta`` the configuration
the plan started from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from services.common.errors import DarcValueError, check_array
from services.common.robot import NPOSE, NTHETA, NU, FetchModel, wrap_angle
from services.planner.core import Planner, PlannerConfig
from services.planner.riccati import pose_error
from services.simulator.plant import KinematicPlant, Plant, RobotState
from services.simulator.scenario import HumanModel, expected_path

#: The paper's Table 1 'Given' configuration, used as the initial pose.
THETA_GIVEN = (0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1)


@dataclass(frozen=True)
class EpisodeConfig:
    """scenario : 'A' or 'B'. steps : control steps T. seed : human and candidate seed.
    planner : the planner's settings (method, H, Q, eta, ...); the human model and the cost
    of eq. (20) use the same alpha, Sigma, Q, R, kappa. theta_init : initial (8,).
    predictor : where the reference comes from: 'nominal' (the known path, the paper's N
    experiments), 'lstm' (P experiments), 'constant_velocity' or 'hold'."""

    scenario: str = "A"
    steps: int = 500
    seed: int = 0
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    theta_init: tuple = THETA_GIVEN
    predictor: str = "nominal"

    def __post_init__(self):
        if not isinstance(self.steps, int) or self.steps < 1:
            raise DarcValueError(f"steps: expected an integer >= 1 but found {self.steps!r}")


class EpisodeResult(NamedTuple):
    """total_cost : C_total (20). tracking_error : mean |p_ee - p_human| (m) over t = 1..T.
    u : (T, 9) applied commands; e : (T, 6) errors after each step; cost : (T,) per-step terms
    of (20); r : (T+1, 6) realised human path; ee : (T+1, 6) end-effector path;
    theta : (T+1, 8); J_best : (T,) chosen J*; saturated : steps whose command was clipped;
    exceeded : steps whose planned command exceeded the limits; timings : (T,) plan seconds;
    missed : steps run without a fresh command."""

    total_cost: float
    tracking_error: float
    u: np.ndarray
    e: np.ndarray
    cost: np.ndarray
    r: np.ndarray
    ee: np.ndarray
    theta: np.ndarray
    J_best: np.ndarray
    saturated: int
    exceeded: int
    timings: np.ndarray
    missed: int = 0

    def summary(self) -> dict:
        return {
            "total_cost": self.total_cost,
            "tracking_error_m": self.tracking_error,
            "steps": int(len(self.u)),
            "saturated_steps": self.saturated,
            "exceeded_steps": self.exceeded,
            "missed_steps": self.missed,
            "plan_p50_ms": float(np.median(self.timings) * 1e3) if len(self.timings) else float("nan"),
            "plan_p99_ms": float(np.percentile(self.timings, 99) * 1e3) if len(self.timings) else float("nan"),
        }


def reference_window(nominal: np.ndarray, observed: np.ndarray, t: int, H: int) -> np.ndarray:
    """Planner window ``[r(t), r(t) + r~(t+k) - r~(t)]`` for k = 0..H (held past the end).

    nominal : (T+1, 6) r~; observed : (6,) realised r(t) -> (H+1, 6).
    """
    idx = np.minimum(np.arange(t, t + H + 1), len(nominal) - 1)
    win = nominal[idx] - nominal[t] + observed
    win[:, 3:] = wrap_angle(win[:, 3:])
    return win


def scenario_human(scenario: str, steps: int, pc: PlannerConfig, start_ee: np.ndarray) -> HumanModel:
    """The human model of an episode: designed path from ``start_ee``, alpha and Sigma of ``pc``."""
    dist = pc.disturbance()
    return HumanModel(expected_path(scenario, start_ee, steps + 1, pc.dt), dist.alpha, dist.Sigma)


def initial_ee(model: FetchModel, theta_init=THETA_GIVEN) -> np.ndarray:
    """End-effector pose (inertial) of the initial configuration with the base at the origin."""
    return model.fk(np.asarray(theta_init, dtype=float))


class Simulation:
    """Scenario, realised human path, plant and the running cost of one episode.

    ``observe()`` gives step t's robot state and human pose; ``apply(u, theta_bar)`` applies the
    command for step t (``u`` None: no fresh command, zero velocity) and accounts eq. (20).
    """

    def __init__(self, cfg: EpisodeConfig, model: FetchModel, plant: Plant | None = None):
        self.cfg = cfg
        self.model = model
        pc = cfg.planner
        self.plant = plant or KinematicPlant(model, dt=pc.dt)
        theta_init = check_array("theta_init", cfg.theta_init, (NTHETA,))
        self.human = scenario_human(cfg.scenario, cfg.steps, pc, initial_ee(model, theta_init))
        self.r = self.human.realise(np.random.default_rng([cfg.seed, 1]))
        self.nominal = self.human.nominal
        w = pc.weights()
        self.Q, self.R, self.kappa = w.Q, w.R, pc.kappa
        T = cfg.steps
        self.U = np.zeros((T, NU))
        self.E = np.zeros((T, NPOSE))
        self.C = np.zeros(T)
        self.terms = np.zeros((T, 3))  # tracking, control, pose terms of eq. (20)
        self.EE = np.zeros((T + 1, NPOSE))
        self.TH = np.zeros((T + 1, NTHETA))
        self.t = 0
        self.saturated = 0
        self.missed = 0
        self.state = self.plant.reset(np.array([0.0, 0.0, theta_init[0]]), theta_init[1:])
        self.EE[0], self.TH[0] = self.state.ee, self.state.theta

    @property
    def done(self) -> bool:
        return self.t >= self.cfg.steps

    def observe(self) -> tuple[RobotState, np.ndarray]:
        """(robot state at step t, realised human pose r(t)); t runs 0..T."""
        return self.state, self.r[self.t]

    def apply(self, u: np.ndarray | None, theta_bar: np.ndarray | None) -> tuple[RobotState, np.ndarray]:
        if self.done:
            raise RuntimeError(f"episode over: {self.cfg.steps} steps already run")
        t = self.t
        theta = self.state.theta
        if u is None:
            u = np.zeros(NU)
            theta_bar = theta
            self.missed += 1
        u = check_array("u", u, (NU,))
        theta_bar = check_array("theta_bar", theta_bar, (NTHETA,))
        self.state = self.plant.apply(u)
        applied = np.clip(u, -self.model.limits.u_max, self.model.limits.u_max)
        e = pose_error(self.state.ee, self.r[t + 1])
        dth = theta_bar - theta
        dth[self.model.limits.continuous] = wrap_angle(dth[self.model.limits.continuous])
        self.terms[t] = (e @ self.Q @ e, applied @ self.R @ applied, self.kappa * dth @ dth)
        self.C[t] = self.terms[t].sum()
        self.U[t], self.E[t], self.EE[t + 1], self.TH[t + 1] = applied, e, self.state.ee, self.state.theta
        self.saturated += int(self.state.saturated)
        self.t += 1
        return self.observe()

    def total_cost(self) -> float:
        return float(self.C[: self.t].sum())

    def tracking_error(self) -> float:
        n = self.t
        if n == 0:
            return 0.0
        return float(np.mean(np.linalg.norm(self.EE[1 : n + 1, :3] - self.r[1 : n + 1, :3], axis=1)))

    def result(self, J_best=None, exceeded: int = 0, timings=None) -> EpisodeResult:
        n = self.t
        return EpisodeResult(
            self.total_cost(), self.tracking_error(), self.U[:n], self.E[:n], self.C[:n], self.r[: n + 1],
            self.EE[: n + 1], self.TH[: n + 1], np.asarray(J_best if J_best is not None else np.zeros(n)),
            self.saturated, exceeded, np.asarray(timings if timings is not None else np.zeros(0)), self.missed,
        )


def run_episode(cfg: EpisodeConfig, model: FetchModel | None = None, plant: Plant | None = None,
                planner: Planner | None = None) -> EpisodeResult:
    """Run one seeded episode in process and return its costs and traces."""
    model = model or FetchModel()
    pc = cfg.planner
    planner = planner or Planner(pc, model=model, seed=cfg.seed)
    planner.reset(seed=cfg.seed)
    sim = Simulation(cfg, model, plant)
    st, r_t = sim.observe()
    T = cfg.steps
    from services.predictor.forecast import make_predictor

    predictor = make_predictor(cfg.predictor, nominal=sim.nominal, **({"horizon": pc.H} if cfg.predictor == "nominal" else {}))
    Jb = np.empty(T)
    tim = np.empty(T)
    exceeded = 0
    for t in range(T):
        fc = predictor.forecast(sim.r[max(0, t - 31): t + 1], t)
        idx = np.minimum(np.arange(pc.H), len(fc.poses) - 1)
        win = np.vstack([r_t[None], fc.poses[idx]])
        res = planner.plan(st.theta, st.base[:2], win)
        Jb[t] = res.J_star[res.index]
        tim[t] = res.timings["total"]
        exceeded += int(res.exceeds_limits)
        st, r_t = sim.apply(res.u, res.theta_bar)
    return sim.result(Jb, exceeded, tim)
