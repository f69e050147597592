r"""Disturbance-aware Riccati recursion (Theorem 1 of the DARC paper), exact expected cost.

Error dynamics (6) for one candidate with input matrix ``B = B(theta_bar)`` (6, 9):

.. math::  e(k+1) = e(k) + B u(k) + \tilde r(k) - \tilde r(k+1) - D \omega(k+1),
           \quad \omega \sim \mathcal N(\alpha, \Sigma)

Cost-to-go (7): :math:`J^*(e, k) = e^\top P(k) e + 2 e^\top q(k) + c(k)`. With
:math:`d = \tilde r(k) - \tilde r(k+1) - D\alpha`, :math:`P = P(k+1)`, :math:`M = R + B^\top P B`
and :math:`W = B M^{-1} B^\top`:

.. math::
    P(k) &= Q + P - P W P                                   \quad (8a)\\
    q(k) &= (I - P W)(P d + q(k+1))                         \quad (8b)\\
    c(k) &= c(k+1) + d^\top P d + 2 d^\top q(k+1) + \mathrm{Tr}(\Sigma D^\top P D)
            - \|P d + q(k+1)\|^2_{W}                         \quad \text{(exact, DESIGN decision 1)}\\
    u^*(k) &= -M^{-1} B^\top (P (e(k) + d) + q(k+1))        \quad (9)

with :math:`P(H) = Q`, :math:`q(H) = 0`, :math:`c(H) = \kappa\|\bar\theta - \theta_0\|^2 +
w_\theta \exp(-\|\theta^{lim} - \bar\theta\|^2)`.

The paper's printed (8c) replaces :math:`d^\top P d` by
:math:`\|\tilde r(k) - \tilde r(k+1)\|_P^2 - 2 d^\top P D\alpha`, which equals the exact term plus
:math:`\alpha^\top D^\top P D \alpha`; it is kept as ``c_form="paper"`` for the regression test
that shows it disagrees with Monte Carlo when alpha != 0.

Three evaluators of the same recursion are provided and agree to 1e-9 (tests):

* :func:`solve_reference` — one candidate, the formulas above literally (9 x 9 solves);
  also returns P, q, c for every k and the open-loop expected u*(0:H-1).
* :func:`evaluate_numpy` — all candidates at once, batched numpy.
* :func:`evaluate_compiled` — all candidates at once, a numba kernel using the push-through
  identity :math:`W = G (I + P G)^{-1}`, :math:`G = B R^{-1} B^\top` (6 x 6 solves instead of
  9 x 9), no allocation inside the loop. The default (fastest by ``darc bench planner``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from services.domain.errors import DarcValueError, check_array, check_spd
from services.domain.cost import CostWeights, pose_error
from services.domain.human import D_DEFAULT, Disturbance
from services.domain.jit import njit
from services.domain.robot import NPOSE, NU, wrap_angle

__all__ = ["CostWeights", "Disturbance", "D_DEFAULT", "pose_error"]  # re-exported: the recursion's inputs


def check_horizon(H: int) -> int:
    if not isinstance(H, (int, np.integer)) or isinstance(H, bool) or H < 1:
        raise DarcValueError(f"H: expected an integer >= 1 but found {H!r}")
    return int(H)


def increments(r_tilde: np.ndarray, dist: Disturbance) -> np.ndarray:
    """``d(k) = r~(k) - r~(k+1) - D alpha`` for k = 0..H-1, orientation differences wrapped.

    r_tilde : (H+1, 6) -> d : (H, 6).
    """
    r = check_array("r_tilde", r_tilde, (None, NPOSE))
    if r.shape[0] < 2:
        raise DarcValueError(f"r_tilde: expected shape (H+1, 6) with H >= 1 but found {r.shape}")
    return increments_unchecked(r, dist.D @ dist.alpha)


def increments_unchecked(r: np.ndarray, Dalpha: np.ndarray) -> np.ndarray:
    """:func:`increments` of a checked r (H+1, 6), H >= 1, with ``Dalpha = D alpha`` (6,) taken
    once by the caller (the planner) -> d : (H, 6)."""
    diff = r[:-1] - r[1:]
    diff[:, 3:] = wrap_angle(diff[:, 3:])
    return diff - Dalpha


def input_matrix(phi: np.ndarray, J: np.ndarray, dt: float) -> np.ndarray:
    """B(theta) per eq. (4) and DESIGN decision 3.

    phi : (N,) heading, J : (N, 6, 8) -> B : (N, 6, 9),
    ``B = dt [[cos phi, sin phi, 0, 0, 0, 0]' | J]``.
    """
    J = np.asarray(J, dtype=float)
    phi = np.asarray(phi, dtype=float).reshape(-1)
    B = np.zeros((J.shape[0], NPOSE, NU))
    B[:, 0, 0] = np.cos(phi)
    B[:, 1, 0] = np.sin(phi)
    B[:, :, 1:] = J
    return dt * B


# ---------------------------------------------------------------------------- reference
class RiccatiSolution(NamedTuple):
    """Solution for one candidate.

    P : (H+1, 6, 6), q : (H+1, 6), c : (H+1,)  the cost-to-go coefficients for k = 0..H.
    J_star : float  ``e0' P(0) e0 + 2 e0' q(0) + c(0)``.
    u : (H, 9)  u*(0:H-1) along the expected error path ``e(k+1) = e + B u + d``.
    e : (H+1, 6) that expected error path.
    """

    P: np.ndarray
    q: np.ndarray
    c: np.ndarray
    J_star: float
    u: np.ndarray
    e: np.ndarray


def solve_reference(
    B: np.ndarray,
    d: np.ndarray,
    e0: np.ndarray,
    weights: CostWeights,
    dist: Disturbance,
    cH: float = 0.0,
    c_form: str = "exact",
) -> RiccatiSolution:
    """Theorem 1 for one candidate, written as in the paper (M solved directly).

    B : (6, 9), d : (H, 6) from :func:`increments`, e0 : (6,), cH : terminal c(H).
    ``c_form`` is ``"exact"`` (DESIGN decision 1) or ``"paper"`` (printed (8c)).
    """
    if c_form not in ("exact", "paper"):
        raise DarcValueError(f"c_form: expected 'exact' or 'paper' but found {c_form!r}")
    B = check_array("B", B, (NPOSE, NU))
    d = check_array("d", d, (None, NPOSE))
    e0 = check_array("e0", e0, (NPOSE,))
    H = check_horizon(d.shape[0])
    Q, R = weights.Q, weights.R
    Da = dist.D @ dist.alpha
    DSD = dist.D @ dist.Sigma @ dist.D.T
    P = np.empty((H + 1, NPOSE, NPOSE))
    q = np.empty((H + 1, NPOSE))
    c = np.empty(H + 1)
    P[H], q[H], c[H] = Q, 0.0, cH
    for k in range(H - 1, -1, -1):
        Pn, qn = P[k + 1], q[k + 1]
        M = R + B.T @ Pn @ B
        W = B @ np.linalg.solve(M, B.T)
        v = Pn @ d[k] + qn
        P[k] = Q + Pn - Pn @ W @ Pn
        P[k] = 0.5 * (P[k] + P[k].T)
        q[k] = v - Pn @ W @ v
        trace = float(np.sum(Pn * DSD))
        if c_form == "exact":
            head = d[k] @ Pn @ d[k] + 2.0 * d[k] @ qn
        else:  # the paper's (8c) as printed
            delta = d[k] + Da
            head = delta @ Pn @ delta + 2.0 * d[k] @ (Pn @ (-Da) + qn)
        c[k] = c[k + 1] + head + trace - v @ W @ v
    J_star = float(e0 @ P[0] @ e0 + 2.0 * e0 @ q[0] + c[0])
    u = np.empty((H, NU))
    e = np.empty((H + 1, NPOSE))
    e[0] = e0
    for k in range(H):
        M = R + B.T @ P[k + 1] @ B
        u[k] = -np.linalg.solve(M, B.T @ (P[k + 1] @ (e[k] + d[k]) + q[k + 1]))
        e[k + 1] = e[k] + B @ u[k] + d[k]
    return RiccatiSolution(P, q, c, J_star, u, e)


def rollout_varying(B: np.ndarray, d: np.ndarray, e0: np.ndarray, weights: CostWeights) -> tuple[np.ndarray, np.ndarray]:
    """u*(0:H-1) and the expected error path with one input matrix per step.

    B : (H, 6, 9) ``B(k)`` (linearised along the predicted joint path), d : (H, 6), e0 : (6,)
    -> (u (H, 9), e (H+1, 6)). The recursion (8a), (8b) and law (9) with ``B(k)`` in step k;
    with every ``B(k)`` equal it is :func:`solve_reference` ``.u`` and ``.e`` (P, q do not
    depend on Sigma, so the disturbance is not needed).
    """
    d = check_array("d", d, (None, NPOSE))
    H = check_horizon(d.shape[0])
    B = check_array("B", B, (H, NPOSE, NU))
    e0 = check_array("e0", e0, (NPOSE,))
    Q, R = weights.Q, weights.R
    P = np.empty((H + 1, NPOSE, NPOSE))
    q = np.empty((H + 1, NPOSE))
    P[H], q[H] = Q, 0.0
    for k in range(H - 1, -1, -1):
        Pn, qn, Bk = P[k + 1], q[k + 1], B[k]
        W = Bk @ np.linalg.solve(R + Bk.T @ Pn @ Bk, Bk.T)
        v = Pn @ d[k] + qn
        P[k] = Q + Pn - Pn @ W @ Pn
        P[k] = 0.5 * (P[k] + P[k].T)
        q[k] = v - Pn @ W @ v
    u = np.empty((H, NU))
    e = np.empty((H + 1, NPOSE))
    e[0] = e0
    for k in range(H):
        u[k] = control_law(B[k], P[k + 1], q[k + 1], e[k], d[k], R)
        e[k + 1] = e[k] + B[k] @ u[k] + d[k]
    return u, e


def control_law(B, P_next, q_next, e, d, R) -> np.ndarray:
    """u*(k) per eq. (9): B (6, 9), P_next (6, 6), q_next (6,), e, d (6,), R (9, 9) -> (9,)."""
    M = R + B.T @ P_next @ B
    return -np.linalg.solve(M, B.T @ (P_next @ (e + d) + q_next))


# ---------------------------------------------------------------------------- batched
def _check_batch(B, e0, cH):
    B = check_array("B", B, (None, NPOSE, NU))
    N = B.shape[0]
    if N < 1:
        raise DarcValueError("B: expected at least one candidate but found shape (0, 6, 9)")
    e0 = np.asarray(e0, dtype=float)
    e0 = check_array("e0", np.broadcast_to(e0, (N, NPOSE)) if e0.shape == (NPOSE,) else e0, (N, NPOSE))
    cH = np.asarray(cH, dtype=float)
    cH = check_array("cH", np.broadcast_to(cH, (N,)) if cH.ndim == 0 else cH, (N,))
    return B, np.ascontiguousarray(e0), np.ascontiguousarray(cH)


def evaluate_numpy(B, d, e0, weights: CostWeights, dist: Disturbance, cH=0.0) -> np.ndarray:
    """J* for every candidate with batched numpy. B : (N, 6, 9), or (N, H, 6, 9) for one
    ``B(k)`` per step; e0 : (N, 6) or (6,), cH : (N,) or scalar -> J* : (N,)."""
    d = check_array("d", d, (None, NPOSE))
    H = check_horizon(d.shape[0])
    Bv = np.asarray(B, dtype=float)
    if Bv.ndim == 4:
        Bv = check_array("B", Bv, (None, H, NPOSE, NU))
        _, e0, cH = _check_batch(Bv[:, 0], e0, cH)
    else:
        Bv, e0, cH = _check_batch(Bv, e0, cH)
    Q, R = weights.Q, weights.R
    DSD = dist.D @ dist.Sigma @ dist.D.T
    N = Bv.shape[0]
    P = np.broadcast_to(Q, (N, NPOSE, NPOSE)).copy()
    q = np.zeros((N, NPOSE))
    c = cH.copy()
    for k in range(H - 1, -1, -1):
        B = Bv[:, k] if Bv.ndim == 4 else Bv
        Bt = B.transpose(0, 2, 1)
        M = R + Bt @ P @ B
        W = B @ np.linalg.solve(M, Bt)
        v = P @ d[k] + q
        PW = P @ W
        c = c + (P @ d[k]) @ d[k] + 2.0 * q @ d[k] + np.einsum("nij,ij->n", P, DSD) - np.einsum("ni,nij,nj->n", v, W, v)
        q = v - np.einsum("nij,nj->ni", PW, v)
        P = Q + P - PW @ P
        P = 0.5 * (P + P.transpose(0, 2, 1))
    return np.einsum("ni,nij,nj->n", e0, P, e0) + 2.0 * np.einsum("ni,ni->n", e0, q) + c


@njit(cache=True, nogil=True)
def _gauss_jordan(A):  # pragma: no cover - compiled
    """In place: A = [S | X] (6, 6 + m) -> [I | S^-1 X], partial pivoting."""
    n, w = 6, A.shape[1]
    for col in range(n):
        piv = col
        best = abs(A[col, col])
        for r in range(col + 1, n):
            if abs(A[r, col]) > best:
                best = abs(A[r, col])
                piv = r
        if piv != col:
            for j in range(w):
                t = A[col, j]
                A[col, j] = A[piv, j]
                A[piv, j] = t
        inv = 1.0 / A[col, col]
        for j in range(col, w):
            A[col, j] *= inv
        for r in range(n):
            if r != col:
                f = A[r, col]
                if f != 0.0:
                    for j in range(col, w):
                        A[r, j] -= f * A[col, j]


@njit(cache=True, nogil=True)
def _rollout(B, Rinv, Q, d, e0, u_out, e_out):  # pragma: no cover - compiled
    """u*(0:H-1) of eq. (9) along the expected path for one candidate.

    B (6, 9), Rinv (9, 9), Q (6, 6), d (H, 6), e0 (6,) -> u_out (H, 9), e_out (H+1, 6).
    Backward: P(k) = Q + (I + P G)^-1 P, q(k) = (I + P G)^-1 (P d + q); forward:
    u*(k) = -R^-1 B' (I + P G)^-1 (P (e + d) + q) with P, q at k+1 (push-through of M^-1 B').
    """
    H = d.shape[0]
    G = np.zeros((6, 6))
    BRi = np.zeros((6, 9))
    for i in range(6):
        for j in range(9):
            for l in range(9):
                BRi[i, j] += B[i, l] * Rinv[l, j]
    for i in range(6):
        for j in range(6):
            for l in range(9):
                G[i, j] += BRi[i, l] * B[j, l]
    P = np.empty((H + 1, 6, 6))
    q = np.zeros((H + 1, 6))
    P[H] = Q
    A = np.empty((6, 13))
    for k in range(H - 1, -1, -1):
        Pn = P[k + 1]
        for i in range(6):
            s = 0.0
            for j in range(6):
                s += Pn[i, j] * d[k, j]
                acc = 0.0
                for l in range(6):
                    acc += Pn[i, l] * G[l, j]
                A[i, j] = acc + (1.0 if i == j else 0.0)
                A[i, 6 + j] = Pn[i, j]
            A[i, 12] = s + q[k + 1, i]
        _gauss_jordan(A)
        for i in range(6):
            q[k, i] = A[i, 12]
            for j in range(6):
                P[k, i, j] = Q[i, j] + 0.5 * (A[i, 6 + j] + A[j, 6 + i])
    A7 = np.empty((6, 7))
    e_out[0] = e0
    for k in range(H):
        Pn = P[k + 1]
        for i in range(6):
            s = 0.0
            for j in range(6):
                s += Pn[i, j] * (e_out[k, j] + d[k, j])
                acc = 0.0
                for l in range(6):
                    acc += Pn[i, l] * G[l, j]
                A7[i, j] = acc + (1.0 if i == j else 0.0)
            A7[i, 6] = s + q[k + 1, i]
        _gauss_jordan(A7)
        for j in range(9):
            s = 0.0
            for i in range(6):
                s += BRi[i, j] * A7[i, 6]
            u_out[k, j] = -s
        for i in range(6):
            s = e_out[k, i] + d[k, i]
            for j in range(9):
                s += B[i, j] * u_out[k, j]
            e_out[k + 1, i] = s


def rollout_compiled(B, d, e0, weights: CostWeights, Rinv=None):
    """Compiled u*(0:H-1) and expected error path for one candidate (equals
    :func:`solve_reference` ``.u`` and ``.e``). B (6, 9), d (H, 6), e0 (6,) -> (u (H, 9), e (H+1, 6))."""
    B = check_array("B", B, (NPOSE, NU))
    d = np.ascontiguousarray(check_array("d", d, (None, NPOSE)))
    e0 = check_array("e0", e0, (NPOSE,))
    H = check_horizon(d.shape[0])
    Rinv = np.linalg.inv(weights.R) if Rinv is None else check_array("Rinv", Rinv, (NU, NU))
    return rollout_unchecked(B, d, e0, np.ascontiguousarray(Rinv), np.ascontiguousarray(weights.Q))


def rollout_unchecked(B, d, e0, Rinv, Q):
    """:func:`rollout_compiled` on inputs already checked (float64, C-contiguous, the shapes
    there; Rinv (9, 9), Q (6, 6)): the planner's tracking step, which builds them itself."""
    u = np.empty((d.shape[0], NU))
    e = np.empty((d.shape[0] + 1, NPOSE))
    _rollout(B, Rinv, Q, d, e0, u, e)
    return u, e


