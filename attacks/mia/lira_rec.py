"""`lira_rec`: a recording-level Likelihood Ratio Attack (Carlini et al., S&P 2022, eq. 5, with the
recording as the example), docs/methods.md section 2.4.

The privacy unit of the harness is the recording, so the attack asks LiRA's question of a recording:
per model m and recording r, the signal is the mean over the recording's windows (and over the A yaw
queries when augmented signals exist) of phi = -log(loss + c),
    Phi_m(r) = mean_{n in r, a} phi_m(n, a);
one Gaussian per recording is fitted to Phi over the IN reference models and one over the OUT ones
(online), or the OUT ones only (offline, one-sided), and the target's Phi_t(r) is scored by their
log-ratio. Every window of a recording gets its recording's score, so the recording-level evaluation
(mean over windows) returns it unchanged.

Why a separate attack: `lira` scores windows and the evaluation averages their log-ratios, which
weighs each heavily overlapping window as independent evidence and fits a Gaussian where the
per-window statistic is noisiest. Averaging phi first gives one low-noise statistic per recording,
whose spread across models is what the Gaussian has to describe.

Departures: per-recording variances from a handful of reference models are noisy, so the default
variance is the within-recording variance pooled over recordings ("global"); the fallbacks for
recordings with no IN or OUT reference are those of `lira` (attacks/mia/gauss.py). Needs
recording-level membership: IN/OUT and the balanced references must be constant within a recording.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from attacks.mia.base import MiaAttack, Query, Signals
from attacks.mia.gauss import GaussFitConfig, likelihood_ratio, relative_offset
from core.config import require


@dataclasses.dataclass(frozen=True, kw_only=True)
class LiraRecConfig(GaussFitConfig):
    """queries: "auto" (yaw queries when present), "single" or "augmented". The fit settings:
    `GaussFitConfig`, here with the mean location and the pooled ("global") variance by default."""

    queries: str = "auto"
    location: str = "mean"
    variance: str = "global"

    def validate(self) -> None:
        super().validate()
        require(self.queries in ("auto", "single", "augmented"), self, "queries", self.queries,
                "must be auto, single or augmented")


def recording_means(x: np.ndarray, mask: np.ndarray, inverse: np.ndarray, n_groups: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the mean of x (K, N) over each group's masked entries, and the masked counts (K, G)."""
    k = x.shape[0]
    flat = (np.arange(k)[:, None] * n_groups + inverse[None]).ravel()  # (K, N) -> (K * N,) bin ids
    sums = np.bincount(flat, weights=np.where(mask, x, 0.0).ravel(), minlength=k * n_groups)  # (K, N) -> (K * N,)
    counts = np.bincount(flat, weights=mask.ravel().astype(np.float64), minlength=k * n_groups)  # (K, N) -> (K * N,)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (sums / counts).reshape(k, n_groups), counts.reshape(k, n_groups)  # (K * G,) -> (K, G)


class LiraRec(MiaAttack):
    name = "lira_rec"
    config_cls = LiraRecConfig
    min_references = 2

    def requires(self) -> tuple[str, ...]:
        return ("groups", "aug_loss") if self.config.queries == "augmented" else ("groups",)

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        assert refs.groups is not None  # checked by MiaAttack.score
        ins, outs = refs.sides()
        c = relative_offset(cfg, refs.loss, outs, refs.usable)
        augmented = cfg.queries == "augmented" or (
            cfg.queries == "auto" and query.aug_loss is not None and refs.aug_loss is not None)
        if augmented:
            assert query.aug_loss is not None and refs.aug_loss is not None
            phi_t = -np.log(query.aug_loss + c).mean(axis=1)  # (N, A) -> (N,)
            phi = -np.log(refs.aug_loss + c).mean(axis=2)  # (K, N, A) -> (K, N)
        else:
            phi_t, phi = -np.log(query.loss + c), -np.log(refs.loss + c)
        ids, inverse = np.unique(refs.groups, return_inverse=True)
        g = ids.size
        usable = refs.usable
        rec_phi, n_used = recording_means(phi, usable, inverse, g)  # (K, G)
        n_in = recording_means(ins.astype(np.float64), usable, inverse, g)[0]  # share of IN windows
        sizes = np.bincount(inverse, minlength=g)  # (G,)
        mixed = ((n_used > 0) & (n_used < sizes[None])) | ((n_in > 0) & (n_in < 1))  # (G,) -> (1, G)
        if mixed.any():
            raise ValueError("lira_rec needs recording-level membership: a recording mixes IN and OUT "
                             "windows, or usable and dropped ones, for some reference model")
        used = n_used > 0
        rec_ins, rec_outs = used & (n_in == 1), used & (n_in == 0)
        target = recording_means(phi_t[None], np.ones((1, phi_t.size), bool), inverse, g)[0][0]  # (1, G) -> (G,)
        lam = likelihood_ratio(target, np.where(used, rec_phi, np.nan), rec_ins, rec_outs, cfg)
        return lam[inverse]  # (G,) -> (N,): every window carries its recording's score
