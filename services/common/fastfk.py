"""Batched forward kinematics compiled with numba, built from the Pinocchio model.

For filtering hundreds of sampled configurations a Python loop over Pinocchio calls costs
~5 us per configuration; this kernel walks the same kinematic chain (joint placements, axes
and the end-effector frame read from :class:`~services.common.robot.FetchModel`'s Pinocchio
model, nothing hard-coded) for a whole batch in one call. ``tests/test_sampler_report.py``
checks it equals ``FetchModel.fk`` to 1e-12.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.common.robot import NTHETA, FetchModel

_AXES = {"RX": 0, "RUBX": 0, "RY": 1, "RUBY": 1, "RZ": 2, "RUBZ": 2}


def chain(model: FetchModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R (8, 3, 3), p (8, 3), axis (8,), R_ee (3, 3), p_ee (3,)) of the reduced model's chain."""
    m = model.model
    Rs, ps, ax = np.empty((NTHETA, 3, 3)), np.empty((NTHETA, 3)), np.empty(NTHETA, dtype=np.int64)
    for i, j in enumerate(range(1, m.njoints)):
        if m.parents[j] != j - 1:
            raise RuntimeError("fastfk: expected a serial chain")
        name = m.joints[j].shortname().replace("JointModel", "")
        if name not in _AXES:
            raise RuntimeError(f"fastfk: unsupported joint type {name}")
        M = m.jointPlacements[j]
        Rs[i], ps[i], ax[i] = M.rotation, M.translation, _AXES[name]
    fr = m.frames[model.ee_frame]
    if fr.parentJoint != m.njoints - 1:
        raise RuntimeError("fastfk: expected the end-effector frame on the last joint")
    return Rs, ps, ax, np.array(fr.placement.rotation), np.array(fr.placement.translation)


@njit(cache=True, nogil=True)
def _fk(theta, Rs, ps, ax, Ree, pee, out):  # pragma: no cover - compiled
    N = theta.shape[0]
    R = np.empty((3, 3))
    T = np.empty((3, 3))
    A = np.empty((3, 3))
    p = np.empty(3)
    for n in range(N):
        for i in range(3):
            p[i] = 0.0
            for j in range(3):
                R[i, j] = 1.0 if i == j else 0.0
        for k in range(Rs.shape[0]):
            # p += R p_k ; R = R R_k Rot(axis, q)
            for i in range(3):
                p[i] += R[i, 0] * ps[k, 0] + R[i, 1] * ps[k, 1] + R[i, 2] * ps[k, 2]
            for i in range(3):
                for j in range(3):
                    T[i, j] = R[i, 0] * Rs[k, 0, j] + R[i, 1] * Rs[k, 1, j] + R[i, 2] * Rs[k, 2, j]
            c, s = math.cos(theta[n, k]), math.sin(theta[n, k])
            for i in range(3):
                for j in range(3):
                    A[i, j] = 0.0
            a = ax[k]
            b, d = (a + 1) % 3, (a + 2) % 3
            A[a, a] = 1.0
            A[b, b] = c
            A[b, d] = -s
            A[d, b] = s
            A[d, d] = c
            for i in range(3):
                for j in range(3):
                    R[i, j] = T[i, 0] * A[0, j] + T[i, 1] * A[1, j] + T[i, 2] * A[2, j]
        for i in range(3):
            out[n, i] = p[i] + R[i, 0] * pee[0] + R[i, 1] * pee[1] + R[i, 2] * pee[2]
        for i in range(3):
            for j in range(3):
                T[i, j] = R[i, 0] * Ree[0, j] + R[i, 1] * Ree[1, j] + R[i, 2] * Ree[2, j]
        out[n, 3] = math.atan2(T[2, 1], T[2, 2])
        out[n, 4] = math.atan2(-T[2, 0], math.hypot(T[0, 0], T[1, 0]))
        out[n, 5] = math.atan2(T[1, 0], T[0, 0])


class FastFK:
    """``FastFK(model)(theta (N, 8)) -> s (N, 6)``, same frame and convention as ``FetchModel.fk``."""

    def __init__(self, model: FetchModel):
        self.Rs, self.ps, self.ax, self.Ree, self.pee = chain(model)
        self(np.zeros((1, NTHETA)))  # compile / load the cache now

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        th = np.ascontiguousarray(theta, dtype=np.float64)
        out = np.empty((th.shape[0], 6))
        _fk(th, self.Rs, self.ps, self.ax, self.Ree, self.pee, out)
        return out
