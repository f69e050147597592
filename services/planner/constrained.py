r"""Constrained tracking for ONE candidate: problem (5) of the DARC paper with B fixed, as a CasADi QP.

For a chosen candidate ``theta_bar`` (so ``B = B(theta_bar)`` is fixed, Section 3.3) the
remaining decision is the open-loop input sequence ``u(0:H-1)``. With the mean error path

.. math::  \bar e(0) = e_0, \qquad \bar e(k+1) = \bar e(k) + B u(k) + d(k),
           \qquad d(k) = \tilde r(k) - \tilde r(k+1) - D\alpha

(``d`` from :func:`services.planner.riccati.increments`, which already subtracts ``D alpha``),
the open-loop expected cost is

.. math::
    \mathcal J(u) = \mathbb E\Big[\sum_{k=0}^{H} \|e(k)\|_Q^2\Big] + \sum_{k=0}^{H-1}\|u(k)\|_R^2 + c_H
    = \sum_{k=0}^{H} \|\bar e(k)\|_Q^2 + \sum_{k=0}^{H-1}\|u(k)\|_R^2 + c_H
      + \underbrace{\sum_{k=0}^{H} \mathrm{Tr}\big(Q\, \mathrm{Cov}(e(k))\big)}_{= \frac{H(H+1)}{2}\mathrm{Tr}(Q D\Sigma D^\top)}

because, for a fixed (open-loop) ``u``, ``e(k) - \bar e(k) = -D \sum_{j=1}^{k} (\omega(j) - \alpha)``
has covariance ``Cov(e(k)) = k D Sigma D'`` whatever ``u`` is. The variance term is therefore a
constant: it does not change the minimiser, but it is added so that the reported ``cost`` is
the honest open-loop expected cost.

Relation to the closed-form Riccati solution (:func:`services.planner.riccati.solve_reference`)
-------------------------------------------------------------------------------------------
* The minimiser of the unconstrained problem equals ``solve_reference(...).u`` (the Riccati law
  applied along the mean error path) for every Sigma: P and q do not depend on Sigma.
* The optimal open-loop cost equals the Riccati ``J_star`` **only when Sigma = 0**. When
  Sigma != 0 the Riccati ``J_star`` is the expected cost of the *closed-loop* policy
  ``u(k) = u*(e(k), k)``, which reacts to the realised disturbances; feedback helps, so
  ``J_star`` is lower. Exactly,
  ``open-loop cost - J_star = sum_{k=0}^{H-1} Tr(D Sigma D' ((H - k) Q - P(k+1))) >= 0``
  since ``P(k+1) <= (H - k) Q``.

Constraints (each optional)
---------------------------
* velocity box ``|u_i(k)| <= u_max_i`` (``u_max`` (9,), e.g. ``FetchModel().limits.u_max``;
  ``+inf`` entries leave that input free);
* joint positions over the horizon,
  ``theta(k) = theta_bar + dt * sum_{j<k} u[1:](j) in [lower, upper]`` for k = 1..H, for the
  bounded joints of a :class:`services.domain.robot.RobotLimits` (continuous joints and the
  heading phi are skipped; ``limits.continuous`` marks them).

A known velocity ``u_offset(k)`` (9,) may ride on every input (the pose transition of the
``darc`` variant, ``services/planner/core.py``): the robot is commanded ``u(k) + u_offset(k)``, so
the box becomes ``|u(k) + u_offset(k)| <= u_max`` and the joint path integrates both; the offset
moves in the null space of the Jacobian and does not enter the error dynamics.

``B`` may be one (6, 9) matrix for the whole horizon (the paper) or one per step, (H, 6, 9),
linearised along the predicted joint path; then ``e(k+1) = e(k) + B(k) u(k) + d(k)``.

Solver
------
The QP is condensed (``u`` is the only variable, ``9 H`` of them) in numpy and solved with
**DAQP**, an exact dual active-set solver, through its own Python binding (``solver="daqp"``,
the default): the velocity box goes in as simple bounds and the joint rows as dense rows. About
0.14 ms a solve at H = 8 on this machine against 0.8 ms for the same solver behind
``casadi.conic`` (the CasADi call's own overhead), and the two agree to ~1e-14; the control
path runs this QP whenever the closed form would break a limit. The CasADi conic plugins stay
as references: ``solver="casadi-daqp"`` (the DAQP shipped in the casadi wheel) and
``solver="qpoases"`` (also exact active set; it prints a banner on construction and is slower).
One conic solver is built per ``(solver, H, number of constraint rows)`` and cached; the numeric
data are passed at each call.
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING, NamedTuple

import daqp
import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.domain.robot import NPOSE, NTHETA, NU
from services.domain.cost import CostWeights
from services.domain.human import Disturbance
from services.planner.riccati import check_horizon

if TYPE_CHECKING:  # CasADi is imported only by the reference solvers (173 ms at start-up)
    import casadi as ca

#: Solvers accepted by :func:`solve_constrained`: "daqp" (its own binding, no options) and the
#: CasADi conic plugins, each as (plugin, options).
SOLVERS = {
    "daqp": None,
    "casadi-daqp": ("daqp", {}),
    "qpoases": ("qpoases", {"printLevel": "none"}),
}

#: DAQP exit flags (daqp/include/constants.h) -> text.
_DAQP_STATUS = {
    1: "optimal",
    2: "optimal (soft constraints)",
    -1: "infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "nonconvex problem",
    -6: "initial working set overdetermined",
}

#: Slack (in the constraint's own units) below which a constraint counts as active.
ACTIVE_TOL = 1e-7


class ConstrainedSolution(NamedTuple):
    """Solution of the constrained QP for one candidate.

    Attributes
    ----------
    u : (H, 9) ndarray
        Optimal open-loop inputs ``u(0:H-1)``, ``u = [v, phi_dot, q2_dot..q8_dot]``.
    cost : float
        Open-loop expected cost of ``u`` (tracking along the mean path + control + ``cH`` + the
        constant variance term ``H(H+1)/2 Tr(Q D Sigma D')``).
    active : bool
        True if any constraint (velocity box or joint limit) is active at ``u`` (slack below
        :data:`ACTIVE_TOL`).
    status : str
        ``"optimal"`` on success, otherwise ``"<solver>: <reason>"``; ``u`` is then not to be
        trusted.
    """

    u: np.ndarray
    cost: float
    active: bool
    status: str


# ---------------------------------------------------------------------------- helpers
def mean_error_path(B: np.ndarray, d: np.ndarray, e0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Mean error path ``e(k+1) = e(k) + B u(k) + d(k)``.

    Parameters
    ----------
    B : (6, 9) or (H, 6, 9) ndarray
        One input matrix for every step, or ``B(k)`` per step.
    d : (H, 6) ndarray
    e0 : (6,) ndarray
    u : (H, 9) ndarray

    Returns
    -------
    e : (H+1, 6) ndarray
    """
    B = np.asarray(B, dtype=float)
    u = np.asarray(u, dtype=float)
    Bu = np.einsum("kij,kj->ki", B, u) if B.ndim == 3 else u @ B.T
    steps = Bu + np.asarray(d, dtype=float)
    e = np.empty((steps.shape[0] + 1, NPOSE))
    e[0] = e0
    e[1:] = e0 + np.cumsum(steps, axis=0)
    return e


def variance_cost(H: int, weights: CostWeights, dist: Disturbance) -> float:
    """Constant part of the open-loop expected cost, ``sum_{k=0}^{H} k Tr(Q D Sigma D')``.

    Parameters
    ----------
    H : int >= 1
    weights : CostWeights
    dist : Disturbance

    Returns
    -------
    float
        ``H (H + 1) / 2 * Tr(Q D Sigma D')``.
    """
    H = check_horizon(H)
    DSD = dist.D @ dist.Sigma @ dist.D.T
    return 0.5 * H * (H + 1) * float(np.sum(weights.Q * DSD))


def open_loop_cost(
    B: np.ndarray,
    d: np.ndarray,
    e0: np.ndarray,
    u: np.ndarray,
    weights: CostWeights,
    dist: Disturbance,
    cH: float = 0.0,
) -> float:
    """Open-loop expected cost of an input sequence (the objective of :func:`solve_constrained`).

    Parameters
    ----------
    B : (6, 9) or (H, 6, 9) ndarray
    d : (H, 6) ndarray
        Mean increments from :func:`services.planner.riccati.increments`.
    e0 : (6,) ndarray
    u : (H, 9) ndarray
    weights : CostWeights
    dist : Disturbance
    cH : float

    Returns
    -------
    float
        ``sum_{k=0}^{H} |e(k)|_Q^2 + sum_k |u(k)|_R^2 + cH + H(H+1)/2 Tr(Q D Sigma D')`` with
        ``e`` the mean error path.
    """
    d = check_array("d", d, (None, NPOSE))
    H = check_horizon(d.shape[0])
    B = _check_B(B, H)
    e0 = check_array("e0", e0, (NPOSE,))
    u = check_array("u", u, (H, NU))
    e = mean_error_path(B, d, e0, u)
    Q, R = weights.Q, weights.R
    track = float(np.einsum("ki,ij,kj->", e, Q, e))
    ctrl = float(np.einsum("ki,ij,kj->", u, R, u))
    return track + ctrl + float(cH) + variance_cost(H, weights, dist)


def joint_path(theta_bar: np.ndarray, u: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Joint positions over the horizon, ``theta(k) = theta_bar + dt sum_{j<k} u[1:](j)``.

    Parameters
    ----------
    theta_bar : (8,) ndarray
    u : (H, 9) ndarray
    dt : float

    Returns
    -------
    theta : (H+1, 8) ndarray
        ``theta[0] = theta_bar``.
    """
    theta_bar = check_array("theta_bar", theta_bar, (NTHETA,))
    u = check_array("u", u, (None, NU))
    out = np.empty((u.shape[0] + 1, NTHETA))
    out[0] = theta_bar
    out[1:] = theta_bar + dt * np.cumsum(u[:, 1:], axis=0)
    return out


def _check_B(B, H: int) -> np.ndarray:
    """B : (6, 9) or (H, 6, 9), checked."""
    B = np.asarray(B, dtype=float)
    if B.ndim == 3:
        return check_array("B", B, (H, NPOSE, NU))
    return check_array("B", B, (NPOSE, NU))


def _condensed(B: np.ndarray, d: np.ndarray, e0: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hessian (9H, 9H) and gradient (9H,) of the objective ``0.5 x'Hx + g'x + const`` in
    ``x = vec(u)`` (row-major: ``x[9j:9j+9] = u(j)``).

    Mean path ``e(k) = c(k) + sum_{j<k} B(j) u(j)``, ``c(k) = e0 + sum_{j<k} d(j)``. B : (6, 9)
    (constant, the closed form below) or (H, 6, 9) (``G`` (6H, 9H) built block by block).
    """
    H = d.shape[0]
    c = np.empty((H + 1, NPOSE))
    c[0] = e0
    c[1:] = e0 + np.cumsum(d, axis=0)
    if B.ndim == 2:
        BQB = B.T @ Q @ B
        idx = np.arange(H)
        weight = H - np.maximum.outer(idx, idx)  # number of k > max(i, j)
        # 2 kron(weight, BQB) + 2 kron(I_H, R): the same products and sums without np.kron's
        # general machinery (equal to the bit, tests/test_riccati.py)
        Hm = 2.0 * (weight[:, None, :, None] * BQB[None, :, None, :]).reshape(H * NU, H * NU)
        for j in range(H):
            Hm[j * NU:(j + 1) * NU, j * NU:(j + 1) * NU] += 2.0 * R
        tail = np.cumsum(c[::-1], axis=0)[::-1]  # tail[j] = sum_{k >= j} c(k)
        g = 2.0 * (tail[1:] @ Q @ B).reshape(-1)  # g_j = 2 B'Q sum_{k > j} c(k)
        return Hm, g
    G = np.zeros((H, NPOSE, H, NU))  # G[k-1, :, j, :] = B(j) for j < k: e(k) = c(k) + G[k-1] x
    for k in range(1, H + 1):
        G[k - 1, :, :k, :] = B[:k].transpose(1, 0, 2)
    G = G.reshape(H * NPOSE, H * NU)
    QG = np.einsum("ij,kjn->kin", Q, G.reshape(H, NPOSE, H * NU)).reshape(H * NPOSE, H * NU)
    Hm = 2.0 * G.T @ QG + 2.0 * np.kron(np.eye(H), R)
    g = 2.0 * QG.T @ c[1:].reshape(-1)
    return Hm, g


@lru_cache(maxsize=16)
def _joint_rows(H: int, bidx: tuple[int, ...], dt: float) -> np.ndarray:
    """(H nb, 9H) rows ``dt sum_{j<k} u[1 + i](j)`` for k = 1..H and the bounded joints ``bidx``."""
    nb = len(bidx)
    A = np.zeros((H, nb, H, NU))
    for r, i in enumerate(bidx):
        for k in range(1, H + 1):
            A[k - 1, r, :k, 1 + i] = dt
    A = A.reshape(H * nb, H * NU)
    A.flags.writeable = False
    return A


@lru_cache(maxsize=64)
def _conic(solver: str, n: int, m: int) -> ca.Function:
    """A casadi conic solver for a dense QP with ``n`` variables and ``m`` linear rows."""
    import casadi as ca

    plugin, options = SOLVERS[solver]
    opts = dict(options, error_on_fail=False)
    return ca.conic(f"darc_qp_{plugin}_{n}_{m}", plugin, {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(m, n)}, opts)


def _solve(solver: str, Hm, g, A, lba, uba, lbx, ubx) -> tuple[np.ndarray, str]:
    """x (n,) minimising ``0.5 x'Hm x + g'x`` s.t. ``lbx <= x <= ubx``, ``lba <= A x <= uba``, and
    the status (:func:`_status`)."""
    if solver == "daqp":  # simple bounds first, then the rows (daqp.solve's convention); A is
        # copied because daqp needs a writable buffer and the cached joint rows are read-only
        x, _, flag, _ = daqp.solve(Hm, g, np.array(A, dtype=float), np.concatenate([ubx, uba]),
                                   np.concatenate([lbx, lba]))
        return np.asarray(x, dtype=float), _status("daqp", {"success": flag == 1, "return_status": flag})
    qp = _conic(solver, len(g), A.shape[0])
    res = qp(h=Hm, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
    return np.array(res["x"], dtype=float).reshape(-1), _status(solver, qp.stats())


def _status(solver: str, stats: dict) -> str:
    if stats.get("success", False):
        return "optimal"
    raw = stats.get("return_status")
    if solver in ("daqp", "casadi-daqp"):
        try:
            raw = _DAQP_STATUS.get(int(raw), raw)
        except (TypeError, ValueError):
            pass
    return f"{solver}: {raw}"


def _check_limits(limits, theta_bar: np.ndarray):
    for attr in ("lower", "upper", "continuous"):
        if not hasattr(limits, attr):
            raise DarcValueError(f"limits: expected a RobotLimits with lower, upper, continuous but found {type(limits).__name__} without {attr!r}")
    lower = check_array("limits.lower", limits.lower, (NTHETA,))
    upper = check_array("limits.upper", limits.upper, (NTHETA,))
    continuous = np.asarray(limits.continuous, dtype=bool)
    if continuous.shape != (NTHETA,):
        raise DarcValueError(f"limits.continuous: expected shape ({NTHETA},) but found {continuous.shape}")
    bounded = ~continuous
    bounded[0] = False  # phi: relative to the current heading, never bounded here
    if np.any(lower[bounded] > upper[bounded]):
        i = int(np.flatnonzero(bounded & (lower > upper))[0])
        raise DarcValueError(f"limits: expected lower <= upper but found lower[{i}] = {lower[i]} > upper[{i}] = {upper[i]}")
    out = bounded & ((theta_bar < lower) | (theta_bar > upper))
    if np.any(out):
        i = int(np.flatnonzero(out)[0])
        raise DarcValueError(
            f"theta_bar: expected bounded joints within [lower, upper] but found theta_bar[{i}] = {theta_bar[i]} "
            f"outside [{lower[i]}, {upper[i]}]"
        )
    return lower, upper, np.flatnonzero(bounded)


# ---------------------------------------------------------------------------- solve
def solve_constrained(
    B: np.ndarray,
    d: np.ndarray,
    e0: np.ndarray,
    weights: CostWeights,
    dist: Disturbance,
    cH: float = 0.0,
    u_max: np.ndarray | None = None,
    theta_bar: np.ndarray | None = None,
    limits=None,
    dt: float = 0.1,
    solver: str = "daqp",
    u_offset: np.ndarray | None = None,
    with_cost: bool = True,
) -> ConstrainedSolution:
    """Minimise the open-loop expected cost of problem (5) for one candidate under limits.

    Parameters
    ----------
    B : (6, 9) or (H, 6, 9) ndarray
        Input matrix ``B(theta_bar)`` (:func:`services.planner.riccati.input_matrix`), or one
        per step ``B(k)`` (linearised along the predicted joint path).
    d : (H, 6) ndarray
        Mean increments ``r~(k) - r~(k+1) - D alpha`` (:func:`services.planner.riccati.increments`).
    e0 : (6,) ndarray
        Initial tracking error.
    weights : CostWeights
        Q (6, 6) and R (9, 9); kappa and w_theta enter only through ``cH``.
    dist : Disturbance
        ``alpha`` is already in ``d``; ``Sigma`` and ``D`` give the constant variance term.
    cH : float
        Terminal constant ``c(H)`` (pose-optimisation and joint-limit penalty), added to cost.
    u_max : (9,) ndarray, optional
        Velocity box ``|u_i(k)| <= u_max_i`` (> 0, ``inf`` allowed). None: no box.
    theta_bar : (8,) ndarray, optional
        Candidate configuration at k = 0; with ``limits``, enables the joint-position limits.
    limits : RobotLimits, optional
        Needs ``lower``, ``upper`` (8,) and ``continuous`` (8,) bool; continuous joints and
        phi are skipped. Give both ``theta_bar`` and ``limits`` or neither.
    dt : float
        Control period (s) used to integrate joint positions.
    solver : {"daqp", "casadi-daqp", "qpoases"}
        DAQP through its own binding (default), or a CasADi conic plugin (all exact active-set).
    u_offset : (H, 9) ndarray, optional
        Known velocity added to every input (the pose transition): the box bounds
        ``u + u_offset`` and the joint path integrates ``u + u_offset``; ``u`` is what is solved
        for (the tracking part). None: zero.
    with_cost : bool
        Compute ``cost`` (False: ``cost`` is nan; the planner's control path uses ``u`` alone).

    Returns
    -------
    ConstrainedSolution
        ``u`` (H, 9), ``cost`` (open-loop expected cost, see the module notes on why it exceeds
        the Riccati ``J_star`` when Sigma != 0), ``active``, ``status``.

    Raises
    ------
    ValueError
        (:class:`~services.domain.errors.DarcValueError`) naming the argument on bad shapes,
        non-finite values, ``u_max <= 0``, ``dt <= 0``, ``theta_bar`` outside its limits, or
        only one of ``theta_bar`` / ``limits`` given.
    """
    if solver not in SOLVERS:
        raise DarcValueError(f"solver: expected one of {sorted(SOLVERS)} but found {solver!r}")
    if not isinstance(weights, CostWeights):
        raise DarcValueError(f"weights: expected a CostWeights but found {type(weights).__name__}")
    if not isinstance(dist, Disturbance):
        raise DarcValueError(f"dist: expected a Disturbance but found {type(dist).__name__}")
    d = check_array("d", d, (None, NPOSE))
    H = check_horizon(d.shape[0])
    B = _check_B(B, H)
    e0 = check_array("e0", e0, (NPOSE,))
    cH = float(check_array("cH", cH, ()))
    off = np.zeros((H, NU)) if u_offset is None else check_array("u_offset", u_offset, (H, NU))
    dt_ = float(check_array("dt", dt, ()))
    if dt_ <= 0:
        raise DarcValueError(f"dt: expected a value > 0 but found {dt_}")
    n = H * NU
    Q, R = weights.Q, weights.R

    Hm, g = _condensed(B, d, e0, Q, R)

    # ---- bounds
    if u_max is None:
        lbx = np.full(n, -np.inf)
        ubx = np.full(n, np.inf)
        umax = None
    else:
        umax = check_array("u_max", u_max, (NU,), finite=False)
        if np.any(np.isnan(umax)) or np.any(umax <= 0):
            raise DarcValueError(f"u_max: expected values > 0 (inf allowed) but found {umax}")
        ubx = np.tile(umax, H) - off.reshape(-1)
        lbx = -np.tile(umax, H) - off.reshape(-1)
        if np.any(lbx > ubx):
            raise DarcValueError(f"u_offset: expected |u_offset| <= u_max but found max |u_offset| / u_max = "
                                 f"{np.max(np.abs(off) / umax):.4g}")

    # ---- joint-position rows
    if (theta_bar is None) != (limits is None):
        missing = "limits" if limits is None else "theta_bar"
        raise DarcValueError(f"{missing}: expected theta_bar and limits given together but found {missing} = None")
    if theta_bar is not None:
        th = check_array("theta_bar", theta_bar, (NTHETA,))
        lower, upper, bidx = _check_limits(limits, th)
        A = _joint_rows(H, tuple(int(i) for i in bidx), dt_)
        drift = dt_ * np.cumsum(off[:, 1:], axis=0)[:, bidx].reshape(-1)  # the offset's own joint motion
        lba = np.tile(lower[bidx] - th[bidx], H) - drift
        uba = np.tile(upper[bidx] - th[bidx], H) - drift
    else:
        th, bidx = None, np.empty(0, dtype=int)
        A = np.zeros((0, n))
        lba = uba = np.zeros(0)

    x, status = _solve(solver, Hm, g, A, lba, uba, lbx, ubx)
    u = x.reshape(H, NU)

    active = False
    if umax is not None:
        fin = np.isfinite(ubx)
        active |= bool((x[fin] >= ubx[fin] - ACTIVE_TOL).any() or (x[fin] <= lbx[fin] + ACTIVE_TOL).any())
    if A.shape[0]:
        Ax = A @ x
        active |= bool((Ax - lba <= ACTIVE_TOL).any() or (uba - Ax <= ACTIVE_TOL).any())
    cost = open_loop_cost(B, d, e0, u, weights, dist, cH) if with_cost and np.all(np.isfinite(u)) else float("nan")
    return ConstrainedSolution(u=u, cost=cost, active=active, status=status)
