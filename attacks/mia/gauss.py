"""Gaussian fits shared by the likelihood-ratio attacks (`lira`, `lira_rec`), docs/methods.md section 2.4.

Every function works column-wise on a (K, C) statistic with a (K, C) mask of the reference models
that may be used for each column (a column is an example, an (example, query) pair or a recording).
Variance options: "global" is the *within-column* pooled variance
sum_c sum_k (x_kc - mean_c)^2 / (sum_c n_c - #columns), not the variance of all values (which would
mix in the between-column difficulty spread); "per_example" the column's own; "auto" the own one
only where a column has >= `min_per_side` models (LeakPro's fixed-variance switch, per column);
"shrunk" the own one shrunk toward the pooled one with `prior_strength` pseudo-observations (in the
spirit of BaVarIA).
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy import stats

from attacks.mia.base import MiaConfig
from core.config import require

VAR_FLOOR = 1e-12
VARIANCES = ("auto", "global", "per_example", "shrunk")


@dataclasses.dataclass(frozen=True, kw_only=True)
class GaussFitConfig(MiaConfig):
    """The settings every likelihood-ratio attack shares. mode: "online" (IN and OUT fits) or
    "offline" (OUT only). c: offset in phi = -log(loss + c); if c_relative, times the median OUT loss
    of the references. location: "median" or "mean". variance: one of VARIANCES. min_per_side:
    models on a side below which "auto" uses the pooled variance. prior_strength: pseudo-observations
    of the pooled variance in "shrunk"."""

    mode: str = "online"
    c: float = 1e-3
    c_relative: bool = True
    location: str = "median"
    variance: str = "auto"
    min_per_side: int = 32
    prior_strength: float = 8.0

    def validate(self) -> None:
        require(self.mode in ("online", "offline"), self, "mode", self.mode, "must be online or offline")
        require(self.c > 0, self, "c", self.c, "must be > 0")
        require(self.location in ("median", "mean"), self, "location", self.location, "median or mean")
        require(self.variance in VARIANCES, self, "variance", self.variance, f"must be one of {VARIANCES}")
        require(self.min_per_side >= 2, self, "min_per_side", self.min_per_side, "must be >= 2")
        require(self.prior_strength > 0, self, "prior_strength", self.prior_strength, "must be > 0")


def masked_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over axis 0 of the entries where mask is true; NaN for columns without any."""
    n = mask.sum(axis=0)  # (K, C) -> (C,)
    xs = np.sort(np.where(mask, x, np.inf), axis=0)  # masked entries sort to the end
    lo = np.maximum((n - 1) // 2, 0)[None]  # (C,) -> (1, C)
    hi = (n // 2)[None]  # (C,) -> (1, C)
    med = 0.5 * (np.take_along_axis(xs, lo, 0)[0] + np.take_along_axis(xs, hi, 0)[0])  # (1, C) -> (C,)
    return np.where(n > 0, med, np.nan)


def masked_stats(x: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column (axis 0): count n, mean (NaN if n = 0) and sum of squared deviations from it."""
    n = mask.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(mask, x, 0.0).sum(axis=0) / n
    dev = np.where(mask, x - np.nan_to_num(mean)[None], 0.0)  # (C,) -> (1, C) broadcast over K
    return n, mean, (dev**2).sum(axis=0)


def pooled_variance(n: np.ndarray, ss: np.ndarray) -> float:
    """Within-column variance pooled over columns; NaN when no column has two entries."""
    seen = n > 0
    dof = int(n[seen].sum() - seen.sum())
    return float(ss[seen].sum() / dof) if dof > 0 else float("nan")


def fit_side(x: np.ndarray, mask: np.ndarray, *, location: str, variance: str, min_per_side: int,
             prior_strength: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Location (C,), variance (C,) and model count (C,) of one side (IN or OUT) of a (K, C) statistic."""
    n, mean, ss = masked_stats(x, mask)
    mu = masked_median(x, mask) if location == "median" else mean
    pooled = pooled_variance(n, ss)
    if np.isnan(pooled):
        raise ValueError("no column is seen by two reference models on one side")
    with np.errstate(invalid="ignore", divide="ignore"):
        own = ss / (n - 1)
    if variance == "global":
        var = np.full(n.shape, pooled)
    elif variance == "per_example":
        var = np.where(n >= 2, own, pooled)
    elif variance == "auto":
        var = np.where(n >= min_per_side, own, pooled)
    else:  # shrunk: posterior-mean-like blend of the column's own and the pooled variance
        var = np.where(n >= 1, (prior_strength * pooled + ss) / (prior_strength + n - 1), pooled)
    return mu, np.maximum(var, VAR_FLOOR), n


def fill_missing(mu_in: np.ndarray, mu_out: np.ndarray, n_in: np.ndarray, n_out: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where a side has no model, move the other side's location by the typical IN-OUT shift; where
    both are empty, use the median location of each side over the columns that have it."""
    both = (n_in > 0) & (n_out > 0)
    if not both.any(axis=0).all():
        raise ValueError("no column has both IN and OUT reference models")
    shift = np.nanmedian(np.where(both, mu_in - mu_out, np.nan), axis=0)  # (C, ...) -> (...)
    none = (n_in == 0) & (n_out == 0)
    mu_out = np.where(none, np.nanmedian(np.where(n_out > 0, mu_out, np.nan), axis=0), mu_out)
    mu_in = np.where(n_in > 0, mu_in, mu_out + shift)
    mu_out = np.where((n_out > 0) | none, mu_out, mu_in - shift)
    return mu_in, mu_out


def gauss_logpdf(x: np.ndarray, mu: np.ndarray, var: np.ndarray) -> np.ndarray:
    return -0.5 * (x - mu) ** 2 / var - 0.5 * np.log(2 * np.pi * var)


def mvn_fit(x: np.ndarray, mask: np.ndarray, location: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-column location (C, D), one (D, D) covariance pooled over columns and models, counts (C,),
    from a (K, C, D) statistic and a (K, C) mask."""
    n = mask.sum(axis=0)  # (K, C) -> (C,)
    dims = range(x.shape[2])
    mean = np.stack([masked_stats(x[:, :, d], mask)[1] for d in dims], axis=-1)  # -> (C, D)
    if location == "median":
        mu = np.stack([masked_median(x[:, :, d], mask) for d in dims], axis=-1)  # -> (C, D)
    else:
        mu = mean
    dev = np.where(mask[..., None], x - np.nan_to_num(mean)[None], 0.0)  # (K, C, D)
    dof = int(n[n > 0].sum() - (n > 0).sum())
    if dof <= 0:
        raise ValueError("no column is seen by two reference models on one side")
    cov = np.einsum("kcd,kce->de", dev, dev) / dof  # (K, C, D) x (K, C, D) -> (D, D)
    return mu, cov, n


def mvn_logpdf(x: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(x_c; mu_c, cov) for x, mu (C, D) and one (D, D) covariance."""
    cov = cov + VAR_FLOOR * np.eye(cov.shape[0])
    diff = x - mu  # (C, D)
    maha = np.einsum("cd,de,ce->c", diff, np.linalg.inv(cov), diff)  # (C, D) x (D, D) x (C, D) -> (C,)
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * maha - 0.5 * logdet - 0.5 * x.shape[1] * np.log(2 * np.pi)


def mvn_ratio(x_t: np.ndarray, x_ref: np.ndarray, ins: np.ndarray, outs: np.ndarray, location: str
              ) -> np.ndarray:
    """Online multivariate LR log N(x_t; IN) - log N(x_t; OUT), x_t (C, D), x_ref (K, C, D)."""
    mu_in, cov_in, n_in = mvn_fit(x_ref, ins, location)
    mu_out, cov_out, n_out = mvn_fit(x_ref, outs, location)
    mu_in, mu_out = fill_missing(mu_in, mu_out, n_in[:, None], n_out[:, None])  # (C,) -> (C, 1)
    return mvn_logpdf(x_t, mu_in, cov_in) - mvn_logpdf(x_t, mu_out, cov_out)


def relative_offset(cfg: GaussFitConfig, loss: np.ndarray, outs: np.ndarray, usable: np.ndarray) -> float:
    """The offset c of phi = -log(loss + c): times the median OUT loss of the references if relative."""
    if not cfg.c_relative:
        return cfg.c
    pick = outs if outs.any() else usable
    med = float(np.median(loss[pick]))
    return cfg.c * med if med > 0 else cfg.c


def likelihood_ratio(phi_t: np.ndarray, phi: np.ndarray, ins: np.ndarray, outs: np.ndarray,
                     cfg: GaussFitConfig) -> np.ndarray:
    """LiRA's per-column score from target statistics (C,) and reference statistics (K, C): online
    log N(phi_t; IN) - log N(phi_t; OUT), offline log Phi((phi_t - mu_out) / s_out)."""
    fit = dict(location=cfg.location, variance=cfg.variance, min_per_side=cfg.min_per_side,
               prior_strength=cfg.prior_strength)
    mu_out, var_out, n_out = fit_side(phi, outs, **fit)
    if cfg.mode == "offline":
        if (n_out == 0).any():  # no OUT model for these columns: population-level OUT fit
            mu_out = np.where(n_out == 0, np.median(phi[outs]), mu_out)
            var_out = np.where(n_out == 0, np.var(phi[outs]) + VAR_FLOOR, var_out)
        return stats.norm.logcdf((phi_t - mu_out) / np.sqrt(var_out))
    mu_in, var_in, n_in = fit_side(phi, ins, **fit)
    mu_in, mu_out = fill_missing(mu_in, mu_out, n_in, n_out)
    return gauss_logpdf(phi_t, mu_in, var_in) - gauss_logpdf(phi_t, mu_out, var_out)
