"""CVAE candidate generator (paper Section 5.1 selection), same protocol as
:class:`services.sampler.generators.NullSpaceGenerator`.

``generate(theta0, K, rng)``: condition on ``s = f(theta0)`` and ``theta0``; decode
``n_samples`` latent draws ``xi ~ N(0, I)`` in one batched forward pass; drop candidates that
violate a bounded joint's limits or whose pose MSE (mean over the 6 pose components, angles
wrapped) exceeds ``mse_tol``; keep the best K by ``|theta_hat - theta0|^2 + |f(theta_hat) - s|^2``;
optionally refine them onto the exact pose with damped least squares.

Continuous joints (phi and the roll joints, DESIGN decision 8) are wrapped into [-pi, pi] for
the network and the offset is added back, so candidates stay next to the given ``theta0``.

Speed (issue 17): a draw is a function of (theta0, K, seed) and stays so bit for bit. theta0
is checked once on entry; after that the draw calls no input checks: ``f(theta0)`` runs the
compiled chain (``FastFK.pose``, ``FetchModel.fk``'s values to the bit), the limit and pose filter
and the score are one compiled pass (:func:`_filter`, same arithmetic in the same order as the
numpy statements of :func:`filter_reference`), and the self-collision check is one batched
Pinocchio call. tests/test_sampler_speed.py compares each against the plain code.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from services.domain.errors import DarcValueError, check_array
from services.domain.jit import njit
from services.domain.robot import NTHETA, FetchModel, clip_bounded_1d, within_rows, wrap_angle, wrap_scalar
from services.domain.candidates import CandidateSet, seeded_normals
from services.domain.fastfk import FastDLS, FastFK, _dls, _fk
from services.sampler.collision import BROAD_MARGIN, SelfCollision, _proven_free
from services.sampler.cvae import CVAE, load_model


@njit(cache=True, nogil=True)
def _decoder_input(xi, s, theta0, s_mean, s_std, t_mean, t_std, h):  # pragma: no cover - compiled
    """h (n, latent + 14) float32 = [xi | (s - s_mean) / s_std | (theta0 - t_mean) / t_std]: the
    condition in float64, then every value rounded to float32 (numpy's concatenate + cast)."""
    m = xi.shape[1]
    for i in range(xi.shape[0]):
        for j in range(m):
            h[i, j] = xi[i, j]
        for j in range(6):
            h[i, m + j] = (s[j] - s_mean[j]) / s_std[j]
        for j in range(theta0.shape[0]):
            h[i, m + 6 + j] = (theta0[j] - t_mean[j]) / t_std[j]


@njit(cache=True, nogil=True)
def _bias_relu(h, b):  # pragma: no cover - compiled
    """h (n, m) float32 in place: ``h += b`` then ``np.maximum(h, 0)``: NaN kept, -0.0 and below
    give +0.0, as numpy's maximum does."""
    for i in range(h.shape[0]):
        for j in range(h.shape[1]):
            x = h[i, j] + b[j]
            h[i, j] = x if (x > 0.0 or x != x) else np.float32(0.0)


class NumpyDecoder:
    """The CVAE decoder's forward pass in numpy from the trained weights (34 -> 64 -> 128 -> 8,
    ReLU; float32 like the trained model), with the model's normalisation and residual output.
    At batch 100 it avoids torch's per-call overhead; equal to the torch decoder to float32
    precision (tested)."""

    def __init__(self, net: CVAE):
        lin = [m for m in net.decoder if isinstance(m, torch.nn.Linear)]
        if len(lin) != 3:
            raise ValueError(f"decoder: expected 3 linear layers but found {len(lin)}")
        self.W = [np.ascontiguousarray(l.weight.detach().float().numpy().T) for l in lin]
        self.b = [l.bias.detach().float().numpy().copy() for l in lin]
        g = lambda name: getattr(net, name).detach().double().numpy().copy()  # noqa: E731
        self.s_mean, self.s_std, self.t_mean, self.t_std = g("s_mean"), g("s_std"), g("theta_mean"), g("theta_std")
        self.residual, self.delta_scale = net.residual, float(net.delta_scale)

    def __call__(self, xi: np.ndarray, s: np.ndarray, theta0: np.ndarray) -> np.ndarray:
        """xi (n, latent), s (6,), theta0 (8,) -> theta_hat (n, 8)."""
        n = len(xi)
        h = np.empty((n, xi.shape[1] + len(s) + len(theta0)), dtype=np.float32)
        _decoder_input(xi, s, theta0, self.s_mean, self.s_std, self.t_mean, self.t_std, h)
        h = h @ self.W[0]
        _bias_relu(h, self.b[0])  # the elementwise steps compiled, the products numpy's (BLAS)
        h = h @ self.W[1]
        _bias_relu(h, self.b[1])
        out = (h @ self.W[2] + self.b[2]).astype(np.float64)
        if self.residual:
            return theta0 + self.delta_scale * out
        return self.t_mean + self.t_std * out

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "cvae" / "cvae.pt"

@njit(cache=True, nogil=True)
def _filter(cand, s, theta0, bounded, lo, hi, mse_tol, Rs, ps, ax, Ree, pee,
            th_out, err_out, score_out):  # pragma: no cover - compiled
    """The limit and pose filter of :meth:`CVAESampler.generate` in one pass (the numpy
    statements it replaces are in :func:`filter_reference`, equal to it bit for bit, tested).

    cand (N, 8) -> rows kept into th_out (N, 8), err_out (N, 6), score_out (N,), in order;
    returns (kept, dropped for limits or non-finite). Same arithmetic in the same order as
    numpy: ``wrap_angle`` is ``wrap_scalar`` (numpy's remainder), the 6-term sum is sequential
    and the 8-term sum is numpy's pairwise tree.
    """
    N = cand.shape[0]
    f = np.empty((N, 6))
    _fk(cand, Rs, ps, ax, Ree, pee, f)
    d = np.empty(8)
    n_lim = 0
    n = 0
    for i in range(N):
        ok = True
        for j in range(8):
            x = cand[i, j]
            if not np.isfinite(x) or (bounded[j] and not (x >= lo[j] and x <= hi[j])):
                ok = False
        if not ok:
            n_lim += 1
            continue
        for j in range(6):
            e = f[i, j] - s[j]
            err_out[n, j] = wrap_scalar(e) if j >= 3 else e
        sq = 0.0
        for j in range(6):
            sq += err_out[n, j] * err_out[n, j]
        if not sq / 6.0 <= mse_tol:
            continue
        for j in range(8):
            th_out[n, j] = cand[i, j]
            d[j] = (cand[i, j] - theta0[j]) * (cand[i, j] - theta0[j])
        score_out[n] = (((d[0] + d[1]) + (d[2] + d[3])) + ((d[4] + d[5]) + (d[6] + d[7]))) + sq
        n += 1
    return n, n_lim


@njit(cache=True, nogil=True)
def _refine_rows(cand, err, rows, refine, s, iters, lam2, Rs, ps, ax, Ree, pee, bounded, lo, hi,
                 screen, gRs, gps, gax, gj, gR, gp, gh, grad, pairs, margin,
                 th_out, err_out, ok_out, free_out):  # pragma: no cover - compiled
    """One batch of :meth:`CVAESampler.generate`'s best-first pass in one call: rows ``rows`` of
    cand (n, 8) / err (n, 6) into th_out / err_out (len(rows), ...), refined (``refine``) by the
    DLS kernel onto s (FastDLS's arithmetic), ok_out = within the limits (``within_rows``, tol 0; all
    True without refinement), free_out = proven free by the broad phase (``screen``; the chain
    gRs..gax, then the shapes, as :attr:`SelfCollision.broad`)."""
    for i in range(rows.shape[0]):
        th_out[i] = cand[rows[i]]
        err_out[i] = err[rows[i]]
        ok_out[i] = True
    if refine:
        _dls(th_out, s, iters, lam2, Rs, ps, ax, Ree, pee, err_out)
        within_rows(th_out, bounded, lo, hi, 0.0, ok_out)
    if screen:
        _proven_free(th_out, gRs, gps, gax, gj, gR, gp, gh, grad, pairs, margin, free_out)


@njit(cache=True, nogil=True)
def _limit_state(theta0, bounded, lo, hi, lo_tol, hi_tol):  # pragma: no cover - compiled
    """The first bounded joint of theta0 (8,) beyond [lo_tol, hi_tol], or -1; with none, the
    bounded joints clipped to [lo, hi] in place as np.clip does a finite value (``x > lo ? x : lo``,
    then ``x < hi ? x : hi``: a bound equal to x is taken, signed zeros included)."""
    for i in range(theta0.shape[0]):
        if bounded[i] and (theta0[i] < lo_tol[i] or theta0[i] > hi_tol[i]):
            return i
    clip_bounded_1d(theta0, bounded, lo, hi)
    return -1


@njit(cache=True, nogil=True)
def _unwrap_offset(theta0, cont, offset, th0w):  # pragma: no cover - compiled
    """offset (8,) = theta0 - wrap_angle(theta0) on the continuous joints (0 elsewhere) and
    th0w = theta0 - offset: the numpy statements of :meth:`CVAESampler.decode`, same arithmetic."""
    for i in range(theta0.shape[0]):
        offset[i] = theta0[i] - wrap_scalar(theta0[i]) if cont[i] else 0.0
        th0w[i] = theta0[i] - offset[i]


def filter_reference(sampler: "CVAESampler", cand: np.ndarray, s: np.ndarray, theta0: np.ndarray):
    """The numpy statements :func:`_filter` replaces (the reference): returns
    (cand (n, 8), err (n, 6), score (n,), n_lim)."""
    ok = np.all(np.isfinite(cand), axis=1) & sampler.model.within_limits(cand)
    n_lim = int(np.sum(~ok))
    cand = cand[ok]
    err = np.zeros((0, 6))
    if len(cand):
        err = sampler._fk(cand) - s
        err[:, 3:] = wrap_angle(err[:, 3:])
        mse = np.mean(err**2, axis=1)
        keep = mse <= sampler.mse_tol
        cand, err = cand[keep], err[keep]
    score = np.sum((cand - theta0) ** 2, axis=1) + np.sum(err**2, axis=1)
    return cand, err, score, n_lim


def _reach(m: FetchModel) -> tuple[np.ndarray, float]:
    """Shoulder position in Xi (at phi = 0 the shoulder pan axis is at the same xy for any
    heading up to rotation) and an upper bound of the arm's reach from it."""
    pm = m.model
    j_sh = pm.getJointId("shoulder_pan_joint")
    centre = np.asarray(pm.jointPlacements[j_sh].translation, dtype=float)
    reach = sum(float(np.linalg.norm(pm.jointPlacements[j].translation)) for j in range(j_sh + 1, pm.njoints))
    reach += float(np.linalg.norm(pm.frames[m.ee_frame].placement.translation))
    return centre, reach


LIMIT_TOLERANCE = 0.02
"""rad: a theta0 this far past a joint limit is a measured state (the physics plant's sag under
gravity, encoder noise), drawn around the limit; further out it is an error."""


class CVAESampler:
    """Candidate set from the trained CVAE.

    Parameters
    ----------
    model_path : path or CVAE, optional
        ``cvae.pt`` (or its directory), or a model instance; default ``models/cvae/cvae.pt``.
    fetch_model : FetchModel, optional
    n_samples : int   latent draws per call (paper: 100).
    k : int           default K when ``generate`` is given ``K=None`` (paper: 20).
    mse_tol : float   max pose MSE of a kept candidate (paper: 0.02).
    refine : bool     run ``dls_refine`` onto the exact pose on the kept candidates.
    refine_iters : int  DLS steps; on the paper's 'Given' configuration 3 steps leave max-abs
                        pose errors up to ~4e-6 over 20 candidates, 4 steps < 1e-9.
    engine : 'numpy' (default: numpy decoder + compiled batch FK for the filter) or 'torch'.
    self_collision : drop candidates whose primitive shapes collide (checked best-first until K
                     are found), and count them in the note and ``last_counts``.
    """

    def __init__(self, model_path=None, fetch_model: FetchModel | None = None, n_samples: int = 100,
                 k: int = 20, mse_tol: float = 0.02, refine: bool = False, refine_iters: int = 4,
                 engine: str = "numpy", self_collision: bool = True):
        if engine not in ("numpy", "torch"):
            raise DarcValueError(f"engine: expected 'numpy' or 'torch' but found {engine!r}")
        self.engine = engine
        if isinstance(model_path, CVAE):
            self.net = model_path.eval()
        else:
            self.net = load_model(model_path if model_path is not None else DEFAULT_MODEL)
        self.model = fetch_model or FetchModel()
        for name, v in (("n_samples", n_samples), ("k", k), ("refine_iters", refine_iters)):
            if not isinstance(v, (int, np.integer)) or v < (0 if name == "refine_iters" else 1):
                raise DarcValueError(f"{name}: expected a positive integer but found {v!r}")
        if not (np.isfinite(mse_tol) and mse_tol > 0):
            raise DarcValueError(f"mse_tol: expected a finite value > 0 but found {mse_tol!r}")
        self.n_samples, self.k, self.mse_tol = int(n_samples), int(k), float(mse_tol)
        self.refine, self.refine_iters = bool(refine), int(refine_iters)
        self._centre, self._reach = _reach(self.model)
        self._cont = self.model.limits.continuous
        self._np_decoder = NumpyDecoder(self.net) if engine == "numpy" else None
        self._collision = SelfCollision(self.model) if self_collision else None
        self.last_counts: dict = {}
        self._pose_fk = FastFK(self.model)
        self._fk = self._pose_fk if engine == "numpy" else self.model.fk
        lim = self.model.limits
        self._bounded = ~lim.continuous
        self._lo, self._hi = lim.lower.copy(), lim.upper.copy()
        self._lo_tol, self._hi_tol = lim.lower - LIMIT_TOLERANCE, lim.upper + LIMIT_TOLERANCE
        self._dls = FastDLS(self.model)
        Rs, ps, ax = self._dls.chain[:3]
        self._no_broad = (Rs, ps, ax, np.zeros(0, np.int64), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros(0), np.zeros((0, 2), np.int64))  # the broad phase's types, for no screening
        if engine == "numpy":
            self._filter(np.zeros((1, NTHETA)), np.zeros(6), np.zeros(NTHETA))  # compile / load the caches now
        self._refine_batch(np.zeros((1, NTHETA)), np.zeros((1, 6)), np.zeros(1, np.int64), np.zeros(6))
        _limit_state((self._lo + self._hi) / 2, self._bounded, self._lo, self._hi, self._lo_tol, self._hi_tol)
        _unwrap_offset(np.zeros(NTHETA), self._cont, np.empty(NTHETA), np.empty(NTHETA))

    # ------------------------------------------------------------------ checks
    def _check(self, theta0, K):
        theta0 = check_array("theta0", theta0, (NTHETA,))
        if K is None:
            K = self.k
        if not isinstance(K, (int, np.integer)) or K < 1:
            raise DarcValueError(f"K: expected an integer >= 1 but found {K!r}")
        if self.n_samples < K:
            raise DarcValueError(f"n_samples: expected >= K = {K} but found {self.n_samples}")
        # check_array made a copy: a measured state a hair past a limit (sag, encoder) is drawn
        # around the limit (clipped in place when no joint is further out)
        i = _limit_state(theta0, self._bounded, self._lo, self._hi, self._lo_tol, self._hi_tol)
        if i >= 0:
            raise DarcValueError(f"theta0: expected joint {i} within [{self._lo[i]:.4g}, {self._hi[i]:.4g}] "
                                 f"(+- {LIMIT_TOLERANCE} rad) but found {theta0[i]:.6g}")
        return theta0, int(K)

    def _filter(self, cand: np.ndarray, s: np.ndarray, theta0: np.ndarray):
        """Compiled limit + pose filter and score (:func:`_filter`): (cand (n, 8), err (n, 6),
        score (n,), n_lim)."""
        cand = np.ascontiguousarray(cand, dtype=np.float64)
        N = len(cand)
        th, err, score = np.empty((N, NTHETA)), np.empty((N, 6)), np.empty(N)
        fk = self._fk
        n, n_lim = _filter(cand, s, theta0, self._bounded, self._lo, self._hi, self.mse_tol,
                           fk.Rs, fk.ps, fk.ax, fk.Ree, fk.pee, th, err, score)
        return th[:n], err[:n], score[:n], int(n_lim)

    def _pose(self, theta0: np.ndarray) -> np.ndarray:
        """``FetchModel.fk(theta0)`` (8,) -> (6,) without its input checks (theta0 is checked by
        :meth:`_check`): the compiled chain's ``FastFK.pose``, equal to it bit for bit."""
        return self._pose_fk.pose(theta0)

    def _check_pose(self, s: np.ndarray, phi: float) -> None:
        # Shoulder centre rotates with the heading about z.
        c, sn = math.cos(phi), math.sin(phi)
        ctr = np.array([c * self._centre[0] - sn * self._centre[1], sn * self._centre[0] + c * self._centre[1],
                        self._centre[2]])
        x = s[:3] - ctr
        d = math.sqrt(x.dot(x))  # np.linalg.norm(x) of a vector, without its dispatch: equal bit for bit
        if d > self._reach + 1e-9:
            raise DarcValueError(
                f"s_target: expected a position within {self._reach:.4g} m of the shoulder but found {d:.4g} m")

    # ------------------------------------------------------------------ main
    def decode(self, theta0: np.ndarray, s: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """Raw CVAE samples (n, 8) for condition (s, theta0) from n latent draws of ``rng``;
        continuous joints unwrapped back next to ``theta0``."""
        return self.decode_latent(theta0, s, rng.standard_normal((n, self.net.latent)))

    def decode_latent(self, theta0: np.ndarray, s: np.ndarray, xi: np.ndarray) -> np.ndarray:
        """:meth:`decode` of the latent draws xi (n, latent)."""
        theta0 = np.ascontiguousarray(theta0, dtype=np.float64)
        offset, th0w = np.empty(NTHETA), np.empty(NTHETA)
        _unwrap_offset(theta0, self._cont, offset, th0w)
        if self._np_decoder is not None:
            return self._np_decoder(xi, s, th0w) + offset
        n = len(xi)
        xi = xi.astype(np.float32)
        prev = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.inference_mode():  # no autograd records (the same kernels as no_grad)
                out = self.net.decode(torch.from_numpy(xi),
                                      torch.tensor(s, dtype=torch.float32).expand(n, -1),
                                      torch.tensor(th0w, dtype=torch.float32).expand(n, -1))
        finally:
            torch.set_num_threads(prev)
        return out.numpy().astype(float) + offset

    def generate(self, theta0: np.ndarray, K: int | None = None, rng: np.random.Generator | int | None = None,
                 s_target: np.ndarray | None = None) -> CandidateSet:
        """K candidates near ``theta0`` keeping ``s_target`` (default ``f(theta0)``).

        ``rng`` : a Generator, an int seed (reproducible draw, as the sampler service passes
        a request's ``seed``) or None. ``K=None`` uses the constructor's ``k``."""
        theta0, K = self._check(theta0, K)
        if s_target is None:
            s = self._pose(theta0)
        else:
            s = check_array("s_target", s_target, (6,))
        self._check_pose(s, float(theta0[0]))
        # the latent draws: a Generator's as is; an int seed's from the memo (the same values)
        cand = self.decode_latent(theta0, s, seeded_normals(rng, self.n_samples, self.net.latent))
        if self.engine == "numpy":
            cand, err, score, n_lim = self._filter(cand, s, theta0)
        else:
            cand, err, score, n_lim = filter_reference(self, cand, s, theta0)
        n_pose = self.n_samples - n_lim - len(cand)
        if len(cand) == 0:
            self.last_counts = {"samples": self.n_samples, "off_limits": n_lim, "pose": n_pose, "collision": 0, "kept": 0}
            return CandidateSet(theta0[None].copy(), np.zeros(1), True,
                                f"no CVAE sample of {self.n_samples} met the joint limits ({n_lim} dropped) "
                                f"and pose MSE <= {self.mse_tol} ({n_pose} dropped); current configuration only")
        order = np.argsort(score, kind="stable")
        # Best first: refine (if asked) and then check self-collision on what will be returned;
        # a candidate refined off its limits or colliding is dropped and the next one taken.
        keep_th, keep_err = [], []
        n_coll = n_ref = n_kept = 0
        pos = 0
        while n_kept < K and pos < len(order):
            batch = order[pos: pos + K - n_kept]
            pos += len(batch)
            th, er, ok, proven = self._refine_batch(cand, err, batch, s)
            if not ok.all():  # refined off its limits (or NaN: DLS at the Euler singularity)
                n_ref += int(np.count_nonzero(~ok))
                th, er, proven = th[ok], er[ok], proven[ok]
            if self._collision is not None and len(th) and not proven.all():
                hit = self._collision.colliding_unproven(th, proven)
                if hit.any():
                    n_coll += int(np.count_nonzero(hit))
                    free = ~hit
                    th, er = th[free], er[free]
            keep_th.append(th)
            keep_err.append(er)
            n_kept += len(th)
        if len(keep_th) == 1:
            cand, err = keep_th[0], keep_err[0]
        else:
            cand = np.concatenate(keep_th) if keep_th else np.zeros((0, NTHETA))
            err = np.concatenate(keep_err) if keep_err else np.zeros((0, 6))
        self.last_counts = {"samples": self.n_samples, "off_limits": n_lim, "pose": n_pose, "collision": n_coll,
                            "refined_off_limits": n_ref, "kept": int(len(cand))}
        if len(cand) == 0:
            return CandidateSet(theta0[None].copy(), np.zeros(1), True,
                                f"none of the {self.n_samples - n_lim - n_pose} CVAE samples within limits and pose "
                                f"tolerance survived ({n_coll} in self-collision, {n_ref} refined off limits); "
                                f"current configuration only")
        note = (f"{len(cand)} of {self.n_samples} CVAE samples kept ({n_lim} off limits, "
                f"{n_pose} pose MSE > {self.mse_tol}, {n_coll} in self-collision"
                + (f", {n_ref} refined off limits; refined by {self.refine_iters} DLS steps)" if self.refine else ")"))
        return CandidateSet(cand, np.abs(err).max(axis=1), False, note)

    def _refine_batch(self, cand, err, rows, s):
        """:func:`_refine_rows` of ``rows`` (int array) of the filtered cand / err onto s: (th, err,
        within limits, proven free), with ``refine`` and self-collision as constructed (the
        DLS step of :func:`dls_refine`, damping 1e-3; the broad phase of SelfCollision.colliding)."""
        n = len(rows)
        th, er = np.empty((n, NTHETA)), np.empty((n, 6))
        ok, proven = np.empty(n, dtype=np.bool_), np.ones(n, dtype=np.bool_)
        col = self._collision
        _refine_rows(cand, err, rows, self.refine, s, self.refine_iters, 1e-3 ** 2, *self._dls.chain, self._bounded,
                     self._lo, self._hi, col is not None, *(col.broad if col is not None else self._no_broad),
                     BROAD_MARGIN, th, er, ok, proven)
        return th, er, ok, proven
