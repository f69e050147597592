"""Validation helpers with messages of the form 'ARG: expected ... but found ...'.

Errors subclass built-ins (``ValueError``) so callers can catch them generically.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


class DarcValueError(ValueError):
    """Bad input to a DARC function; the message names the argument."""


def check_array(
    name: str,
    value,
    shape: Sequence[int | None],
    finite: bool = True,
) -> np.ndarray:
    """Return ``value`` as a float64 array after checking its shape and finiteness.

    ``shape`` may hold ``None`` for a free axis. Raises :class:`DarcValueError` naming
    ``name`` with the expected and the found shape, or the first non-finite entry.
    """
    try:
        arr = np.array(value, dtype=float)  # a copy: callers may keep and mutate theirs
    except (TypeError, ValueError) as exc:
        raise DarcValueError(f"{name}: expected a numeric array but found {type(value).__name__} ({exc})") from None
    found = arr.shape
    # a fully given tuple that matches (the hot paths' case) is equal as a tuple
    ok = (type(shape) is tuple and found == shape) or (
        len(found) == len(shape) and all(e is None or e == f for e, f in zip(shape, found)))
    if not ok:
        exp = tuple(shape)
        pretty = "(" + ", ".join("N" if e is None else str(e) for e in exp) + (",)" if len(exp) == 1 else ")")
        raise DarcValueError(f"{name}: expected shape {pretty} but found {arr.shape}")
    if finite and not _all_finite(arr):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise DarcValueError(f"{name}: expected finite values but found {arr[idx]} at index {idx}")
    return arr


def _all_finite(arr: np.ndarray) -> bool:
    """Whether every entry of a float64 array is finite. On a hot path (every step checks its
    inputs): the sum of squares is finite exactly when every entry is, unless it overflows, which
    falls back to the element-wise test (0.36 against 1.3 us on a (9,) vector). Entries beyond
    1e154 overflow it, with numpy's RuntimeWarning, and take the fallback."""
    v = arr.reshape(-1)
    return math.isfinite(v.dot(v)) or bool(np.isfinite(v).all())


def check_spd(name: str, M: np.ndarray, semi: bool = False, tol: float = 1e-12) -> np.ndarray:
    """Check that a square matrix is symmetric positive (semi-)definite."""
    if M.shape[0] != M.shape[1]:
        raise DarcValueError(f"{name}: expected a square matrix but found shape {M.shape}")
    scale = max(1.0, float(np.max(np.abs(M))))
    if not np.allclose(M, M.T, atol=1e-10 * scale, rtol=0):
        raise DarcValueError(f"{name}: expected a symmetric matrix but found max |{name} - {name}'| = {np.max(np.abs(M - M.T)):.3g}")
    lam = float(np.min(np.linalg.eigvalsh(M)))
    if semi and lam < -tol * scale:
        raise DarcValueError(f"{name}: expected positive semi-definite but found smallest eigenvalue {lam:.6g}")
    if not semi and lam <= tol * scale:
        raise DarcValueError(f"{name}: expected positive definite but found smallest eigenvalue {lam:.6g}")
    return M


class Rejected(DarcValueError):
    """A valid message that a service does not act on. ``reason`` is the rejection code the
    service counts (``stale``, ``future``, ... see proto/README.md, Rejections)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason
