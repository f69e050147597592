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

import numpy as np

from services.domain.errors import DarcValueError, check_array
from services.domain.candidates import CandidateGenerator, CandidateSet, dls_refine, draw_rng
from services.domain.robot import NTHETA, FetchModel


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
        rng = draw_rng(rng)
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
