"""Exact binomial intervals (Clopper-Pearson), shared by `attacks` and `reports`.

Clopper and Pearson (1934), "The use of confidence or fiducial limits illustrated in the case of
the binomial", Biometrika 26(4): the bounds are quantiles of Beta distributions. Two-sided for
reported rates, one-sided for the audits' error rates (docs/audits.md section 2). They live in
`core` because `reports` may not import `attacks` (tests/test_layering.py).
"""
from __future__ import annotations

import numpy as np
from scipy import stats


def clopper_pearson_upper(k: np.ndarray | int, n: np.ndarray | int, a: float) -> np.ndarray:
    """One-sided (1 - a) Clopper-Pearson upper bound on a rate from k of n (1 where k = n)."""
    k_arr, n_arr = np.asarray(k, dtype=np.float64), np.asarray(n, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # Beta(k + 1, 0) at k = n is replaced below
        hi = stats.beta.ppf(1.0 - a, k_arr + 1.0, n_arr - k_arr)
    return np.where(k_arr >= n_arr, 1.0, hi)


def clopper_pearson_lower(k: np.ndarray | int, n: np.ndarray | int, a: float) -> np.ndarray:
    """One-sided (1 - a) Clopper-Pearson lower bound on a rate from k of n (0 where k = 0)."""
    k_arr, n_arr = np.asarray(k, dtype=np.float64), np.asarray(n, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # Beta(0, .) at k = 0 is replaced below
        lo = stats.beta.ppf(a, k_arr, n_arr - k_arr + 1.0)
    return np.where(k_arr <= 0, 0.0, lo)


def clopper_pearson(k: int | np.ndarray, n: int | np.ndarray, alpha: float = 0.05) -> tuple:
    """Exact two-sided (1 - alpha) binomial interval for k successes out of n trials."""
    k_arr = np.asarray(k, dtype=np.float64)
    n_arr = np.asarray(n, dtype=np.float64)
    if np.any(n_arr <= 0) or np.any(k_arr < 0) or np.any(k_arr > n_arr):
        raise ValueError(f"need 0 <= k <= n and n > 0, got k={k}, n={n}")
    if not 0 < alpha < 1:
        raise ValueError(f"alpha={alpha} must be in (0, 1)")
    lo = clopper_pearson_lower(k_arr, n_arr, alpha / 2)
    hi = clopper_pearson_upper(k_arr, n_arr, alpha / 2)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi
