"""Exact binomial intervals (Clopper-Pearson) and t intervals of a mean and of a difference of two
means (Student, Welch), shared by `attacks` and `reports`.

Clopper and Pearson (1934), "The use of confidence or fiducial limits illustrated in the case of
the binomial", Biometrika 26(4): the bounds are quantiles of Beta distributions. Two-sided for
reported rates, one-sided for the audits' error rates (docs/audits.md section 2). Welch (1947),
"The generalization of 'Student's' problem when several different population variances are
involved", Biometrika 34: the difference of two means with unequal variances, its degrees of
freedom by the Welch-Satterthwaite formula. Fieller (1954), "Some problems in interval estimation",
JRSS B 16(2): the interval of a ratio of two means as the set of ratios that a t test does not
reject, here for paired samples. They live in `core` because `reports` may not import
`attacks` (tests/test_layering.py).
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


def t_interval(mean: float, sd: float, n: int, level: float = 0.95) -> tuple[float, float]:
    """Student's t interval of a mean from n >= 2 draws with sample sd `sd`."""
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * sd / np.sqrt(n)
    return mean - half, mean + half


def welch_interval(a: tuple[float, float, int], b: tuple[float, float, int],
                   level: float = 0.95) -> tuple[float, float, float]:
    """(mean_a - mean_b, lo, hi) from two samples' (mean, sd, n >= 2): Welch's interval."""
    (ma, sa, na), (mb, sb, nb) = a, b
    va, vb = sa * sa / na, sb * sb / nb
    d = ma - mb
    if va + vb == 0:
        return d, d, d
    dof = (va + vb) ** 2 / (va * va / (na - 1) + vb * vb / (nb - 1))  # Welch-Satterthwaite
    half = float(stats.t.ppf(0.5 + level / 2, dof)) * float(np.sqrt(va + vb))
    return d, d - half, d + half


def fieller_paired(a: np.ndarray, b: np.ndarray, level: float = 0.95) -> tuple[float, float, float]:
    """(mean(a) / mean(b), lo, hi) for paired samples a, b (n >= 2): Fieller's interval, the ratios r
    whose paired difference a - r b has a mean that Student's t test at `level` does not reject.
    lo and hi are nan when that set is unbounded (mean(b) is not told apart from 0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    n = len(a)
    t2 = float(stats.t.ppf(0.5 + level / 2, n - 1)) ** 2 / n
    cov = np.cov(a, b, ddof=1)  # (2, 2): var a, cov ab, var b
    ma, mb = float(a.mean()), float(b.mean())
    # (ma - r mb)^2 <= t2 (s_aa - 2 r s_ab + r^2 s_bb), a quadratic  qa r^2 - 2 qb r + qc <= 0
    qa, qb, qc = mb * mb - t2 * cov[1, 1], ma * mb - t2 * cov[0, 1], ma * ma - t2 * cov[0, 0]
    return _fieller_roots(ma / mb if mb != 0 else float("nan"), qa, qb, qc)


def fieller_independent(a: tuple[float, float, int], b: tuple[float, float, int],
                        level: float = 0.95) -> tuple[float, float, float]:
    """(mean_a / mean_b, lo, hi) from two independent samples' (mean, sd, n >= 2): Fieller's interval,
    the ratios r for which Welch's t test does not reject mean_a - r mean_b = 0, with the
    Welch-Satterthwaite degrees of freedom taken at the point ratio. lo and hi are nan when that set
    is unbounded (mean_b is not told apart from 0)."""
    (ma, sa, na), (mb, sb, nb) = a, b
    va, vb = sa * sa / na, sb * sb / nb
    ratio = ma / mb if mb != 0 else float("nan")
    if va + vb == 0:
        return ratio, ratio, ratio
    r2vb = ratio * ratio * vb if np.isfinite(ratio) else vb
    dof = (va + r2vb) ** 2 / (va * va / (na - 1) + r2vb * r2vb / (nb - 1))  # Welch-Satterthwaite at the ratio
    t2 = float(stats.t.ppf(0.5 + level / 2, dof)) ** 2
    # (ma - r mb)^2 <= t2 (va + r^2 vb), a quadratic  qa r^2 - 2 qb r + qc <= 0
    return _fieller_roots(ratio, mb * mb - t2 * vb, ma * mb, ma * ma - t2 * va)


def _fieller_roots(ratio: float, qa: float, qb: float, qc: float) -> tuple[float, float, float]:
    """(ratio, lo, hi) where [lo, hi] is {r: qa r^2 - 2 qb r + qc <= 0}; nan ends when unbounded."""
    disc = qb * qb - qa * qc
    if qa <= 0 or disc < 0:
        return ratio, float("nan"), float("nan")
    root = float(np.sqrt(disc))
    return ratio, (qb - root) / qa, (qb + root) / qa
