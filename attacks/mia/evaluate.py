"""Evaluation of an MIA attack on one target model, or pooled over several (docs/methods.md section 2.6).

The decision threshold behind "success" (balanced accuracy, the table's "MIA success %") is chosen
without the target's membership labels: the target model is removed, each of the first `n_pseudo`
remaining (shadow) models plays target in turn with the others as its references, their scores and
(shadow) labels are pooled, and the threshold maximizing balanced accuracy on that pool is applied
to the target's scores. The pseudo-targets therefore see one reference model fewer than the real
attack, a small conservative mismatch. AUC, TPR at low FPR and the ROC need no threshold choice and
use the target's labels only as ground truth for scoring the attack.

Uncertainty: every rate comes with a 95% percentile-bootstrap interval that resamples whole
recordings (`attacks.stats.rate_intervals`), since a recording's windows, and its pooled scores from
several leave-one-out targets, are correlated. The sample sizes are reported as pooled units
(`n_members`, `n_nonmembers`) and distinct recordings (`n_member_recordings`,
`n_nonmember_recordings`). `fpr_min` = 1 / n_nonmembers is the smallest FPR the sample resolves;
a TPR at an FPR below it is NaN (reported as n/a), and `tpr_at_fpr_min` is the TPR there.

Recording level: window scores (and membership) are averaged per recording (`groups`); membership
must then be constant within a recording (recording-level IN/OUT splits), else ValueError.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from attacks.mia.base import MiaAttack, Signals
from attacks.stats import (
    AGGREGATIONS,
    aggregate,
    aggregate_by,
    auc,
    balanced_accuracy_of,
    rate_intervals,
    roc_curve,
    threshold_balanced_accuracy,
    tpr_at_fpr,
)

DEFAULT_FPRS = (0.01, 0.001)


def shadow_scores(
    attack: MiaAttack, signals: Signals, target: int, n_pseudo: int = 4, *, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(scores, labels) of the attack against up to n_pseudo shadow models, never using `target`;
    seed: the run's (`MiaAttack.score`)."""
    sub = signals.without(target)  # the target model (and its keep row) is gone entirely
    n = min(n_pseudo, sub.n_models)
    if n < 1 or sub.n_models - 1 < attack.references_needed():
        raise ValueError(
            f"{attack.name}: choosing a threshold on shadows needs >= {attack.references_needed() + 1} "
            f"shadow models besides the target, got {sub.n_models}"
        )
    return [(attack.score(sub, p, seed=seed), sub.keep[p]) for p in range(n)]


def _group(scores: np.ndarray, labels: np.ndarray, groups: np.ndarray, how: str = "mean"
           ) -> tuple[np.ndarray, np.ndarray]:
    """Recording-level scores (window scores reduced by `how`, `attacks.stats.AGGREGATIONS`) and
    labels; labels must be constant per recording."""
    g_scores, ids = aggregate_by(scores, groups, how)
    g_frac, _ = aggregate(labels.astype(np.float64), groups)
    mixed = (g_frac > 0) & (g_frac < 1)
    if mixed.any():
        raise ValueError(
            f"recording-level evaluation needs recording-level membership; groups {ids[mixed][:5].tolist()} "
            "mix member and non-member windows"
        )
    return g_scores, g_frac > 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class Scored:
    """One level of one target: scores, labels, the recording of each unit, and the shadow choices."""

    scores: np.ndarray
    labels: np.ndarray
    units: np.ndarray  # (U,) recording (bootstrap group) of each scored unit
    threshold: float
    shadow_success: float
    shadow_auc: float
    aggregation: str = "mean"  # how the recording level reduced the window scores (chosen on shadows)


def _with_groups(signals: Signals, groups: np.ndarray | None) -> Signals:
    if groups is None:
        return signals
    groups = np.asarray(groups)
    if groups.shape != (signals.n_examples,):
        raise ValueError(f"groups {groups.shape} must be ({signals.n_examples},)")
    return dataclasses.replace(signals, groups=groups)


