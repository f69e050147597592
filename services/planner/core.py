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

Two named variants (:data:`VARIANTS`, DESIGN decision 9, docs/DECISIONS.md "9. Executing the
pose change"): ``paper`` is Algorithm 1 as printed (tau = dt, c(H) = kappa |theta_bar - theta0|^2
+ w_theta exp(...), no memory between steps, closed-form u*); ``darc``, the product's default,
prices a pose change at what eq. (20) charges for executing it, spreads it over several steps
in the null space within the velocity limits, keeps the previous theta_bar* as a candidate,
sees the joint limits in the choice of candidate (a per-joint barrier in c(H)) and in the
tracking (a QP over the velocity and joint-position limits when the closed form would break one),
and plans from the motion a lagging plant still owes the last command (``lag_gain``,
:meth:`Planner.lag_start`).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from services.domain import cost, human
from services.domain.candidates import CandidateGenerator, dls_refine
from services.domain.cost import CostWeights
from services.domain.errors import DarcValueError, check_array
from services.domain.human import Disturbance
from services.domain.robot import NPOSE, NTHETA, NU, FetchModel, wrap_angle
from services.domain.scenario import THETA_GIVEN
from services.planner import riccati
from services.planner.fast import FusedEvaluator, lag_owed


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
class Variant:
    """What a named variant sets; a :class:`PlannerConfig` field left None takes it.

    tau : s over which a pose change is commanded (None: dt, the paper's one period).
    solver : 'closed_form' (eq. (9)) or 'qp' (velocity and joint-position limits).
    carry_over : the previous step's theta_bar* stays a candidate (refined onto the current pose).
    price : 'kappa' (c(H) charges kappa |dtheta|^2, the paper) or 'executed' (c(H) charges what
        eq. (20) will charge for executing the change at tau, :func:`transition_weight`).
    limit_weight : weight of the per-joint limit barrier in c(H) (:func:`limit_barrier`; 0: off).
    relinearise : u*(0:H-1) with B(k) along the predicted joint path instead of B(theta_bar).
    spread : the change is executed a step of ``dtheta dt / tau`` at a time, capped at
        ``transition_speed`` of the velocity limits and refined onto the current end-effector
        pose (:data:`POSE_TOL`); False: ``u_bar = dtheta / tau`` as printed.
    lag_gain : gamma of :meth:`Planner.lag_start`: plan from the state plus gamma dt times the
        motion the plant still owes the last command (0: the measured state, as printed).
    heading_weight : weight of :func:`heading_cost` in c(H): the candidate's base heading against
        the nominal path's direction over the horizon (0: off).
    """

    tau: float | None
    solver: str
    carry_over: bool
    price: str
    limit_weight: float
    relinearise: bool
    spread: bool
    lag_gain: float
    heading_weight: float


VARIANTS: dict[str, Variant] = {
    "paper": Variant(tau=None, solver="closed_form", carry_over=False, price="kappa", limit_weight=0.0,
                     relinearise=False, spread=False, lag_gain=0.0, heading_weight=0.0),
    "darc": Variant(tau=0.5, solver="qp", carry_over=True, price="executed", limit_weight=0.3,
                    relinearise=False, spread=True, lag_gain=0.5, heading_weight=0.2),
}
"""The paper's literal method and the product's default (docs/DECISIONS.md, decision 9)."""

VARIANT_FIELDS = ("tau", "solver", "carry_over", "price", "limit_weight", "relinearise", "spread", "lag_gain",
                  "heading_weight")
"""PlannerConfig fields whose None means 'as the variant says'."""

POSE_TOL = 1e-4
"""Max-abs pose error (m or rad) a refined configuration may keep: a carried-over candidate and
each step of a transition stay this close to the current end-effector pose (the null-space
generator's tolerance; the CVAE's refinement lands within 1e-9)."""

FINISH_TOL = 1e-3
"""A transition with at most this much left (rad, max-abs) is finished in one step."""

HEADING_MIN = 1e-3
"""Reference displacement (m) over the horizon below which :func:`heading_cost` has no
direction to align with and is zero (a human standing still)."""

LAG_TOL = 1e-9
"""Owed motion (rad/s or m/s, max-abs) below which the plant counts as having executed the last
command (the kinematic plant's rounding is ~1e-14): the measured state is planned from, bit for bit."""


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
    the robot's velocity and joint-position limits for the chosen candidate, solved when the
    closed form would break a limit).

    variant : 'darc' (default) or 'paper' (:data:`VARIANTS`); ``tau``, ``solver``,
    ``carry_over``, ``price``, ``limit_weight``, ``relinearise`` and ``spread`` left None take the variant's
    value (:class:`Variant`), a value given here overrides it. limit_margin : rad from a limit
    at which the barrier starts. transition_speed : fraction of each joint's velocity limit a
    pose transition may use per step (the rest is left to tracking).
    """

    method: str = "PO-HU"
    H: int = 8
    dt: float = cost.DT
    variant: str = "darc"
    tau: float | None = None
    q_weight: float = cost.Q_WEIGHT
    r_weight: float = 1.0
    kappa: float = 1.0
    w_theta: float = 1.0
    alpha: tuple[float, float, float] = human.ALPHA
    sigma_std: tuple[float, float, float] = human.SIGMA_STD
    eta: float = human.ETA
    sigma_is_std: bool = True
    evaluator: str = "compiled"
    solver: str | None = None
    include_current: bool = True
    drift: str = "add"
    generator: str = "cvae"
    carry_over: bool | None = None
    price: str | None = None
    limit_weight: float | None = None
    relinearise: bool | None = None
    spread: bool | None = None
    lag_gain: float | None = None
    heading_weight: float | None = None
    limit_margin: float = 0.3
    transition_speed: float = 0.5

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise DarcValueError(f"variant: expected one of {sorted(VARIANTS)} but found {self.variant!r}")
        v = VARIANTS[self.variant]
        for name in VARIANT_FIELDS:
            if getattr(self, name) is None:
                value = getattr(v, name)
                object.__setattr__(self, name, self.dt if name == "tau" and value is None else value)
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
        self._check_variant_fields()

    def _check_variant_fields(self) -> None:
        if self.price not in ("kappa", "executed"):
            raise DarcValueError(f"price: expected 'kappa' or 'executed' but found {self.price!r}")
        for name in ("carry_over", "relinearise", "spread"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise DarcValueError(f"{name}: expected a bool but found {getattr(self, name)!r}")
        if not (np.isfinite(self.limit_weight) and self.limit_weight >= 0):
            raise DarcValueError(f"limit_weight: expected a finite value >= 0 but found {self.limit_weight}")
        if not (np.isfinite(self.heading_weight) and self.heading_weight >= 0):
            raise DarcValueError(f"heading_weight: expected a finite value >= 0 but found {self.heading_weight}")
        if not (np.isfinite(self.lag_gain) and 0 <= self.lag_gain <= 1):
            raise DarcValueError(f"lag_gain: expected a value in [0, 1] but found {self.lag_gain}")
        if not (np.isfinite(self.limit_margin) and self.limit_margin > 0):
            raise DarcValueError(f"limit_margin: expected a finite value > 0 but found {self.limit_margin}")
        if not (np.isfinite(self.transition_speed) and 0 < self.transition_speed <= 1):
            raise DarcValueError(f"transition_speed: expected a value in (0, 1] but found {self.transition_speed}")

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
    delta = model.wrapped_delta(theta_bar, theta0)
    x = theta_bar.copy()
    x[:, lim.continuous] = wrap_angle(x[:, lim.continuous])
    x[:, 0] = delta[:, 0]  # heading relative to the current one
    dist = np.minimum(x - lim.lower, lim.upper - x)
    return kappa * np.sum(delta**2, axis=1) + w_theta * np.exp(-np.sum(dist**2, axis=1))


def transition_weight(R: np.ndarray, kappa: float, tau: float, dt: float) -> np.ndarray:
    """W (8, 8): eq. (20) charges ``dtheta' W dtheta`` for executing a pose change dtheta at tau.

    R : (9, 9) the control weight (its joint block R[1:, 1:] weighs u_bar). A change executed
    a fraction dt / tau of what is left per step leaves ``rho^k dtheta`` after k steps,
    ``rho = max(0, 1 - dt / tau)``; step k is charged ``|u_bar(k)|^2_R = |rho^k dtheta / tau|^2_R``
    in the control term and ``kappa |rho^k dtheta|^2`` in the pose term, so in total

        W = (R[1:, 1:] / tau^2 + kappa I) / (1 - rho^2).

    tau = dt gives ``R / dt^2 + kappa I`` (101 I for the paper's weights: the issue's
    'executed price'); tau = 1 s gives about 10.5 I.
    """
    rho = max(0.0, 1.0 - dt / tau)
    return (np.asarray(R, dtype=float)[1:, 1:] / tau**2 + kappa * np.eye(NTHETA)) / (1.0 - rho**2)


def limit_barrier(theta_bar: np.ndarray, model: FetchModel, margin: float) -> np.ndarray:
    """Per-joint limit barrier ``sum_i max(0, 1 - m_i / margin)^2`` over the bounded joints.

    theta_bar : (N, 8) -> (N,). ``m_i`` is joint i's distance (rad) to its nearer limit; phi and
    the continuous joints have none. 0 for a configuration ``margin`` or more from every limit,
    1 per joint at its limit. Unlike the paper's ``exp(-|theta_lim - theta_bar|^2)`` of the whole
    vector it is felt as soon as one joint comes near a limit.
    """
    lim = model.limits
    b = ~lim.continuous
    th = np.asarray(theta_bar, dtype=float)[:, b]
    m = np.minimum(th - lim.lower[b], lim.upper[b] - th)
    return np.sum(np.clip(1.0 - m / margin, 0.0, None) ** 2, axis=1)


def heading_cost(theta_bar: np.ndarray, r_window: np.ndarray, weight: float,
                 drift_xy: np.ndarray | None = None) -> np.ndarray:
    """``weight wrap(phi_bar - psi)^2`` (N,): each candidate's base heading phi_bar against psi,
    the direction of the reference's horizontal motion over the horizon, less the human's mean drift.

    theta_bar : (N, 8), r_window : (H+1, 6), drift_xy : (2,) or None -> (N,). psi is the heading of
    ``r_window[H, :2] - r_window[1, :2] - (H - 1) drift_xy`` (the nominal or forecast poses, not
    the noisy observation r(0)): ``drift_xy`` is the mean drift per step that the window holds
    (``D alpha`` of a forecast that learned it, drift 'mean'; zero for the nominal path, which
    leaves it out), so psi is the nominal path's (the mean path less the drift) either way.
    Zero when that motion is shorter than :data:`HEADING_MIN` (H = 1 included). What a pose
    change is worth is set mostly after the horizon, by where it leaves the base's heading,
    which J* over H steps does not see (docs/DECISIONS.md, decision 9, "What J* does not see
    beyond its horizon"). Where the human walks slowly the nominal path moves back by D alpha
    per step, so psi turns sideways or backwards: on A with H = 8, -119 and -86 degrees at
    steps 0 and 10, against the walk's +2 and +5 (the same at the end of A and B).
    """
    psi = heading_direction(r_window, drift_xy) if weight != 0 else None
    if psi is None:
        return np.zeros(len(theta_bar))
    return weight * wrap_angle(theta_bar[:, 0] - psi) ** 2


def heading_direction(r_window: np.ndarray, drift_xy: np.ndarray | None = None) -> float | None:
    """psi of :func:`heading_cost` (rad) for r_window (H+1, 6), or None when the motion is
    shorter than :data:`HEADING_MIN`."""
    dxy = r_window[-1, :2] - r_window[1, :2]  # H >= 1 (riccati.check_horizon): two rows at least
    if drift_xy is not None:
        dxy = dxy - (len(r_window) - 2) * np.asarray(drift_xy, dtype=float)
    if float(np.hypot(dxy[0], dxy[1])) < HEADING_MIN:
        return None
    return float(np.arctan2(dxy[1], dxy[0]))


@functools.lru_cache(maxsize=1 << 14)  # a grid worker meets each (seed, step) once per PO method, Q and eta
def candidate_seed(seed: int, step: int) -> int:
    """The integer seed of step ``step``'s candidate draw in an episode seeded ``seed``.

    In process and over the services (where it travels in ``candidate_request.seed``) the same
    seed gives the same candidates, which makes the two runs equal step for step.
    """
    return int(np.random.SeedSequence([int(seed), int(step)]).generate_state(1, dtype=np.uint32)[0])


class Planner:
    """Algorithm 1 over a candidate generator. Holds the step counter used by periodic pose
    optimisation (``pPO``), the episode seed from which each step's candidate draw is seeded
    (:func:`candidate_seed`) and, with ``carry_over``, the previous step's theta_bar* (the
    pose transition under way); :meth:`reset` clears them. A plan on explicit ``candidates``
    neither reads nor changes that state."""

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
        self._Q = np.ascontiguousarray(self.weights.Q)
        self._W = transition_weight(self.weights.R, self.weights.kappa, config.tau, config.dt)
        self._evaluate = riccati.EVALUATORS[config.evaluator]
        self._DSD = np.ascontiguousarray(self.dist.D @ self.dist.Sigma @ self.dist.D.T)
        self._Dalpha = self.dist.D @ self.dist.alpha  # d(k)'s drift term (riccati.increments)
        # the mean drift per step a forecast window holds (drift 'mean'); the nominal one has none
        self._window_drift = (self.dist_true.D @ self.dist_true.alpha)[:2] if config.drift == "mean" else None
        self._fused = FusedEvaluator(self.model) if config.evaluator == "compiled" else None
        self._cont = np.ascontiguousarray(self.model.limits.continuous)
        rho = max(0.0, 1.0 - config.dt / config.tau) if config.spread else 0.0
        self._rho_pow = rho ** np.arange(config.H)[:, None]  # (H, 1) rho^k of offsets()
        self.step = 0
        self.target: np.ndarray | None = None  # theta_bar* of the transition under way (carry_over)
        self.last: tuple | None = None  # (step, theta0, base_xy, u clipped) of the last stateful plan (lag_gain)
        if self._fused is not None:  # load the compiled kernels now, not on the first plan
            th = np.zeros(NTHETA)
            self.evaluate(th[None], th, np.zeros(2), np.zeros((config.H + 1, NPOSE)))
            riccati.rollout_compiled(np.eye(NPOSE, NU), np.zeros((1, NPOSE)), np.zeros(NPOSE), self.weights, Rinv=self._Rinv)
        self._warm_control()

    def _warm_control(self) -> None:
        """Run once, now, what a step runs only sometimes: a spread pose transition (its null-space
        refinement: 18 ms on its first call, at step 4 of a 100 Hz realtime episode, where it
        missed the deadline), lag_start's compiled kernel (first used at step 1) and, with ``solver='qp'``, the QP module's imports and the limit-aware QP
        for this horizon. Leaves the planner's state untouched."""
        th = np.array(THETA_GIVEN, dtype=float)
        self.transition(th, th + 0.01)
        lag_owed(th, np.zeros(2), th, np.zeros(2), np.zeros(NU), self._cont, float(self.config.dt), np.empty(NTHETA))
        if self.config.solver != "qp":
            return
        from services.planner.constrained import solve_constrained

        solve_constrained(np.zeros((NPOSE, NU)), np.zeros((self.config.H, NPOSE)), np.zeros(NPOSE), self.weights,
                          self.dist, 0.0, u_max=self.model.limits.u_max, theta_bar=th, limits=self.model.limits,
                          dt=self.config.dt)

    def reset(self, seed: int | None = None) -> None:
        """A new episode: step 0, no transition under way (and the seed, if given)."""
        self.step = 0
        self.target = None
        self.last = None
        if seed is not None:
            self.seed = int(seed)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, cand: np.ndarray, theta0: np.ndarray, base_xy: np.ndarray,
                 r_window: np.ndarray, checked: bool = False) -> "Evaluation":
        """Steps 4-10 of Algorithm 1 for a whole candidate set in one call.

        cand : (N, 8), theta0 : (8,), base_xy : (2,), r_window : (H+1, 6) -> :class:`Evaluation`
        with J* : (N,) and the per-candidate B : (N, 6, 9), e0 : (N, 6), cH : (N,), d : (H, 6).
        c(H) is the paper's with ``price='kappa'`` and no limit barrier; otherwise the
        variant's terms (:meth:`variant_terminal`) replace kappa |dtheta|^2 (J* is linear in c(H)).
        ``checked``: r_window is already a finite float64 (H+1, 6) array (:meth:`plan` checks it).
        """
        cfg = self.config
        kappa = self.weights.kappa if cfg.price == "kappa" else 0.0
        if self._fused is not None:
            d = riccati.increments_unchecked(r_window, self._Dalpha) if checked else riccati.increments(r_window, self.dist)
            J_star, B, e0, cH = self._fused(np.ascontiguousarray(cand, dtype=float), theta0, base_xy,
                                            r_window[0], d, cfg.dt, kappa, self.weights.w_theta,
                                            self._Rinv, self.weights.Q, self._DSD)
        else:
            s, J = self.model.fk_jacobian(cand)
            B = riccati.input_matrix(cand[:, 0], J, cfg.dt)
            s[:, :2] += base_xy
            e0 = riccati.pose_error(s, r_window[0])
            d = riccati.increments(r_window, self.dist)
            cH = terminal_cost(cand, theta0, self.model, kappa, self.weights.w_theta)
            if self._evaluate is riccati.evaluate_compiled:
                J_star = riccati.evaluate_compiled(B, d, e0, self.weights, self.dist, cH, Rinv=self._Rinv)
            else:
                J_star = self._evaluate(B, d, e0, self.weights, self.dist, cH)
        extra = self.variant_terminal(cand, theta0, r_window)
        if extra is not None:
            J_star, cH = J_star + extra, cH + extra
        return Evaluation(J_star, int(np.argmin(J_star)), B, e0, d, cH)

    def variant_terminal(self, cand: np.ndarray, theta0: np.ndarray, r_window: np.ndarray) -> np.ndarray | None:
        """The variant's part of c(H), (N,): ``dtheta' W dtheta`` (:func:`transition_weight`) with
        ``price='executed'``, plus ``limit_weight * limit_barrier``, plus :func:`heading_cost`
        against r_window (H+1, 6); None when none is on."""
        cfg = self.config
        if cfg.price == "kappa" and cfg.limit_weight == 0 and cfg.heading_weight == 0:
            return None
        if self._fused is not None:  # the statements below in one compiled pass (equal bit for bit)
            psi = heading_direction(r_window, self._window_drift) if cfg.heading_weight > 0 else None
            return self._fused.variant_extra(cand, theta0, self._W, cfg.price == "executed", cfg.limit_weight,
                                             cfg.limit_margin, cfg.heading_weight, psi)
        extra = np.zeros(len(cand))
        if cfg.price == "executed":
            delta = self.model.wrapped_delta(cand, theta0)
            extra += np.einsum("ni,ij,nj->n", delta, self._W, delta)
        if cfg.limit_weight > 0:
            extra += cfg.limit_weight * limit_barrier(cand, self.model, cfg.limit_margin)
        if cfg.heading_weight > 0:
            extra += heading_cost(cand, r_window, cfg.heading_weight, self._window_drift)
        return extra

    # ------------------------------------------------------------------ candidates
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

    def carried(self, theta0: np.ndarray) -> np.ndarray | None:
        """The transition's target refined onto the current pose ``f(theta0)`` (8,), or None (no
        transition under way, or the target no longer within limits and :data:`POSE_TOL`)."""
        if self.target is None:
            return None
        th, err = dls_refine(self.model, self.target[None], self.model.fk(theta0), iters=3)
        if np.abs(err).max() > POSE_TOL or not self.model.within_limits(th)[0]:
            self.target = None
            return None
        return th[0]

    def _candidate_rows(self, theta0, candidates, pregenerated):
        """(cand (N, 8), pose_optimised, note, fallback, stateful) of one plan."""
        if candidates is not None:
            cand = check_array("candidates", candidates, (None, NTHETA))
            if len(cand) == 0:
                raise DarcValueError("candidates: expected at least one row but found shape (0, 8)")
            return cand, True, "", False, False
        do_po, note, fallback = self.wants_candidates(), "", False
        if do_po:
            cs = pregenerated if pregenerated is not None else self.candidate_set(theta0)
            cand, note, fallback = cs.theta, cs.note, cs.fallback
            if self.config.include_current and not cs.fallback:
                cand = np.vstack([theta0[None], cand])
        else:
            cand = theta0[None]
        carry = self.carried(theta0) if self.config.carry_over and self.method.pose_optimisation else None
        if carry is not None:
            cand = np.vstack([cand[:1], carry[None], cand[1:]])
            do_po = True
        return cand, do_po, note, fallback, True

    # ------------------------------------------------------------------ execution
    def lag_start(self, theta0: np.ndarray, base_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state to plan from: (theta0 (8,), base_xy (2,)) plus ``lag_gain`` dt times the
        motion the plant still owes the last command, when the last plan was the step before.

        Owed = the last command (clipped to the limits) minus the rate achieved since (the state
        difference over dt; the base's along its heading). A plant whose motors lag (the physics
        plant: wheels under torque limits) has not finished the last command and keeps moving;
        planning from the measured state alone then commands that motion twice, which made the
        base's yaw and the shoulder pan oscillate (docs/DECISIONS.md). The kinematic plant owes
        nothing (below :data:`LAG_TOL`): the inputs come back unchanged.
        """
        g, last = self.config.lag_gain, self.last
        if not g or last is None or last[0] != self.step - 1:
            return theta0, base_xy
        _, th_prev, xy_prev, u_prev = last
        dt = float(self.config.dt)
        owed = np.empty(NTHETA)  # u_prev[1:] - wrapped_delta(theta0, th_prev) / dt, and the base's along
        worst, owed_v = lag_owed(theta0, base_xy, th_prev, xy_prev, u_prev, self._cont, dt, owed)  # phi(k-1): eq. (2)
        if max(worst, abs(owed_v)) <= LAG_TOL:
            return theta0, base_xy
        head = np.array([np.cos(theta0[0]), np.sin(theta0[0])])
        return self.model.clip_theta(theta0 + g * dt * owed), base_xy + g * dt * owed_v * head

    def transition(self, theta0: np.ndarray, theta_bar: np.ndarray) -> np.ndarray:
        """u_bar (8,): this step's pose control toward ``theta_bar``.

        Without ``spread``: ``(theta_bar - theta0) / tau`` (Algorithm 1, line 13). With it: a
        step of ``dtheta dt / tau`` (all of dtheta once at most :data:`FINISH_TOL` is left),
        scaled to at most ``transition_speed`` of every joint's velocity limit, refined onto
        ``f(theta0)``; halved until the refined step keeps the pose within :data:`POSE_TOL`,
        the joint limits and that speed (zero after four tries), so a transition moves in the
        null space only.
        """
        cfg = self.config
        delta = self.model.wrapped_delta(theta_bar, theta0)
        if not cfg.spread:
            return delta / cfg.tau
        if not delta.any():
            return delta
        step = delta if np.abs(delta).max() <= FINISH_TOL else delta * min(1.0, cfg.dt / cfg.tau)
        cap = cfg.transition_speed * self.model.limits.u_max[1:] * cfg.dt
        step = step / max(1.0, float((np.abs(step) / (0.9 * cap)).max()))  # headroom for the refinement
        s0 = self.model.fk(theta0)
        for _ in range(4):
            mid, err = dls_refine(self.model, (theta0 + step)[None], s0, iters=3)
            moved = self.model.wrapped_delta(mid[0], theta0)
            if np.abs(err).max() <= POSE_TOL and self.model.within_limits(mid)[0] and (np.abs(moved) <= cap).all():
                return moved / cfg.dt
            step = step / 2
        return np.zeros(NTHETA)

    def offsets(self, u_bar: np.ndarray) -> np.ndarray:
        """(H, 9) pose-control velocity expected on each input of the horizon: u_bar now, then
        (``spread``) ``rho^k u_bar`` with ``rho = 1 - dt / tau`` (none after step 0 otherwise)."""
        cfg = self.config
        off = np.zeros((cfg.H, NU))
        off[:, 1:] = u_bar[None] * self._rho_pow
        return off

    def joint_path(self, theta0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(H+1, 8) configurations under inputs u (H, 9) from theta0, each step as the plant
        (:meth:`FetchModel.integrate`: velocity and position limits)."""
        path = np.empty((len(u) + 1, NTHETA))
        path[0] = theta0
        for k in range(len(u)):
            path[k + 1], _ = self.model.integrate(path[k], u[k], self.config.dt)
        return path

    def feasible(self, theta0: np.ndarray, u_total: np.ndarray) -> bool:
        """Whether inputs u_total (H, 9) keep within the velocity limits and take no bounded joint
        past its limits (the QP's constraints)."""
        if self._fused is not None:  # the statements below, compiled (equal, tested)
            return self._fused.feasible(theta0, u_total, self.config.dt)
        lim = self.model.limits
        if (np.abs(u_total) > lim.u_max).any():
            return False
        b = ~lim.continuous
        path = theta0[b] + self.config.dt * np.cumsum(u_total[:, 1:][:, b], axis=0)
        return bool((path >= lim.lower[b]).all() and (path <= lim.upper[b]).all())

    def tracking(self, theta0: np.ndarray, ev: "Evaluation", u_bar: np.ndarray) -> np.ndarray:
        """u*(0:H-1) (H, 9), the tracking part for the chosen candidate ``ev.index``.

        Closed form (9) with B(theta_bar), or with ``relinearise`` B(k) along the joint path
        that the first pass predicts; with ``solver='qp'`` the QP (DAQP) over the velocity and
        joint-position limits (the pose control riding on each input) whenever the closed form
        would break one of them (where it does not, the QP's minimiser is the closed form).
        """
        cfg, idx = self.config, ev.index
        B, e0, d = ev.B[idx], ev.e0[idx], ev.d
        if self._fused is not None:  # B, d, e0 from evaluate(): checked, contiguous
            u_seq, _ = riccati.rollout_unchecked(B, d, e0, self._Rinv, self._Q)
        else:
            u_seq = riccati.solve_reference(B, d, e0, self.weights, self.dist, float(ev.cH[idx])).u
        if not (cfg.relinearise or cfg.solver == "qp"):
            return u_seq  # the offsets enter only the relinearised path and the QP's check
        off = self.offsets(u_bar)
        if cfg.relinearise:
            path = self.joint_path(theta0, u_seq + off)[:-1]
            _, J = self.model.fk_jacobian(path)
            B = riccati.input_matrix(path[:, 0], J, cfg.dt)
            u_seq, _ = riccati.rollout_varying(B, d, e0, self.weights)
        if cfg.solver == "qp" and not self.feasible(theta0, u_seq + off):
            from services.planner.constrained import solve_constrained

            u_max = self.model.limits.u_max * (1.0 - 1e-9)  # an active bound plus u_bar stays within the limit
            csol = solve_constrained(B, d, e0, self.weights, self.dist, float(ev.cH[idx]), u_max=u_max,
                                     theta_bar=self.model.clip_theta(theta0), limits=self.model.limits, dt=cfg.dt,
                                     u_offset=off, with_cost=False)
            if csol.status == "optimal":
                u_seq = csol.u
        return u_seq

    def plan(self, theta0: np.ndarray, base_xy: np.ndarray, r_window: np.ndarray,
             candidates: np.ndarray | None = None, pregenerated=None) -> PlanResult:
        """One planning step.

        theta0 : (8,) current configuration. base_xy : (2,) base position (inertial frame).
        r_window : (H+1, 6) reference: the observed human pose r(0) followed by the nominal or
        forecast poses r~(1..H) (only differences r~(k) - r~(k+1) enter besides r(0)).
        candidates : (N, 8) optional explicit candidate set (overrides the generator; the plan
        keeps no state). pregenerated : this step's :meth:`candidate_set`, already drawn (used
        instead of calling the generator when the step does pose optimisation).
        """
        cfg = self.config
        t0 = time.perf_counter()
        theta0 = check_array("theta0", theta0, (NTHETA,))
        base_xy = check_array("base_xy", base_xy, (2,))
        r_window = check_array("r_window", r_window, (cfg.H + 1, NPOSE))
        measured = (theta0, base_xy)
        if candidates is None:
            theta0, base_xy = self.lag_start(theta0, base_xy)
        cand, do_po, note, fallback, stateful = self._candidate_rows(theta0, candidates, pregenerated)
        t1 = time.perf_counter()
        ev = self.evaluate(cand, theta0, base_xy, r_window, checked=True)
        t2 = time.perf_counter()
        theta_bar = cand[ev.index].copy()
        u_bar = self.transition(theta0, theta_bar)
        u_seq = self.tracking(theta0, ev, u_bar)
        u = u_seq[0].copy()
        u[1:] += u_bar
        if stateful and cfg.carry_over:
            left = self.model.wrapped_delta(theta_bar, theta0) - cfg.dt * u_bar
            self.target = theta_bar if np.abs(left).max() > FINISH_TOL else None
        if stateful:
            self.last = (self.step, measured[0].copy(), measured[1].copy(), self.model.saturate(u))
        t3 = time.perf_counter()
        self.step += 1
        return PlanResult(
            u=u, u_seq=u_seq, theta_bar=theta_bar, u_bar=u_bar, candidates=cand, J_star=ev.J_star,
            index=ev.index, exceeds_limits=bool((np.abs(u) > self.model.limits.u_max).any()),
            pose_optimised=do_po, note=note, fallback=fallback,
            timings={"candidates": t1 - t0, "evaluate": t2 - t1, "control": t3 - t2, "total": t3 - t0},
        )
