"""The closed loop in one process (``darc run``, the experiments): the simulator's world, the
planner's Algorithm 1, a predictor backend and a sampler generator, wired without Zenoh.

This module sits above the service packages (it composes them); no service imports it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.domain.errors import DarcValueError
from services.domain.robot import FetchModel
from services.domain.scenario import THETA_GIVEN
from services.planner.control import window_from_poses
from services.planner.core import Planner, PlannerConfig
from services.predictor.forecast import make_predictor
from services.sampler.generators import make_generator
from services.simulator.episode import EpisodeResult, Simulation, SimulationConfig
from services.simulator.plant import Plant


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
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < 1:
            raise DarcValueError(f"steps: expected an integer >= 1 but found {self.steps!r}")

    def simulation(self) -> SimulationConfig:
        """The world's side of this episode: same scenario, seed, dt, human model and weights."""
        pc = self.planner
        return SimulationConfig(scenario=self.scenario, steps=self.steps, seed=self.seed, theta_init=self.theta_init,
                                dt=pc.dt, eta=pc.eta, alpha=pc.alpha, sigma_std=pc.sigma_std,
                                sigma_is_std=pc.sigma_is_std, q_weight=pc.q_weight, r_weight=pc.r_weight,
                                kappa=pc.kappa)


def make_planner(pc: PlannerConfig, model: FetchModel | None = None, seed: int = 0) -> Planner:
    """A Planner with its candidate generator (``pc.generator``) built in this process."""
    model = model or FetchModel()
    return Planner(pc, model=model, generator=make_generator(pc.generator, model), seed=seed)


def run_episode(cfg: EpisodeConfig, model: FetchModel | None = None, plant: Plant | None = None,
                planner: Planner | None = None, predictor=None) -> EpisodeResult:
    """Run one seeded episode in process and return its costs and traces. ``predictor``: an
    object with ``forecast(history, t)`` to use instead of ``cfg.predictor``'s backend (the
    experiments share one LSTM forecast memo between the episodes of one human path)."""
    model = model or FetchModel()
    pc = cfg.planner
    planner = planner or make_planner(pc, model, cfg.seed)
    planner.reset(seed=cfg.seed)
    sim = Simulation(cfg.simulation(), model, plant)
    st, r_t = sim.observe()
    T = cfg.steps
    if predictor is None:
        predictor = make_predictor(cfg.predictor, nominal=sim.nominal,
                                   **({"horizon": pc.H} if cfg.predictor == "nominal" else {}))
    Jb = np.empty(T)
    tim = np.empty(T)
    exceeded = 0
    for t in range(T):
        fc = predictor.forecast(sim.r[max(0, t - 31): t + 1], t)
        res = planner.plan(st.theta, st.base[:2], window_from_poses(r_t, fc.poses, pc.H))
        Jb[t] = res.J_star[res.index]
        tim[t] = res.timings["total"]
        exceeded += int(res.exceeds_limits)
        st, r_t = sim.apply(res.u, res.theta_bar)
    return sim.result(Jb, exceeded, tim)


def episode_summary(cfg: EpisodeConfig, res: EpisodeResult, wall_s: float) -> dict:
    """``darc run --json``: the summary ``darc up --json`` prints too (services/domain/summary.py)."""
    from services.domain.summary import cell_name, episode_summary as summary

    pc, s = cfg.planner, res.summary()
    return summary(runner="run", scenario=cfg.scenario, cell=cell_name(cfg.scenario, cfg.predictor),
                   predictor=cfg.predictor, plant="kinematic", clock="lockstep", method=pc.method, variant=pc.variant,
                   seed=cfg.seed, eta=pc.eta, H=pc.H, q_weight=pc.q_weight, steps=s["steps"], total_cost=s["total_cost"],
                   tracking_error_m=s["tracking_error_m"], saturated_steps=s["saturated_steps"],
                   exceeded_steps=s["exceeded_steps"], missed_steps=s["missed_steps"], degraded_steps=0,
                   late_candidate_steps=0, missed_at=[],
                   plan_p50_ms=s["plan_p50_ms"], plan_p99_ms=s["plan_p99_ms"], latency_p50_ms=None, latency_p99_ms=None,
                   planner_timings_ms={"total": {"p50": round(s["plan_p50_ms"], 3), "p99": round(s["plan_p99_ms"], 3)}},
                   contacts=None, exit_codes={}, wall_s=wall_s)
