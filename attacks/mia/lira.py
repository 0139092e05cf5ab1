"""`lira`: the Likelihood Ratio Attack (Carlini, Chien, Nasr, Song, Terzis, Tramer, S&P 2022),
adapted to regression, one score per window (docs/methods.md section 2.4).

Statistic: phi = -log(loss + c) (the regression analogue of the paper's logit scaling, eq. 4;
log makes the chi^2-like loss roughly Gaussian). For every example the reference models split into
IN (example in training) and OUT; per example fit a location (median, as the paper's code, or mean)
and a variance (attacks/mia/gauss.py).
Online (paper eq. 5 / Algorithm 1):  Lambda = log N(phi_t; mu_in, s_in^2) - log N(phi_t; mu_out, s_out^2).
Offline (paper section IV-C, one-sided):  Lambda = log Phi((phi_t - mu_out) / s_out); members have a
smaller loss, hence a larger phi. The log keeps the upper tail resolvable (LeakPro's convention).

Augmented queries (paper section IV-D, "augmentations"): the target and every reference model are
queried on A yaw rotations of the window, the velocity target rotated with it (the training
augmentation includes a uniform yaw, targets/augment.py), so phi is an A-vector per example.
`queries = "per_query"` fits one Gaussian per (example, query) and averages the A log-ratios (the
paper's code); `"multivariate"` fits a per-example A-dimensional location with one A x A covariance
pooled over examples and models (online only). `"single"` uses the unrotated window only.

`statistic = "residual"` (online only): the 2-D residual vector r itself, Gaussian per example with a
per-example location and a covariance pooled over examples and models.

Departures from the paper: (1) the variance options of attacks/mia/gauss.py; (2) yaw rotations only,
not the training's full rotation/scale/skew augmentation, because a yaw rotation is the one that
leaves a window physically plausible; (3) an example with no IN (online) reference model gets
mu_in = mu_out + the median IN-OUT shift over the other examples (and symmetrically); offline, an
example with no OUT model falls back to the OUT statistics pooled over all examples; (4) c is
relative to the median OUT loss of the reference models by default; (5) IN and OUT fits use equally
many models per example, balanced by the interface before the attack sees them (attacks/mia/base.py).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from attacks.mia.base import MiaAttack, Query, Signals
from attacks.mia.gauss import GaussFitConfig, likelihood_ratio, mvn_ratio, relative_offset
from core.config import require

QUERIES = ("auto", "single", "per_query", "multivariate")


@dataclasses.dataclass(frozen=True, kw_only=True)
class LiraConfig(GaussFitConfig):
    """statistic: "logloss" or "residual". queries: "auto" (per_query when augmented signals exist,
    else single), "single", "per_query" or "multivariate". The fit settings: `GaussFitConfig`."""

    statistic: str = "logloss"
    queries: str = "auto"

    def validate(self) -> None:
        super().validate()
        require(self.statistic in ("logloss", "residual"), self, "statistic", self.statistic,
                "must be logloss or residual")
        require(self.statistic == "logloss" or self.mode == "online", self, "statistic", self.statistic,
                "the residual statistic has no one-sided test; use mode=online")
        require(self.queries in QUERIES, self, "queries", self.queries, f"must be one of {QUERIES}")
        require(self.statistic == "logloss" or self.queries in ("auto", "single"), self, "queries",
                self.queries, "the residual statistic uses the unrotated window: use auto or single")
        require(self.queries != "multivariate" or self.mode == "online", self, "queries", self.queries,
                "the multivariate fit is online only")
        require(self.statistic == "logloss" or self.variance in ("auto", "global"), self, "variance",
                self.variance, "the residual statistic uses a pooled covariance: use auto or global")


class Lira(MiaAttack):
    name = "lira"
    config_cls = LiraConfig
    min_references = 2  # a variance needs two models on one side for some example

    def requires(self) -> tuple[str, ...]:
        if self.config.statistic == "residual":
            return ("resid",)
        return ("aug_loss",) if self.config.queries in ("per_query", "multivariate") else ()

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        ins, outs = refs.sides()
        if cfg.statistic == "residual":
            assert query.resid is not None and refs.resid is not None  # checked by MiaAttack.score
            return mvn_ratio(query.resid, refs.resid, ins, outs, cfg.location)
        queries = cfg.queries
        if queries == "auto":
            queries = "per_query" if query.aug_loss is not None and refs.aug_loss is not None else "single"
        c = relative_offset(cfg, refs.loss, outs, refs.usable)
        if queries == "single":
            return self.ratio(-np.log(query.loss + c), -np.log(refs.loss + c), ins, outs)
        assert query.aug_loss is not None and refs.aug_loss is not None
        phi_t, phi = -np.log(query.aug_loss + c), -np.log(refs.aug_loss + c)  # (N, A), (K, N, A)
        if queries == "multivariate":
            return mvn_ratio(phi_t, phi, ins, outs, cfg.location)
        k, n, a = phi.shape
        wide = phi.reshape(k, n * a)  # (K, N, A) -> (K, N * A): one column per (example, query)
        rep = np.repeat  # each example's mask serves its A query columns
        lam = self.ratio(phi_t.reshape(n * a), wide, rep(ins, a, axis=1), rep(outs, a, axis=1))  # (N * A,)
        return lam.reshape(n, a).mean(axis=1)  # (N * A,) -> (N, A) -> (N,)

    def ratio(self, phi_t: np.ndarray, phi: np.ndarray, ins: np.ndarray, outs: np.ndarray) -> np.ndarray:
        """The per-column score from target statistics (C,) and reference statistics (K, C)."""
        return likelihood_ratio(phi_t, phi, ins, outs, self.config)
