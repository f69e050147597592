"""One closed-loop co-transportation episode, in process: human (eq. (1)) + planner
(Algorithm 1) + plant. The services issue runs the same loop over Zenoh.

Cost per eq. (20): ``C_total = sum_{t=1}^{T} e(t)' Q e(t) + u(t)' R u(t) + kappa |theta_bar*(t) - theta(t)|^2``
with ``u`` the command the plant applied (after its saturation) and ``theta`` the configuration
the plan started from.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import numpy as np

from services.common.errors import DarcValueError
from services.common.robot import NPOSE, NTHETA, NU, FetchModel, wrap_angle
from services.planner.core import Planner, PlannerConfig
from services.planner.riccati import pose_error
from services.simulator.plant import KinematicPlant, Plant
from services.simulator.scenario import HumanModel, expected_path

#: The paper's Table 1 'Given' configuration, used as the initial pose.
THETA_GIVEN = (0.0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1)


@dataclass(frozen=True)
class EpisodeConfig:
    """scenario : 'A' or 'B'. steps : control steps T. seed : human and candidate seed.
    planner : the planner's settings (method, H, Q, eta, ...). theta_init : initial (8,)."""

    scenario: str = "A"
    steps: int = 500
    seed: int = 0
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    theta_init: tuple = THETA_GIVEN

    def __post_init__(self):
        if not isinstance(self.steps, int) or self.steps < 1:
            raise DarcValueError(f"steps: expected an integer >= 1 but found {self.steps!r}")


class EpisodeResult(NamedTuple):
    """total_cost : C_total (20). tracking_error : mean |p_ee - p_human| (m) over t = 1..T.
    u : (T, 9) applied commands; e : (T, 6) errors after each step; cost : (T,) per-step terms
    of (20); r : (T+1, 6) realised human path; ee : (T+1, 6) end-effector path;
    theta : (T+1, 8); J_best : (T,) chosen J*; saturated : steps whose command was clipped;
    exceeded : steps whose planned command exceeded the limits; timings : (T,) plan seconds."""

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

    def summary(self) -> dict:
        return {
            "total_cost": self.total_cost,
            "tracking_error_m": self.tracking_error,
            "steps": int(len(self.u)),
            "saturated_steps": self.saturated,
            "exceeded_steps": self.exceeded,
            "plan_p50_ms": float(np.median(self.timings) * 1e3),
            "plan_p99_ms": float(np.percentile(self.timings, 99) * 1e3),
        }


def reference_window(nominal: np.ndarray, observed: np.ndarray, t: int, H: int) -> np.ndarray:
    """Planner window ``[r(t), r(t) + r~(t+k) - r~(t)]`` for k = 0..H (held past the end).

    nominal : (T+1, 6) r~; observed : (6,) realised r(t) -> (H+1, 6).
    """
    idx = np.minimum(np.arange(t, t + H + 1), len(nominal) - 1)
    win = nominal[idx] - nominal[t] + observed
    win[:, 3:] = wrap_angle(win[:, 3:])
    return win


def run_episode(cfg: EpisodeConfig, model: FetchModel | None = None, plant: Plant | None = None,
                planner: Planner | None = None) -> EpisodeResult:
    """Run one seeded episode in process and return its costs and traces."""
    model = model or FetchModel()
    pc = cfg.planner
    planner = planner or Planner(pc, model=model, seed=cfg.seed)
    planner.reset(seed=cfg.seed)
    plant = plant or KinematicPlant(model, dt=pc.dt)
    theta_init = np.asarray(cfg.theta_init, dtype=float)
    st = plant.reset(np.array([0.0, 0.0, theta_init[0]]), theta_init[1:])
    dist = pc.disturbance()
    human = HumanModel(expected_path(cfg.scenario, st.ee, cfg.steps + 1, pc.dt), dist.alpha, dist.Sigma)
    rng = np.random.default_rng([cfg.seed, 1])
    r = human.realise(rng)
    nominal = human.nominal
    T = cfg.steps
    Q, R, kappa = pc.weights().Q, pc.weights().R, pc.kappa
    U = np.empty((T, NU))
    E = np.empty((T, NPOSE))
    C = np.empty(T)
    EE = np.empty((T + 1, NPOSE))
    TH = np.empty((T + 1, NTHETA))
    Jb = np.empty(T)
    tim = np.empty(T)
    EE[0], TH[0] = st.ee, st.theta
    saturated = exceeded = 0
    for t in range(T):
        theta = st.theta
        win = reference_window(nominal, r[t], t, pc.H)
        res = planner.plan(theta, st.base[:2], win)
        st = plant.apply(res.u)
        # what the plant applied (after its limits)
        applied = np.clip(res.u, -model.limits.u_max, model.limits.u_max)
        e = pose_error(st.ee, r[t + 1])
        dth = res.theta_bar - theta
        dth[model.limits.continuous] = wrap_angle(dth[model.limits.continuous])
        C[t] = e @ Q @ e + applied @ R @ applied + kappa * dth @ dth
        U[t], E[t], EE[t + 1], TH[t + 1] = applied, e, st.ee, st.theta
        Jb[t] = res.J_star[res.index]
        tim[t] = res.timings["total"]
        saturated += int(st.saturated)
        exceeded += int(res.exceeds_limits)
    track = float(np.mean(np.linalg.norm(EE[1:, :3] - r[1:, :3], axis=1)))
    return EpisodeResult(float(C.sum()), track, U, E, C, r, EE, TH, Jb, saturated, exceeded, tim)


def config_dict(cfg: EpisodeConfig) -> dict:
    return asdict(cfg)
