"""Paired significance tests shared by the reports.

:func:`paired_t` is Student's paired t-test, two-sided (``scipy.stats.ttest_rel``), with the
degenerate cases the reports meet decided here rather than left to scipy's ``nan``: identical
runs (all differences zero) give p = 1. :func:`sign_flip` is the exact (n <= 16) or Monte Carlo
sign-flip permutation test of the mean paired difference.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with ``df`` degrees of freedom (0 for an infinite ``t``)."""
    if not math.isfinite(t):
        return 0.0
    return float(2.0 * stats.t.sf(abs(t), df))


def paired_t(x, y) -> dict:
    """Paired t-test of mean(x - y) = 0.

    Parameters
    ----------
    x, y : (n,) paired samples (same seeds), any unit.

    Returns
    -------
    dict with ``t`` (statistic), ``df`` (n - 1), ``p`` (two-sided) and ``mean_diff`` (mean of x - y,
    the unit of x). All differences equal: p = 1 when they are all zero (identical runs), 0
    otherwise. Fewer than 2 pairs: t = p = nan.
    """
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    n = len(d)
    if n < 2:
        return {"t": float("nan"), "df": n - 1, "p": float("nan"), "mean_diff": float(np.mean(d)) if n else float("nan")}
    m, s = float(np.mean(d)), float(np.std(d, ddof=1))
    if s == 0.0:
        return {"t": 0.0 if m == 0 else math.copysign(math.inf, m), "df": n - 1, "p": 1.0 if m == 0 else 0.0,
                "mean_diff": m}
    r = stats.ttest_rel(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    return {"t": float(r.statistic), "df": n - 1, "p": float(r.pvalue), "mean_diff": m}


def sign_flip(x, y, n_perm: int = 20000, seed: int = 0) -> float:
    """Two-sided sign-flip permutation p-value of mean(x - y) (exact for n <= 16).

    ``x, y`` : (n,) paired samples. Above 16 pairs, ``n_perm`` random sign vectors drawn with
    ``seed`` (so the p-value is reproducible).
    """
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    n = len(d)
    if n == 0:
        return float("nan")
    obs = abs(d.mean())
    if n <= 16:
        signs = 1 - 2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)
    else:
        signs = np.random.default_rng(seed).choice([-1, 1], size=(n_perm, n))
    means = np.abs((signs * d).mean(axis=1))
    return float(np.mean(means >= obs - 1e-12 * max(1.0, obs)))
