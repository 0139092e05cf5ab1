"""Scores of a gradient-inversion reconstruction (docs/methods.md section 3.6).

    rho_c(a, b) = Pearson correlation of channel c over the T samples, in physical units
    RS(x_hat, x) = max(0, (1/6) sum_c rho_c)                clipped AFTER averaging the channels
    pi* = argmax_pi sum_i RS(x_hat_pi(i), x_i)                Hungarian (linear_sum_assignment)
    identified_i = RS(x_hat_i, x_i) > max_{z in distractors} RS(x_hat_i, z)   (top-1, strict)
    success_i = RS_i >= threshold (0.7) and identified_i;   label error ||v_hat - v||_2 in m/s.
Secondary: gyro-only and accel-only RS (channels 0-2, 3-5), per-channel NRMSE after a least-squares
affine fit of x_hat to x (divided by std(x_c)), and the lag-tolerant RS max_{|tau| <= max_lag} over
the overlapping samples.
Choices: a constant channel (zero variance) has correlation 0, not NaN; identification is strict,
so an all-zero RS row (ties) never counts as identified. Raw cosine is not offered: gravity puts its
chance level near 0.97.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

_EPS = 1e-12


def standardize(x: np.ndarray) -> np.ndarray:
    """Per-channel zero-mean, unit-norm rows of (N, C, T); constant channels become 0."""
    x = np.asarray(x, dtype=np.float64)
    xc = x - x.mean(axis=-1, keepdims=True)
    norm = np.linalg.norm(xc, axis=-1, keepdims=True)  # (N, C, 1)
    return np.where(norm > _EPS, xc / np.maximum(norm, _EPS), 0.0)


def mean_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unclipped channel-mean Pearson correlation of every pair: (N, C, T), (M, C, T) -> (N, M)."""
    sa, sb = standardize(a), standardize(b)
    return np.einsum("nct,mct->nm", sa, sb) / sa.shape[1]


def rs_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RS of every pair: max(0, mean_c rho_c), (N, C, T), (M, C, T) -> (N, M)."""
    return np.maximum(mean_correlation(a, b), 0.0)


def channel_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pearson correlation per channel of aligned pairs: (N, C, T), (N, C, T) -> (N, C)."""
    return np.einsum("nct,nct->nc", standardize(a), standardize(b))


def rs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RS of aligned pairs: (N, C, T), (N, C, T) -> (N,)."""
    sa, sb = standardize(a), standardize(b)
    return np.maximum(np.einsum("nct,nct->n", sa, sb) / sa.shape[1], 0.0)


def match(x_hat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Hungarian order maximizing total RS: x_hat[order[i]] is the reconstruction of x[i]."""
    rows, cols = linear_sum_assignment(rs_matrix(x, x_hat), maximize=True)
    order = np.empty(len(x), dtype=np.int64)
    order[rows] = cols
    return order


def identified(x_hat: np.ndarray, x: np.ndarray, distractors: np.ndarray) -> np.ndarray:
    """Top-1 identification of each matched source among distractors: (N,) bool."""
    own = rs(x_hat, x)  # (N,)
    if len(distractors) == 0:
        return own > 0
    others = rs_matrix(x_hat, distractors).max(axis=1)  # (N, M) -> (N,)
    return own > others


def lag_rs(a: np.ndarray, b: np.ndarray, *, max_lag: int = 40) -> np.ndarray:
    """max over |tau| <= max_lag of RS on the overlap of a shifted by tau against b: (N,)."""
    t = a.shape[-1]
    best = np.zeros(a.shape[0])
    for tau in range(-max_lag, max_lag + 1):
        lo, hi = max(0, tau), min(t, t + tau)
        if hi - lo < 2:
            continue
        best = np.maximum(best, rs(a[..., lo - tau:hi - tau], b[..., lo:hi]))
    return best


def affine_nrmse(x_hat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per-channel RMSE of the least-squares fit alpha x_hat + beta to x, over std(x_c): (N, C)."""
    x_hat, x = np.asarray(x_hat, dtype=np.float64), np.asarray(x, dtype=np.float64)
    hc = x_hat - x_hat.mean(-1, keepdims=True)
    xc = x - x.mean(-1, keepdims=True)
    alpha = (hc * xc).sum(-1) / np.maximum((hc * hc).sum(-1), _EPS)  # (N, C)
    resid = xc - alpha[..., None] * hc  # the fitted offset absorbs both means
    return np.sqrt((resid ** 2).mean(-1)) / np.maximum(x.std(-1), _EPS)


def label_error(y_hat: np.ndarray, y: np.ndarray) -> np.ndarray:
    """||v_hat - v||_2 per example in m/s: (N, 2), (N, 2) -> (N,)."""
    return np.linalg.norm(np.asarray(y_hat, np.float64) - np.asarray(y, np.float64), axis=-1)


def chance_rs(windows: np.ndarray, *, n_pairs: int, rng: np.random.Generator,
              groups: np.ndarray | None = None) -> float:
    """Mean RS of random pairs of distinct real windows (from different groups, when given)."""
    n = len(windows)
    i = rng.integers(n, size=4 * n_pairs)
    j = rng.integers(n, size=4 * n_pairs)
    ok = i != j if groups is None else np.asarray(groups)[i] != np.asarray(groups)[j]
    i, j = i[ok][:n_pairs], j[ok][:n_pairs]
    if len(i) == 0:
        raise ValueError("chance_rs: no valid pair (need at least two windows from different groups)")
    return float(rs(windows[i], windows[j]).mean())


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class GiaScores:
    """Per-example scores of one attacked batch, after Hungarian matching (arrays of length B)."""

    order: np.ndarray  # x_hat[order[i]] matched to x[i]
    rs: np.ndarray
    rho: np.ndarray  # (B, C) per-channel correlations
    identified: np.ndarray
    success: np.ndarray
    label_error: np.ndarray
    nrmse: np.ndarray  # (B, C)
    lag_rs: np.ndarray
    threshold: float

    def summary(self) -> dict[str, float]:
        return {
            "rs": float(self.rs.mean()), "success": float(self.success.mean()),
            "identified": float(self.identified.mean()), "label_error": float(self.label_error.mean()),
            "label_error_median": float(np.median(self.label_error)),
            "label_success": float((self.label_error <= 0.1).mean()),
            "nrmse": float(self.nrmse.mean()), "lag_rs": float(self.lag_rs.mean()),
            "rs_gyro": float(np.maximum(self.rho[:, :3].mean(1), 0).mean()),
            "rs_accel": float(np.maximum(self.rho[:, 3:].mean(1), 0).mean()),
        }


def score(x_hat: np.ndarray, y_hat: np.ndarray, x: np.ndarray, y: np.ndarray, distractors: np.ndarray, *,
          threshold: float = 0.7, max_lag: int = 40) -> GiaScores:
    """All scores of one batch: x_hat/x (B, C, T), y_hat/y (B, 2), distractors (M, C, T), M = 999."""
    x_hat, x = np.asarray(x_hat, np.float64), np.asarray(x, np.float64)
    order = match(x_hat, x)
    xm, ym = x_hat[order], np.asarray(y_hat)[order]
    r = rs(xm, x)
    ident = identified(xm, x, np.asarray(distractors, np.float64))
    return GiaScores(
        order=order, rs=r, rho=channel_correlation(xm, x), identified=ident, success=(r >= threshold) & ident,
        label_error=label_error(ym, y), nrmse=affine_nrmse(xm, x), lag_rs=lag_rs(xm, x, max_lag=max_lag),
        threshold=threshold,
    )
