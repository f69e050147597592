"""Candidate joint configurations for pose optimisation (the set Theta of Algorithm 1).

Every generator answers ``generate(theta0, K, rng) -> CandidateSet``: K configurations
near ``theta0`` that (nearly) keep the current end-effector pose ``f(theta0)``. ``rng`` is an
integer seed or a ``numpy.random.Generator`` (anything ``numpy.random.default_rng`` takes);
the planner passes an integer so a remote sampler can reproduce the draw.

:class:`NullSpaceGenerator` is the stand-in used until the CVAE sampler lands, and stays as a
baseline: a random step in the null space of ``J(theta0)``, then batched damped
least-squares steps back onto the exact pose, then joint-limit filtering.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from services.common.errors import DarcValueError, check_array
from services.common.robot import NTHETA, FetchModel, wrap_angle


class CandidateSet(NamedTuple):
    """theta : (K', 8) candidates (K' <= K; never empty), pose_error : (K',) max-abs pose error
    of each against f(theta0), fallback : True when no candidate survived and the set holds
    theta0 alone, note : human-readable summary."""

    theta: np.ndarray
    pose_error: np.ndarray
    fallback: bool
    note: str


class CandidateGenerator(Protocol):
    def generate(self, theta0: np.ndarray, K: int, rng: int | np.random.Generator) -> CandidateSet: ...


_FAST_DLS: dict = {}


def dls_refine(model: FetchModel, theta: np.ndarray, s_target: np.ndarray, iters: int = 4,
               damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares steps moving each theta onto the pose ``s_target``.

    theta : (N, 8), s_target : (6,) -> (theta : (N, 8), pose error : (N, 6) after the last step).
    ``dtheta = J' (J J' + damping^2 I)^-1 (s_target - f(theta))`` with wrapped orientation.
    Runs the compiled :class:`~services.common.fastfk.FastDLS` on the model's chain; equal to
    :func:`dls_refine_reference` (Pinocchio per step) to 1e-9 (tested).
    """
    from services.common.fastfk import FastDLS

    fast = _FAST_DLS.get(id(model))
    if fast is None:
        fast = _FAST_DLS[id(model)] = FastDLS(model)
    return fast(theta, s_target, iters=iters, damping=damping)


def dls_refine_reference(model: FetchModel, theta: np.ndarray, s_target: np.ndarray, iters: int = 4,
                         damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """:func:`dls_refine` with Pinocchio's frame Jacobians at every step (the reference)."""
    th = np.array(theta, dtype=float)
    lam2 = damping**2 * np.eye(6)
    for _ in range(iters):
        s, J = model.fk_jacobian(th)
        err = s_target - s
        err[:, 3:] = wrap_angle(err[:, 3:])
        JJt = J @ J.transpose(0, 2, 1) + lam2
        th += np.einsum("nji,nj->ni", J, np.linalg.solve(JJt, err[:, :, None])[:, :, 0])
    s = model.fk(th)
    err = s - s_target
    err[:, 3:] = wrap_angle(err[:, 3:])
    return th, err


@dataclass
class NullSpaceGenerator:
    """Null-space perturbation + damped least squares (the planner's baseline generator).

    Parameters
    ----------
    model : FetchModel
    sigma : float  std (rad) of the null-space step.
    iters : int    DLS refinement steps.
    tol : float    max-abs pose error (m or rad) a candidate may keep.
    """

    model: FetchModel
    sigma: float = 0.05
    iters: int = 4
    tol: float = 1e-4

    def generate(self, theta0: np.ndarray, K: int, rng: int | np.random.Generator) -> CandidateSet:
        rng = np.random.default_rng(rng)
        theta0 = check_array("theta0", theta0, (NTHETA,))
        if not isinstance(K, (int, np.integer)) or K < 1:
            raise DarcValueError(f"K: expected an integer >= 1 but found {K!r}")
        s0, J0 = self.model.fk_jacobian(theta0)
        # Null-space projector of J0 (6 x 8): N = I - J+ J.
        Nproj = np.eye(NTHETA) - np.linalg.pinv(J0) @ J0
        n_draw = 2 * K
        z = rng.normal(0.0, self.sigma, size=(n_draw, NTHETA))
        th = theta0 + z @ Nproj.T
        th, err = dls_refine(self.model, th, s0, iters=self.iters)
        ok = self.model.within_limits(th) & (np.max(np.abs(err), axis=1) <= self.tol)
        th, err = th[ok][:K], np.max(np.abs(err[ok]), axis=1)[:K]
        if len(th) == 0:
            return CandidateSet(theta0[None].copy(), np.zeros(1), True,
                                f"no null-space candidate of {n_draw} met limits and tol {self.tol}; current configuration only")
        return CandidateSet(th, err, False, f"{len(th)} of {n_draw} null-space draws kept")


GENERATORS = ("cvae", "cvae-raw", "nullspace")
"""Generator names: the CVAE refined onto the exact pose (default), the raw CVAE (paper), the
null-space stand-in."""


def make_generator(name: str, model: FetchModel) -> CandidateGenerator:
    """A candidate generator by name (see :data:`GENERATORS`)."""
    if name == "nullspace":
        return NullSpaceGenerator(model)
    if name in ("cvae", "cvae-raw"):
        from services.sampler.sampler import CVAESampler

        return CVAESampler(fetch_model=model, refine=name == "cvae")
    raise DarcValueError(f"generator: expected one of {list(GENERATORS)} but found {name!r}")
