"""The candidate set Theta of Algorithm 1 and the contract every generator answers.

``generate(theta0, K, rng) -> CandidateSet``: K configurations near ``theta0`` that (nearly)
keep the current end-effector pose ``f(theta0)``. ``rng`` is an integer seed or a
``numpy.random.Generator``; the planner passes an integer so a remote sampler can reproduce
the draw. The generators themselves live in the sampler (``services/sampler/generators.py``).
"""

from __future__ import annotations

import functools
import threading
from typing import NamedTuple, Protocol

import numpy as np

from services.domain.robot import FetchModel, wrap_angle


LATE_CANDIDATES = "candidates late"
"""Begins the note of a realtime command planned without its candidate set, which was not
ready within the planner's ``candidate_wait`` (counted by ``darc up``'s report)."""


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


@functools.lru_cache(maxsize=1 << 14)
def _pcg64_state(seed: int) -> dict:
    return np.random.PCG64(seed).state


_LOCAL = threading.local()


def draw_rng(rng: int | np.random.Generator | None) -> np.random.Generator:
    """``np.random.default_rng(rng)`` for a generator's draw, the same stream to the bit.

    An integer seed restores a cached PCG64 state into this thread's Generator (the planner's
    candidate seeds recur across the methods of one episode seed, and seeding costs ~9 us
    against ~1 us to restore); the Generator is valid until the thread's next call. A
    Generator is returned as is, None gives a fresh one.
    """
    if not isinstance(rng, (int, np.integer)) or isinstance(rng, bool):
        return np.random.default_rng(rng)
    g = getattr(_LOCAL, "g", None)
    if g is None:
        g = _LOCAL.g = np.random.Generator(np.random.PCG64(0))
    g.bit_generator.state = _pcg64_state(int(rng))
    return g


NORMALS_CACHE = 1024
"""Entries of :func:`seeded_normals`'s memo: more than the draws of one episode (500 steps), so
the episodes of a bundle that draw at the same seeds find them (16 MB at 100 x 20)."""


@functools.lru_cache(maxsize=NORMALS_CACHE)
def _normals(seed: int, n: int, m: int) -> np.ndarray:
    out = draw_rng(seed).standard_normal((n, m))
    out.flags.writeable = False
    return out


def seeded_normals(rng: int | np.random.Generator | None, n: int, m: int) -> np.ndarray:
    """``draw_rng(rng).standard_normal((n, m))``, the same values to the bit; read-only.

    For an integer seed the array is a function of (seed, n, m) alone and is kept in a memo of
    :data:`NORMALS_CACHE` entries: the episodes of one seed draw their candidates at the same
    candidate seeds step by step (every pose-optimising method and both variants), and the
    normals were a tenth of a draw. A Generator is drawn from as is (no memo)."""
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return _normals(int(rng), int(n), int(m))
    return draw_rng(rng).standard_normal((n, m))


_FAST_DLS: dict = {}


def dls_refine(model: FetchModel, theta: np.ndarray, s_target: np.ndarray, iters: int = 4,
               damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares steps moving each theta onto the pose ``s_target``.

    theta : (N, 8), s_target : (6,) -> (theta : (N, 8), pose error : (N, 6) after the last step).
    ``dtheta = J' (J J' + damping^2 I)^-1 (s_target - f(theta))`` with wrapped orientation.
    Runs the compiled :class:`~services.domain.fastfk.FastDLS` on the model's chain; equal to
    :func:`dls_refine_reference` (Pinocchio per step) to 1e-9 (tested).
    """
    from services.domain.fastfk import FastDLS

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