@njit(cache=True, nogil=True)
def _kernel(B, Rinv, Q, d, DSD, e0, cH, J_out, P0_out, q0_out):  # pragma: no cover - compiled
    N = B.shape[0]
    H = d.shape[0]
    G = np.empty((6, 6))
    BRi = np.empty((6, 9))
    P = np.empty((6, 6))
    Pn = np.empty((6, 6))
    A = np.empty((6, 13))  # [I + P G | P | v]
    q = np.empty(6)
    v = np.empty(6)
    Gv = np.empty(6)
    eye = True  # R^-1 = I (R = I9, the paper's): B R^-1 sums one B entry and exact zeros, i.e. B + 0.0
    for l in range(9):
        for j in range(9):
            if Rinv[l, j] != (1.0 if l == j else 0.0):
                eye = False
    for n in range(N):
        # G = B R^-1 B'
        for i in range(6):
            for j in range(9):
                if eye:
                    BRi[i, j] = B[n, i, j] + 0.0  # the sum below with Rinv = I and B finite: -0.0 comes out +0.0
                    continue
                s = 0.0
                for l in range(9):
                    s += B[n, i, l] * Rinv[l, j]
                BRi[i, j] = s
        for i in range(6):
            for j in range(i, 6):
                s = 0.0
                for l in range(9):
                    s += BRi[i, l] * B[n, j, l]
                G[i, j] = s
                G[j, i] = s
        for i in range(6):
            q[i] = 0.0
            for j in range(6):
                P[i, j] = Q[i, j]
        c = cH[n]
        for k in range(H - 1, -1, -1):
            # v = P d + q ; head terms
            dPd = 0.0
            dq = 0.0
            tr = 0.0
            for i in range(6):
                s = 0.0
                for j in range(6):
                    s += P[i, j] * d[k, j]
                    tr += P[i, j] * DSD[i, j]
                v[i] = s + q[i]
                dPd += d[k, i] * s
                dq += d[k, i] * q[i]
            # augmented system [I + P G | P | v]
            for i in range(6):
                for j in range(6):
                    s = 0.0
                    for l in range(6):
                        s += P[i, l] * G[l, j]
                    A[i, j] = s + (1.0 if i == j else 0.0)
                    A[i, 6 + j] = P[i, j]
                A[i, 12] = v[i]
            _gauss_jordan(A)  # -> [I | (I+PG)^-1 P | (I+PG)^-1 v]
            # v' W v = (G v)' (I + P G)^-1 v
            vWv = 0.0
            for i in range(6):
                s = 0.0
                for j in range(6):
                    s += G[i, j] * v[j]
                Gv[i] = s
            for i in range(6):
                vWv += Gv[i] * A[i, 12]
            c = c + dPd + 2.0 * dq + tr - vWv
            for i in range(6):
                q[i] = A[i, 12]
                for j in range(6):
                    Pn[i, j] = Q[i, j] + A[i, 6 + j]
            for i in range(6):
                for j in range(6):
                    P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
        ePe = 0.0
        eq = 0.0
        for i in range(6):
            s = 0.0
            for j in range(6):
                s += P[i, j] * e0[n, j]
            ePe += e0[n, i] * s
            eq += e0[n, i] * q[i]
            q0_out[n, i] = q[i]
            for j in range(6):
                P0_out[n, i, j] = P[i, j]
        J_out[n] = ePe + 2.0 * eq + c


def evaluate_compiled(B, d, e0, weights: CostWeights, dist: Disturbance, cH=0.0, Rinv=None) -> np.ndarray:
    """J* for every candidate with the compiled kernel. Same contract as :func:`evaluate_numpy`.

    ``Rinv`` may pass a precomputed ``R^-1`` (9, 9) to skip the inversion.
    """
    B, e0, cH = _check_batch(B, e0, cH)
    d = np.ascontiguousarray(check_array("d", d, (None, NPOSE)))
    check_horizon(d.shape[0])
    N = B.shape[0]
    if Rinv is None:
        Rinv = np.linalg.inv(weights.R)
    else:
        Rinv = check_array("Rinv", Rinv, (NU, NU))
    DSD = dist.D @ dist.Sigma @ dist.D.T
    J = np.empty(N)
    P0 = np.empty((N, NPOSE, NPOSE))
    q0 = np.empty((N, NPOSE))
    _kernel(np.ascontiguousarray(B), np.ascontiguousarray(Rinv), np.ascontiguousarray(weights.Q), d,
            np.ascontiguousarray(DSD), e0, cH, J, P0, q0)
    return J


EVALUATORS = {"compiled": evaluate_compiled, "numpy": evaluate_numpy}
