"""The simulated world of one co-transportation episode: the human per eq. (1), the plant and
the cost of eq. (20). The simulator service drives :class:`Simulation` over Zenoh;
``services.inprocess`` closes the same loop with the planner in one process.

Cost per eq. (20): ``C_total = sum_{t=1}^{T} e(t)' Q e(t) + u(t)' R u(t) + kappa |theta_bar*(t) - theta(t)|^2``
with ``u`` the command the plant applied (after its saturation) and ``theta`` the configuration
the plan started from.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from services.domain import cost, human
from services.domain.cost import CostWeights, pose_error, stage_cost
from services.domain.errors import DarcValueError, check_array
from services.domain.human import Disturbance
from services.domain.robot import NPOSE, NTHETA, NU, FetchModel
from services.domain.scenario import SCENARIOS, THETA_GIVEN, initial_ee, scenario_human
from services.simulator.plant import KinematicPlant, Plant, RobotState

@dataclass(frozen=True)
class SimulationConfig:
    """One episode of the simulated world: the scenario, the human model of eq. (1) and the
    weights of the cost of eq. (20).

    scenario : 'A' or 'B'. steps : control steps T. seed : the human's seed. theta_init :
    initial (8,). dt : control period (s). eta, alpha, sigma_std, sigma_is_std : the human
    disturbance (DESIGN decision 4). q_weight, r_weight, kappa : Q = q I6, R = r I9 and kappa
    of eq. (20)."""

    scenario: str = "A"
    steps: int = 500
    seed: int = 0
    theta_init: tuple = THETA_GIVEN
    dt: float = cost.DT
    eta: float = human.ETA
    alpha: tuple = human.ALPHA
    sigma_std: tuple = human.SIGMA_STD
    sigma_is_std: bool = True
    q_weight: float = cost.Q_WEIGHT
    r_weight: float = 1.0
    kappa: float = 1.0

    def __post_init__(self):
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise DarcValueError(f"steps: expected an integer >= 1 but found {self.steps!r}")
        if self.scenario not in SCENARIOS:
            raise DarcValueError(f"scenario: expected one of {list(SCENARIOS)} but found {self.scenario!r}")

    def disturbance(self) -> Disturbance:
        return human.disturbance(self.eta, self.alpha, self.sigma_std, self.sigma_is_std)

    def weights(self) -> CostWeights:
        return CostWeights(Q=self.q_weight * np.eye(NPOSE), R=self.r_weight * np.eye(NU), kappa=self.kappa)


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


class Simulation:
    """Scenario, realised human path, plant and the running cost of one episode.

    ``observe()`` gives step t's robot state and human pose; ``apply(u, theta_bar)`` applies the
    command for step t (``u`` None: no fresh command, zero velocity) and accounts eq. (20).
    """

    def __init__(self, cfg: SimulationConfig, model: FetchModel, plant: Plant | None = None):
        self.cfg = cfg
        self.model = model
        self.plant = plant or KinematicPlant(model, dt=cfg.dt)
        theta_init = check_array("theta_init", cfg.theta_init, (NTHETA,))
        self.human = scenario_human(cfg.scenario, cfg.steps, cfg.disturbance(), cfg.dt, initial_ee(model, theta_init))
        self.r = self.human.realise(np.random.default_rng([cfg.seed, 1]))
        self.nominal = self.human.nominal
        self.weights = cfg.weights()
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
        pose_error(self.state.ee, self.r[0])  # loads its compiled kernel now, not on the first step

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
        applied = self.model.saturate(u)
        e = pose_error(self.state.ee, self.r[t + 1])
        dth = self.model.wrapped_delta(theta_bar, theta)
        self.terms[t] = stage_cost(e, applied, dth, self.weights)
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