def score_levels(attack: MiaAttack, signals: Signals, target: int, n_pseudo: int, *,
                 seed: int) -> dict[str, Scored]:
    """Per level ("window", and "recording" when signals carry groups): the target's scores and
    labels, the shadow-chosen threshold, and the shadow pool's balanced accuracy and AUC there.
    seed: the run's, from which every attack draw comes (`MiaAttack.score`)."""
    scores, labels = attack.score(signals, target, seed=seed), signals.keep[target]
    pseudo = shadow_scores(attack, signals, target, n_pseudo, seed=seed)
    groups = signals.groups
    units = np.arange(signals.n_examples) if groups is None else groups
    levels = {"window": ((scores, labels, units), pseudo, "mean")}
    if groups is not None:
        how, pseudo_rec = _best_aggregation(pseudo, groups)
        g_s, g_y = _group(scores, labels, groups, how)
        levels["recording"] = ((g_s, g_y, np.unique(groups)), pseudo_rec, how)
    out = {}
    for level, ((s, y, u), shadow, how) in levels.items():
        sh_s = np.concatenate([p[0] for p in shadow])
        sh_y = np.concatenate([p[1] for p in shadow])
        thr = threshold_balanced_accuracy(sh_s, sh_y)
        out[level] = Scored(s, y, u, thr, balanced_accuracy_of(sh_s >= thr, sh_y), auc(sh_s, sh_y), how)
    return out


def choose_aggregation(pseudo: Sequence[tuple[np.ndarray, np.ndarray]], groups: np.ndarray) -> str:
    """The recording aggregation (`AGGREGATIONS`) with the highest pooled recording-level AUC on the
    threshold pseudo-targets' (scores, labels): shadow models, never the scored target, so the choice
    reads no label it is scored on. Ties go to the earlier entry ("mean" first)."""
    return _best_aggregation(pseudo, groups)[0]


def _best_aggregation(pseudo: Sequence[tuple[np.ndarray, np.ndarray]], groups: np.ndarray
                      ) -> tuple[str, list[tuple[np.ndarray, np.ndarray]]]:
    """`choose_aggregation`'s choice and the pseudo-targets' recording-level (scores, labels) under
    it, which the threshold is then chosen on (computed once)."""
    best: tuple[str, list[tuple[np.ndarray, np.ndarray]]] | None = None
    best_auc = -np.inf
    for how in AGGREGATIONS:
        rec = [_group(s, y, groups, how) for s, y in pseudo]
        a = auc(np.concatenate([r[0] for r in rec]), np.concatenate([r[1] for r in rec]))
        if a > best_auc + 1e-12:
            best, best_auc = (how, rec), a
    if best is None:  # no AUC defined on the pseudo-targets: the mean, as the tie rule gives
        return AGGREGATIONS[0], [_group(s, y, groups, AGGREGATIONS[0]) for s, y in pseudo]
    return best


def metrics(scores: np.ndarray, labels: np.ndarray, pred: np.ndarray, units: np.ndarray, *,
            fprs: Sequence[float], n_boot: int, alpha: float, rng: np.random.Generator,
            clusters: np.ndarray | None = None) -> dict:
    """Threshold-free metrics of (scores, labels), balanced accuracy of `pred`, sample sizes, and
    recording-bootstrap intervals of every rate (two-level, targets then recordings, when `clusters`
    gives each unit's target)."""
    fpr, tpr, _ = roc_curve(scores, labels)
    n_neg = int((~labels).sum())
    fpr_min = 1.0 / n_neg
    ci = rate_intervals(scores, labels, pred, units, fprs=(*fprs, fpr_min), n_boot=n_boot, alpha=alpha, rng=rng,
                        clusters=clusters)
    out: dict = {
        "auc": auc(scores, labels), "auc_lo": ci["auc"][0], "auc_hi": ci["auc"][1],
        "success": balanced_accuracy_of(pred, labels), "success_lo": ci["success"][0],
        "success_hi": ci["success"][1],
        "advantage": float(np.max(np.abs(tpr - fpr))),
        "n_members": int(labels.sum()), "n_nonmembers": n_neg,
        "n_member_recordings": int(np.unique(units[labels]).size),
        "n_nonmember_recordings": int(np.unique(units[~labels]).size),
        "fpr_min": fpr_min,
        "fpr": fpr, "tpr": tpr,
    }
    # explicit keys: a nominal FPR may equal fpr_min (100 or 1000 non-members)
    for key, f in [*((f"tpr_at_{f:g}_fpr", f) for f in fprs), ("tpr_at_fpr_min", fpr_min)]:
        point = tpr_at_fpr(scores, labels, f, alpha)
        resolved = f >= fpr_min
        lo, hi = ci[f"tpr_at_{f:g}"]
        out[key] = {"tpr": point["tpr"] if resolved else float("nan"), "lo": lo if resolved else float("nan"),
                    "hi": hi if resolved else float("nan"), "threshold": point["threshold"],
                    "fpr": point["fpr"], "resolvable_fpr": fpr_min}
    return out


