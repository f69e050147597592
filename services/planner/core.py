"""Algorithm 1 of the DARC paper: disturbance-aware MPC tracking with pose optimisation.

One call of :meth:`Planner.plan` does, for the current configuration ``theta0`` and base pose:

1. candidate set Theta (from a :class:`~services.domain.candidates.CandidateGenerator`, or
   ``{theta0}`` without pose optimisation);
2. for every candidate: ``J(theta_bar)``, ``B(theta_bar)``, the Riccati recursion of Theorem 1
   and ``J*(theta_bar)`` (one batched/compiled call for the whole set);
3. ``theta_bar* = argmin J*``, pose control ``u_bar = (theta_bar* - theta0) / tau`` and the
   combined command ``u = u*(0) + [0, u_bar]`` (DESIGN decision 9: never saturated here; the
   result says whether it exceeds the robot's limits).

The six methods of the paper's Table 3 are configurations of the same code (:data:`METHODS`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from services.domain import cost, human
from services.domain.candidates import CandidateGenerator
from services.domain.cost import CostWeights
from services.domain.errors import DarcValueError, check_array
from services.domain.human import Disturbance
from services.domain.robot import NPOSE, NTHETA, NU, FetchModel, wrap_angle
from services.planner import riccati
from services.planner.fast import FusedEvaluator


@dataclass(frozen=True)
class Method:
    """One of the paper's compared methods.

    pose_optimisation : evaluate a candidate set (PO) or only theta0 (NPO).
    n_candidates : |Theta|.
    period : pose optimisation every ``period`` steps (pPO-HU: 5); other steps are NPO.
    human_uncertainty : use alpha, Sigma inside the planner (HU) or zero them (NHU).
    """

    name: str
    pose_optimisation: bool = True
    n_candidates: int = 20
    period: int = 1
    human_uncertainty: bool = True


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("PO-HU", True, 20, 1, True),
        Method("PO-HU-1", True, 1, 1, True),
        Method("pPO-HU", True, 20, 5, True),
        Method("NPO-HU", False, 1, 1, True),
        Method("PO-NHU", True, 20, 1, False),
        Method("NPO-NHU", False, 1, 1, False),
    )
}
"""Table 3's methods; ``PO-HU-1`` is PO-HU with |Theta| = 1."""


def default_drift(backend: str) -> str:
    """DESIGN decision 6, by measurement (darc experiment predictor): forecast-as-mean for the
    LSTM, the paper's alpha-on-top for the nominal path."""
    return "mean" if backend == "lstm" else "add"


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise DarcValueError(f"method: expected one of {sorted(METHODS)} but found {name!r}") from None


@dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (paper Section 5.2 defaults for the N experiments).

    H : planning horizon. dt : control period (s). tau : time (s) over which the pose change
    ``theta_bar* - theta0`` is commanded (Algorithm 1, line 13). include_current : add theta0
    itself to the candidate set, so pose optimisation can always choose to stay (the paper
    leaves this open; with False the planner must switch to a sampled pose). drift : how the
    human's mean drift alpha enters (DESIGN decision 6): 'add' subtracts D alpha from every
    reference increment (the paper; right for the nominal path), 'mean' treats the reference as
    the mean path already (a forecast that learned the drift) and zeroes alpha, keeping Sigma.
    generator : name of the candidate generator of the PO methods, built by whoever runs the
    planner (the sampler service, or ``services.inprocess``): 'cvae' (refined onto the exact
    pose), 'cvae-raw' (the paper's filter only) or 'nullspace' (the stand-in). evaluator : ``compiled``
    (numba kernel) or ``numpy``. solver : ``closed_form`` (eq. (9)) or ``qp`` (CasADi QP with
    the robot's velocity limits for the chosen candidate).
    """

    method: str = "PO-HU"
    H: int = 8
    dt: float = cost.DT
    tau: float = cost.DT
    q_weight: float = cost.Q_WEIGHT
    r_weight: float = 1.0
    kappa: float = 1.0
    w_theta: float = 1.0
    alpha: tuple[float, float, float] = human.ALPHA
    sigma_std: tuple[float, float, float] = human.SIGMA_STD
    eta: float = human.ETA
    sigma_is_std: bool = True
    evaluator: str = "compiled"
    solver: str = "closed_form"
    include_current: bool = True
    drift: str = "add"
    generator: str = "cvae"

    def __post_init__(self):
        get_method(self.method)
        riccati.check_horizon(self.H)
        for name in ("dt", "tau"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise DarcValueError(f"{name}: expected a finite value > 0 but found {v}")
        if self.evaluator not in riccati.EVALUATORS:
            raise DarcValueError(f"evaluator: expected one of {sorted(riccati.EVALUATORS)} but found {self.evaluator!r}")
        if self.drift not in ("add", "mean"):
            raise DarcValueError(f"drift: expected 'add' or 'mean' but found {self.drift!r}")
        if self.solver not in ("closed_form", "qp"):
            raise DarcValueError(f"solver: expected 'closed_form' or 'qp' but found {self.solver!r}")
        if not (np.isfinite(self.eta) and self.eta >= 0):
            raise DarcValueError(f"eta: expected a finite value >= 0 but found {self.eta}")

    def weights(self) -> CostWeights:
        return CostWeights(Q=self.q_weight * np.eye(NPOSE), R=self.r_weight * np.eye(NU),
                           kappa=self.kappa, w_theta=self.w_theta)

    def disturbance(self) -> Disturbance:
        """The human model's (alpha, Sigma). DESIGN decision 4: entries of ``sigma_std`` are
        per-step standard deviations scaled by eta (``Sigma = diag((eta std)^2)``); with
        ``sigma_is_std=False`` the paper's literal ``Sigma = eta diag(std)`` is used."""
        return human.disturbance(self.eta, self.alpha, self.sigma_std, self.sigma_is_std)


class PlanResult(NamedTuple):
    """Result of one planning step.

    u : (9,) command ``u*(0) + [0, u_bar]``.  u_seq : (H, 9) u*(0:H-1) of the chosen candidate.
    theta_bar : (8,) chosen configuration.  u_bar : (8,) pose control.
    candidates : (N, 8), J_star : (N,) their expected costs, index : argmin.
    exceeds_limits : whether |u| > u_max anywhere.  pose_optimised : whether a candidate set
    was evaluated this step.  note : generator summary.  fallback : the generator had no
    candidate and the set held theta0 alone.  timings : seconds per stage.
    """

    u: np.ndarray
    u_seq: np.ndarray
    theta_bar: np.ndarray
    u_bar: np.ndarray
    candidates: np.ndarray
    J_star: np.ndarray
    index: int
    exceeds_limits: bool
    pose_optimised: bool
    note: str
    fallback: bool
    timings: dict


class Evaluation(NamedTuple):
    """J_star : (N,), index : argmin, B : (N, 6, 9), e0 : (N, 6), d : (H, 6), cH : (N,)."""

    J_star: np.ndarray
    index: int
    B: np.ndarray
    e0: np.ndarray
    d: np.ndarray
    cH: np.ndarray


def terminal_cost(theta_bar: np.ndarray, theta0: np.ndarray, model: FetchModel, kappa: float,
                  w_theta: float) -> np.ndarray:
    """c(H) = kappa |theta_bar - theta0|^2 + w_theta exp(-|theta_lim - theta_bar|^2).

    theta_bar : (N, 8), theta0 : (8,) -> (N,). ``theta_lim`` is, per joint, the nearer of its
    two limits; continuous joints use [-pi, pi] on the wrapped angle and the heading phi uses
    [-pi, pi] relative to theta0's heading (DESIGN decision 8). The differences to theta0 are
    wrapped for phi and the continuous joints.
    """
    lim = model.limits
    delta = theta_bar - theta0
    delta[:, lim.continuous] = wrap_angle(delta[:, lim.continuous])
    x = theta_bar.copy()
    x[:, lim.continuous] = wrap_angle(x[:, lim.continuous])
    x[:, 0] = delta[:, 0]  # heading relative to the current one
    dist = np.minimum(x - lim.lower, lim.upper - x)
    return kappa * np.sum(delta**2, axis=1) + w_theta * np.exp(-np.sum(dist**2, axis=1))


def candidate_seed(seed: int, step: int) -> int:
    """The integer seed of step ``step``'s candidate draw in an episode seeded ``seed``.

    In process and over the services (where it travels in ``candidate_request.seed``) the same
    seed gives the same candidates, which makes the two runs equal step for step.
    """
    return int(np.random.SeedSequence([int(seed), int(step)]).generate_state(1, dtype=np.uint32)[0])


class Planner:
    """Algorithm 1 over a candidate generator. Stateless apart from the step counter used by
    periodic pose optimisation (``pPO``) and the episode seed from which each step's candidate
    draw is seeded (:func:`candidate_seed`)."""

    def __init__(self, config: PlannerConfig, model: FetchModel | None = None,
                 generator: CandidateGenerator | None = None, seed: int = 0,
                 weights: CostWeights | None = None, disturbance: Disturbance | None = None):
        """``weights`` / ``disturbance`` override the scalar-based ones of ``config`` (full Q,
        R, Sigma, e.g. from a plan request)."""
        self.config = config
        self.method = get_method(config.method)
        self.model = model or FetchModel()
        self.generator = generator
        self.seed = int(seed)
        self.weights = weights or config.weights()
        self.dist_true = disturbance or config.disturbance()
        if not self.method.human_uncertainty:
            self.dist = Disturbance.none()
        elif config.drift == "mean":
            self.dist = Disturbance(alpha=np.zeros_like(self.dist_true.alpha), Sigma=self.dist_true.Sigma, D=self.dist_true.D)
        else:
            self.dist = self.dist_true
        self._Rinv = np.linalg.inv(self.weights.R)
        self._evaluate = riccati.EVALUATORS[config.evaluator]
        self._DSD = np.ascontiguousarray(self.dist.D @ self.dist.Sigma @ self.dist.D.T)
        self._fused = FusedEvaluator(self.model) if config.evaluator == "compiled" else None
        self.step = 0
        if self._fused is not None:  # load the compiled kernels now, not on the first plan
            th = np.zeros(NTHETA)
            self.evaluate(th[None], th, np.zeros(2), np.zeros((config.H + 1, NPOSE)))
            riccati.rollout_compiled(np.eye(NPOSE, NU), np.zeros((1, NPOSE)), np.zeros(NPOSE), self.weights, Rinv=self._Rinv)

    def reset(self, seed: int | None = None) -> None:
        self.step = 0
        if seed is not None:
            self.seed = int(seed)

    def evaluate(self, cand: np.ndarray, theta0: np.ndarray, base_xy: np.ndarray,
                 r_window: np.ndarray) -> "Evaluation":
        """Steps 4-10 of Algorithm 1 for a whole candidate set in one call.

        cand : (N, 8), theta0 : (8,), base_xy : (2,), r_window : (H+1, 6) -> :class:`Evaluation`
        with J* : (N,) and the per-candidate B : (N, 6, 9), e0 : (N, 6), cH : (N,), d : (H, 6).
        """
        cfg = self.config
        if self._fused is not None:
            d = riccati.increments(r_window, self.dist)
            J_star, B, e0, cH = self._fused(np.ascontiguousarray(cand, dtype=float), theta0, base_xy,
                                            r_window[0], d, cfg.dt, self.weights.kappa, self.weights.w_theta,
                                            self._Rinv, self.weights.Q, self._DSD)
            return Evaluation(J_star, int(np.argmin(J_star)), B, e0, d, cH)
        s, J = self.model.fk_jacobian(cand)
        B = riccati.input_matrix(cand[:, 0], J, cfg.dt)
        s[:, :2] += base_xy
        e0 = riccati.pose_error(s, r_window[0])
        d = riccati.increments(r_window, self.dist)
        cH = terminal_cost(cand, theta0, self.model, self.weights.kappa, self.weights.w_theta)
        if self._evaluate is riccati.evaluate_compiled:
            J_star = riccati.evaluate_compiled(B, d, e0, self.weights, self.dist, cH, Rinv=self._Rinv)
        else:
            J_star = self._evaluate(B, d, e0, self.weights, self.dist, cH)
        return Evaluation(J_star, int(np.argmin(J_star)), B, e0, d, cH)

    def wants_candidates(self, step: int | None = None) -> bool:
        """Whether step ``step`` (default ``self.step``) evaluates a candidate set from the generator."""
        step = self.step if step is None else step
        return self.method.pose_optimisation and step % self.method.period == 0

    def candidate_set(self, theta0: np.ndarray, step: int | None = None):
        """Step ``step``'s (default ``self.step``) candidate draw: the generator seeded by
        :func:`candidate_seed`, a function of (theta0, seed, step) alone. A service can fetch it
        ahead of the forecast, or ahead of the state for a predicted theta0, and pass it to
        :meth:`plan` as ``pregenerated``."""
        step = self.step if step is None else step
        if self.generator is None:
            raise DarcValueError(f"method {self.config.method}: pose optimisation needs a candidate generator "
                                 "but the Planner was built without one")
        return self.generator.generate(theta0, self.method.n_candidates, candidate_seed(self.seed, step))

    def plan(self, theta0: np.ndarray, base_xy: np.ndarray, r_window: np.ndarray,
             candidates: np.ndarray | None = None, pregenerated=None) -> PlanResult:
        """One planning step.

        theta0 : (8,) current configuration. base_xy : (2,) base position (inertial frame).
        r_window : (H+1, 6) reference: the observed human pose r(0) followed by the nominal or
        forecast poses r~(1..H) (only differences r~(k) - r~(k+1) enter besides r(0)).
        candidates : (N, 8) optional explicit candidate set (overrides the generator).
        pregenerated : this step's :meth:`candidate_set`, already drawn (used instead of calling
        the generator when the step does pose optimisation).
        """
        cfg, meth = self.config, self.method
        t0 = time.perf_counter()
        theta0 = check_array("theta0", theta0, (NTHETA,))
        base_xy = check_array("base_xy", base_xy, (2,))
        r_window = check_array("r_window", r_window, (cfg.H + 1, NPOSE))
        do_po = self.wants_candidates()
        note = ""
        fallback = False
        if candidates is not None:
            cand = check_array("candidates", candidates, (None, NTHETA))
            if len(cand) == 0:
                raise DarcValueError("candidates: expected at least one row but found shape (0, 8)")
            do_po = True
        elif do_po:
            cs = pregenerated if pregenerated is not None else self.candidate_set(theta0)
            cand, note, fallback = cs.theta, cs.note, cs.fallback
            if cfg.include_current and not cs.fallback:
                cand = np.vstack([theta0[None], cand])
        else:
            cand = theta0[None]
        t1 = time.perf_counter()
        ev = self.evaluate(cand, theta0, base_xy, r_window)
        J_star, B, e0, d, cH, idx = ev.J_star, ev.B, ev.e0, ev.d, ev.cH, ev.index
        t2 = time.perf_counter()
        theta_bar = cand[idx].copy()
        if self._fused is not None:
            u_seq, _ = riccati.rollout_compiled(B[idx], d, e0[idx], self.weights, Rinv=self._Rinv)
        else:
            u_seq = riccati.solve_reference(B[idx], d, e0[idx], self.weights, self.dist, float(cH[idx])).u
        if cfg.solver == "qp":
            from services.planner.constrained import solve_constrained

            csol = solve_constrained(B[idx], d, e0[idx], self.weights, self.dist, float(cH[idx]),
                                     u_max=self.model.limits.u_max)
            u_seq = csol.u
        delta = theta_bar - theta0
        delta[self.model.limits.continuous] = wrap_angle(delta[self.model.limits.continuous])
        u_bar = delta / cfg.tau
        u = u_seq[0].copy()
        u[1:] += u_bar
        t3 = time.perf_counter()
        self.step += 1
        return PlanResult(
            u=u, u_seq=u_seq, theta_bar=theta_bar, u_bar=u_bar, candidates=cand, J_star=J_star,
            index=idx, exceeds_limits=bool(np.any(np.abs(u) > self.model.limits.u_max)),
            pose_optimised=do_po, note=note, fallback=fallback,
            timings={"candidates": t1 - t0, "evaluate": t2 - t1, "control": t3 - t2, "total": t3 - t0},
        )
