"""The headline membership attack pooled over a row's seeds (docs/methods.md section 2.6).

A row run with `--seeds N` trains N banks on the same recordings with different splits and seeds;
each bank scores its own leave-one-out targets. The table's `mia_auc` is then the mean of the N
per-seed AUCs, and its interval the mean of N intervals, neither of which is an interval of the
N-seed experiment. `pool_seeds` pools the recording-level scores of every seed's targets and
reads the AUC and the TPR at low FPR of the pool, with a two-level bootstrap whose outer level is a
(seed, target) model and whose inner level is a recording. Recordings are crossed with models: the
data stay those of the first seed, so one recording is scored by models of every seed, and drawing
it carries its scores from all of them.

Departure from the per-seed numbers: the per-target thresholds behind "success" are not kept with
the scores, so the pool reports no balanced accuracy, only threshold-free rates.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from attacks.mia.evaluate import DEFAULT_FPRS
from attacks.stats import auc, rate_intervals, tpr_at_fpr

FPR_LABELS = {0.01: "tpr_1pct", 0.001: "tpr_01pct"}


def pool_seeds(runs: Sequence[Mapping[str, Any]], *, rng: np.random.Generator, n_boot: int = 1000,
               alpha: float = 0.05, fprs: Sequence[float] = DEFAULT_FPRS) -> dict[str, float | str]:
    """AUC and TPR at each FPR in `fprs`, with (1 - alpha) intervals, of every seed's headline
    recording scores pooled. runs: one per seed, each a `recording_scores` dict (target (U,),
    recording (U,), member (U,), scores {attack: (U,)}, headline). A score that is not finite (an
    attack that did not score a pair) is left out. ValueError when fewer than two runs are given
    or the pool lacks a class."""
    if len(runs) < 2:
        raise ValueError(f"pooling over seeds needs >= 2 runs, got {len(runs)}")
    parts = []
    for i, run in enumerate(runs):
        s = np.asarray(run["scores"][run["headline"]], dtype=float).ravel()  # (U,)
        ok = np.isfinite(s)
        targets = np.asarray(run["target"]).ravel()  # (U,)
        parts.append((s[ok], np.asarray(run["member"], dtype=bool).ravel()[ok],
                      np.asarray(run["recording"]).ravel()[ok], [f"{i}:{t}" for t in targets[ok]]))
    s = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    recordings = np.concatenate([p[2] for p in parts])
    models = np.array([m for p in parts for m in p[3]])
    n_neg = int((~y).sum())
    if n_neg == 0 or n_neg == y.size:
        raise ValueError("the pooled scores hold one class only")
    fpr_min = 1.0 / n_neg
    # no threshold is pooled, so the balanced-accuracy interval rate_intervals also returns is unused
    ci = rate_intervals(s, y, np.zeros_like(y), recordings, fprs=tuple(fprs), n_boot=n_boot, alpha=alpha,
                        rng=rng, clusters=models)
    per_seed = [auc(p[0], p[1]) for p in parts]
    out: dict[str, float | str] = {
        "auc": auc(s, y), "auc_lo": ci["auc"][0], "auc_hi": ci["auc"][1],
        "seed_auc_min": float(min(per_seed)), "seed_auc_max": float(max(per_seed)),
        "n_seeds": float(len(runs)), "n_models": float(np.unique(models).size),
        "n_members": float(y.sum()), "n_nonmembers": float(n_neg),
        "n_nonmember_recordings": float(np.unique(recordings[~y]).size), "fpr_min": fpr_min,
        "attack": "/".join(sorted({str(run["headline"]) for run in runs})),
    }
    for f in fprs:
        label = FPR_LABELS.get(f, f"tpr_{f:g}")
        resolved = f >= fpr_min
        lo, hi = ci[f"tpr_at_{f:g}"]
        out[label] = tpr_at_fpr(s, y, f, alpha)["tpr"] if resolved else float("nan")
        out[f"{label}_lo"], out[f"{label}_hi"] = (lo, hi) if resolved else (float("nan"), float("nan"))
    return out
