"""Scores of several runs of one experiment pooled into one reading (docs/methods.md section 2.7).

A row run with `--seeds N` trains N banks on the same recordings with other splits and seeds. The
table's mean of N per-seed AUCs, with the mean of N per-seed intervals, is not an interval of the
N-seed experiment. `pool_parts` pools the scores of every run's target models and reads the AUC,
and the TPR at low FPR, of the pool, with a two-level bootstrap (`attacks.stats.rate_intervals`):
the outer level is a (run, target) model, the inner a group (a recording for membership inference,
a subject for trajectory recovery). Groups are crossed with models: every seed scores the same
recordings, so drawing one carries its scores from every model of every seed.

The families turn their saved scores into parts (attacks/mia/seeds.py, attacks/tra/evaluate.py).
No threshold is pooled, so there is no balanced accuracy: only threshold-free rates.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from attacks.stats import auc, rate_intervals, tpr_at_fpr

FPR_LABELS = {0.01: "tpr_1pct", 0.001: "tpr_01pct"}


class Part(NamedTuple):
    """One run's scores: scores (U,), member labels (U,), groups (U,) and the model of each (U,)."""

    scores: np.ndarray
    labels: np.ndarray
    groups: np.ndarray
    models: np.ndarray


def part(scores: object, labels: object, groups: object, models: object, run: int) -> Part:
    """A run's scores as a Part, its models named "run:model" apart from other runs', scores that are
    not finite (pairs the attack did not score) left out."""
    s = np.asarray(scores, dtype=float).ravel()  # (U,)
    ok = np.isfinite(s)
    m = np.asarray(models).ravel()[ok]  # (U,) -> (U',)
    return Part(s[ok], np.asarray(labels, dtype=bool).ravel()[ok], np.asarray(groups).ravel()[ok],
                np.array([f"{run}:{x}" for x in m]))


def pool_parts(parts: Sequence[Part], *, rng: np.random.Generator, n_boot: int = 1000, alpha: float = 0.05,
               fprs: Sequence[float] = (0.01, 0.001)) -> dict[str, float]:
    """AUC and TPR at each FPR in `fprs`, with (1 - alpha) intervals, of every part's scores pooled,
    and each run's own AUC range. ValueError when fewer than two parts are given or the pool lacks
    a class."""
    if len(parts) < 2:
        raise ValueError(f"pooling over seeds needs >= 2 runs, got {len(parts)}")
    s, y = np.concatenate([p.scores for p in parts]), np.concatenate([p.labels for p in parts])
    groups, models = np.concatenate([p.groups for p in parts]), np.concatenate([p.models for p in parts])
    n_neg = int((~y).sum())
    if n_neg == 0 or n_neg == y.size:
        raise ValueError("the pooled scores hold one class only")
    fpr_min = 1.0 / n_neg
    # no threshold is pooled, so the balanced-accuracy interval rate_intervals also returns is unused
    ci = rate_intervals(s, y, np.zeros_like(y), groups, fprs=tuple(fprs), n_boot=n_boot, alpha=alpha, rng=rng,
                        clusters=models)
    own = [auc(p.scores, p.labels) for p in parts]
    out = {"auc": auc(s, y), "auc_lo": ci["auc"][0], "auc_hi": ci["auc"][1],
           "seed_auc_min": float(min(own)), "seed_auc_max": float(max(own)),
           "n_seeds": float(len(parts)), "n_models": float(np.unique(models).size),
           "n_members": float(y.sum()), "n_nonmembers": float(n_neg),
           "n_nonmember_groups": float(np.unique(groups[~y]).size), "fpr_min": fpr_min}
    for f in fprs:
        label = FPR_LABELS.get(f, f"tpr_{f:g}")
        resolved = f >= fpr_min
        lo, hi = ci[f"tpr_at_{f:g}"]
        out[label] = tpr_at_fpr(s, y, f, alpha)["tpr"] if resolved else float("nan")
        out[f"{label}_lo"], out[f"{label}_hi"] = (lo, hi) if resolved else (float("nan"), float("nan"))
    return out