def pool(per_target: Sequence[dict[str, Scored]], *, fprs: Sequence[float] = DEFAULT_FPRS, alpha: float = 0.05,
         n_boot: int = 1000, seed: int = 0) -> dict:
    """Per level, the metrics of scores and labels pooled over the given targets' `score_levels`.

    Each target keeps its own shadow-chosen threshold (its shadows exclude it); "success" is the
    balanced accuracy of the pooled predictions. With one target the bootstrap resamples recordings;
    with several it is two-level: the targets are drawn with replacement, and the recordings
    (each carrying its scores from every drawn target), so the interval holds the spread between
    targets that pooling would hide. Each target's own AUC is kept too: `auc_target_mean`, `_min`,
    `_max` (NaN for a target whose scores hold one class only).
    """
    out: dict = {}
    for i, level in enumerate(per_target[0]):
        rows = [pt[level] for pt in per_target]
        s = np.concatenate([r.scores for r in rows])
        y = np.concatenate([r.labels for r in rows])
        u = np.concatenate([r.units for r in rows])
        pred = np.concatenate([r.scores >= r.threshold for r in rows])
        clusters = None if len(rows) == 1 else np.repeat(np.arange(len(rows)), [r.scores.size for r in rows])
        own = np.array([auc(r.scores, r.labels) if 0 < r.labels.sum() < r.labels.size else np.nan for r in rows])
        rng = np.random.default_rng([seed, i])
        out[level] = {
            **metrics(s, y, pred, u, fprs=fprs, n_boot=n_boot, alpha=alpha, rng=rng, clusters=clusters),
            **{f"auc_target_{k}": float(f(own)) if np.isfinite(own).any() else float("nan")
               for k, f in (("mean", np.nanmean), ("min", np.nanmin), ("max", np.nanmax))},
            "aggregations": [r.aggregation for r in rows],
            "thresholds": [float(r.threshold) for r in rows],
            "shadow_success": float(np.mean([r.shadow_success for r in rows])),
            "shadow_auc": float(np.mean([r.shadow_auc for r in rows])),
        }
    return out


def evaluate_attack(
    attack: MiaAttack, signals: Signals, target: int, *, groups: np.ndarray | None = None,
    n_pseudo: int = 4, fprs: Sequence[float] = DEFAULT_FPRS, alpha: float = 0.05, n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """Metrics of `attack` against model `target`: {"window": {...}, "recording": {...} if groups}.

    Each level has the keys of `metrics` plus threshold, shadow_success and shadow_auc.
    """
    scored = score_levels(attack, _with_groups(signals, groups), target, n_pseudo, seed=seed)
    out: dict = {"attack": attack.name, "target": int(target)}
    for level, m in pool([scored], fprs=fprs, alpha=alpha, n_boot=n_boot, seed=seed).items():
        out[level] = {**m, "threshold": m["thresholds"][0]}
    return out


def leave_one_out(
    attack: MiaAttack, signals: Signals, targets: Sequence[int], groups: np.ndarray | None = None, *,
    n_pseudo: int = 4, fprs: Sequence[float] = DEFAULT_FPRS, alpha: float = 0.05, n_boot: int = 1000,
    seed: int = 0,
) -> dict:
    """`pool` over several target models, each scored by `score_levels`; costs (1 + n_pseudo) attack
    runs per target."""
    if len(targets) == 0 or len(set(targets)) != len(targets):
        raise ValueError(f"targets must be distinct and non-empty, got {list(targets)}")
    signals = _with_groups(signals, groups)
    per_target = [score_levels(attack, signals, int(t), n_pseudo, seed=seed) for t in targets]
    out: dict = {"attack": attack.name, "targets": [int(t) for t in targets]}
    return {**out, **pool(per_target, fprs=fprs, alpha=alpha, n_boot=n_boot, seed=seed)}


def selection_auc(attack: MiaAttack, signals: Signals, exclude: Sequence[int], pseudo: Sequence[int], *,
                  seed: int) -> dict:
    """Per level, the AUC of `attack` pooled over the models `pseudo` playing target, with the models
    in `exclude` removed from the signals entirely (their keep rows are never read): the statistic on
    which the headline attack is chosen without the labels of the scored targets."""
    keepers = [m for m in range(signals.n_models) if m not in set(exclude)]
    sub = signals.select(keepers)
    pos = [keepers.index(p) for p in pseudo]
    runs = [(attack.score(sub, p, seed=seed), sub.keep[p]) for p in pos]
    out = {"window": auc(np.concatenate([s for s, _ in runs]), np.concatenate([y for _, y in runs]))}
    if signals.groups is not None:
        rec = [_group(s, y, signals.groups) for s, y in runs]
        out["recording"] = auc(np.concatenate([s for s, _ in rec]), np.concatenate([y for _, y in rec]))
    return out
