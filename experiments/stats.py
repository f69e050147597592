"""Paired significance tests without scipy (not installed in the venv).

:func:`paired_t` is Student's paired t-test, two-sided, with the t distribution's tail from the
regularised incomplete beta function (Lentz continued fraction, as in Numerical Recipes
``betacf``): ``P(|T| > t) = I_{df/(df+t^2)}(df/2, 1/2)``. :func:`sign_flip` is the exact (n <= 16)
or Monte Carlo sign-flip permutation test of the mean paired difference.
"""

from __future__ import annotations

import math

import numpy as np


def _betacf(a: float, b: float, x: float, itmax: int = 400, eps: float = 1e-15) -> float:
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, itmax + 1):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        de = d * c
        h *= de
        if abs(de - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b), 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    bt = math.exp(lbt)
    if x < (a + 1.0) / (a + b + 2.0):
        return bt * _betacf(a, b, x) / a
    return 1.0 - bt * _betacf(b, a, 1.0 - x) / b


def t_two_sided_p(t: float, df: float) -> float:
    """P(|T| >= |t|) for Student's t with ``df`` degrees of freedom."""
    if not math.isfinite(t):
        return 0.0
    return betainc(df / 2.0, 0.5, df / (df + t * t))


def paired_t(x, y) -> dict:
    """Paired t-test of mean(x - y) = 0. Returns t, df, p (two-sided), mean_diff.

    All differences equal: p = 1 when they are all zero (identical runs), 0 otherwise.
    Fewer than 2 pairs: p = nan.
    """
    d = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    n = len(d)
    if n < 2:
        return {"t": float("nan"), "df": n - 1, "p": float("nan"), "mean_diff": float(np.mean(d)) if n else float("nan")}
    m, s = float(np.mean(d)), float(np.std(d, ddof=1))
    if s == 0.0:
        return {"t": 0.0 if m == 0 else math.copysign(math.inf, m), "df": n - 1, "p": 1.0 if m == 0 else 0.0,
                "mean_diff": m}
    t = m / (s / math.sqrt(n))
    return {"t": t, "df": n - 1, "p": t_two_sided_p(t, n - 1), "mean_diff": m}


def sign_flip(x, y, n_perm: int = 20000, seed: int = 0) -> float:
    """Two-sided sign-flip permutation p-value of mean(x - y) (exact for n <= 16)."""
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
