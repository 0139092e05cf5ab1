"""Statistics shared by every attack family: ROC, AUC, Clopper-Pearson, balanced accuracy, bootstrap.

Convention: a higher score means "more likely a member" (or "canary present"); a threshold t
predicts positive iff score >= t. ROC points are taken at every distinct score, so tied scores move
together (no arbitrary tie-breaking by sort order). AUC is the trapezoid area under that ROC, which
equals the Mann-Whitney probability P(s_pos > s_neg) + 0.5 P(tie) (docs/methods.md section 2.7).

Intervals: Clopper-Pearson (exact binomial), two-sided for reported rates and one-sided for the
audits' error rates (docs/audits.md section 2). A TPR interval counts the positives above a
threshold chosen on the same scores, so it ignores that selection: it describes the sampling error
of the positives only. `resolvable_fpr` = 1 / n_negatives: below it an FPR of zero cannot be told
apart from one false positive. `bootstrap_interval` resamples whole groups (recordings), for rates
whose units are correlated within a group.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

from core.intervals import clopper_pearson, clopper_pearson_lower, clopper_pearson_upper


def _check(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).ravel()  # (*) -> (N,)
    y = np.asarray(labels).ravel()  # (*) -> (N,)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in length")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores contain NaN or infinity")
    if y.dtype != bool:
        if not np.all((y == 0) | (y == 1)):
            raise ValueError("labels must be boolean or 0/1")
        y = y.astype(bool)
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == y.size:
        raise ValueError(f"need both members and non-members, got {n_pos} of {y.size} members")
    return s, y


def _roc_counts(s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True/false positive counts at thresholds +inf and every distinct score, descending."""
    order = np.argsort(-s, kind="stable")
    s_sorted, y_sorted = s[order], y[order]
    tp = np.cumsum(y_sorted)
    fp = np.cumsum(~y_sorted)
    # keep the last position of each run of equal scores: all ties are in or out together
    last = np.r_[s_sorted[1:] != s_sorted[:-1], True]
    tp = np.r_[0, tp[last]]
    fp = np.r_[0, fp[last]]
    thresholds = np.r_[np.inf, s_sorted[last]]
    return tp, fp, thresholds


def roc_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC points (fpr, tpr, thresholds), from (0, 0) at +inf to (1, 1) at the lowest score."""
    s, y = _check(scores, labels)
    tp, fp, thresholds = _roc_counts(s, y)
    n_pos = int(y.sum())
    return fp / (y.size - n_pos), tp / n_pos, thresholds


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (ties count one half), exact: the trapezoids are summed on integer
    counts and divided once, so a perfect separation is exactly 1.0."""
    s, y = _check(scores, labels)
    tp, fp, _ = _roc_counts(s, y)
    n_pos = int(y.sum())
    area = int(np.sum(np.diff(fp) * (tp[1:] + tp[:-1])))  # twice the area in count units
    return area / (2 * n_pos * (y.size - n_pos))


def tpr_at_fpr(scores: np.ndarray, labels: np.ndarray, fpr: float, alpha: float = 0.05) -> dict:
    """Highest TPR among thresholds whose FPR is <= `fpr`, with a Clopper-Pearson interval.

    Returns tpr, lo, hi, threshold (predict member iff score >= threshold), the achieved fpr, and
    resolvable_fpr = 1 / n_negatives.
    """
    if not 0 <= fpr <= 1:
        raise ValueError(f"fpr={fpr} must be in [0, 1]")
    s, y = _check(scores, labels)
    tp, fp, thresholds = _roc_counts(s, y)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    # fp is non-decreasing: the last point with fp <= fpr * n_neg has the highest tpr
    idx = int(np.searchsorted(fp, fpr * n_neg * (1 + 1e-12), side="right") - 1)
    lo, hi = clopper_pearson(int(tp[idx]), n_pos, alpha)
    return {
        "tpr": float(tp[idx] / n_pos),
        "lo": lo,
        "hi": hi,
        "threshold": float(thresholds[idx]),
        "fpr": float(fp[idx] / n_neg),
        "resolvable_fpr": 1.0 / n_neg,
    }


def balanced_accuracy_of(pred: np.ndarray, labels: np.ndarray) -> float:
    """(TPR + TNR) / 2 of boolean predictions against boolean labels (both classes present)."""
    pred, y = np.asarray(pred, dtype=bool), np.asarray(labels, dtype=bool)
    return float(0.5 * (pred[y].mean() + (~pred[~y]).mean()))


def balanced_accuracy(scores: np.ndarray, labels: np.ndarray, threshold: float) -> float:
    """(TPR + TNR) / 2 of the rule "member iff score >= threshold"."""
    s, y = _check(scores, labels)
    return balanced_accuracy_of(s >= threshold, y)


def threshold_balanced_accuracy(scores_shadow: np.ndarray, labels_shadow: np.ndarray) -> float:
    """The threshold maximizing balanced accuracy on (shadow) scores and labels.

    Returned as the midpoint between the chosen distinct score and the next lower one, so that it
    gives the same predictions on these scores and does not sit on a tie of new scores; +inf
    (nobody is a member) or -inf (everybody is) at the ends.
    """
    s, y = _check(scores_shadow, labels_shadow)
    tp, fp, thresholds = _roc_counts(s, y)
    n_pos = int(y.sum())
    ba = 0.5 * (tp / n_pos + 1.0 - fp / (y.size - n_pos))
    idx = int(np.argmax(ba))  # first maximum: the most conservative (highest) threshold
    if idx == 0:
        return float("inf")
    if idx == len(thresholds) - 1:
        return float("-inf")
    return float(0.5 * (thresholds[idx] + thresholds[idx + 1]))


def advantage(scores: np.ndarray, labels: np.ndarray) -> float:
    """Membership advantage max_t |TPR - FPR| (Yeom et al.; TF-Privacy's attacker advantage)."""
    fpr, tpr, _ = roc_curve(scores, labels)
    return float(np.max(np.abs(tpr - fpr)))


def aggregate(scores: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean score per group (recording): returns (group_scores, group_ids), ids sorted ascending."""
    s = np.asarray(scores, dtype=np.float64).ravel()  # (*) -> (N,)
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    if s.shape != g.shape:
        raise ValueError(f"scores {s.shape} and groups {g.shape} differ in length")
    group_ids, inverse = np.unique(g, return_inverse=True)
    sums = np.bincount(inverse, weights=s, minlength=group_ids.size)
    counts = np.bincount(inverse, minlength=group_ids.size)
    return sums / counts, group_ids


# how a recording's window scores become one score; the MIA picks one per attack and target on its
# threshold pseudo-targets (attacks/mia/evaluate.py). "trim20": the mean of the middle 60 %;
# "top25": the mean of the highest quarter (at least one window)
AGGREGATIONS = ("mean", "trim20", "top25")


def aggregate_by(scores: np.ndarray, groups: np.ndarray, how: str) -> tuple[np.ndarray, np.ndarray]:
    """Per group (recording), the window scores reduced by `how` (one of `AGGREGATIONS`); returns
    (group_scores, group_ids), ids sorted ascending. "mean" is `aggregate`."""
    if how not in AGGREGATIONS:
        raise ValueError(f"aggregation {how!r}: one of {AGGREGATIONS}")
    if how == "mean":
        return aggregate(scores, groups)
    s = np.asarray(scores, dtype=np.float64).ravel()  # (*) -> (N,)
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    if s.shape != g.shape:
        raise ValueError(f"scores {s.shape} and groups {g.shape} differ in length")
    group_ids, inverse = np.unique(g, return_inverse=True)
    order = np.lexsort((s, inverse))  # by group, then ascending score
    counts = np.bincount(inverse, minlength=group_ids.size)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    rank = np.arange(s.size) - np.repeat(starts, counts)  # 0-based rank of each sorted unit in its group
    n = counts[inverse[order]]
    if how == "trim20":
        cut = np.floor(0.2 * n)
        use = (rank >= cut) & (rank < n - cut)
    else:
        use = rank >= n - np.maximum(1, np.floor(0.25 * n))
    sums = np.bincount(inverse[order], weights=np.where(use, s[order], 0.0), minlength=group_ids.size)
    used = np.bincount(inverse[order], weights=use.astype(np.float64), minlength=group_ids.size)
    return sums / used, group_ids


def bootstrap_interval(statistic: Callable[[np.ndarray], float], groups: np.ndarray, *, n_boot: int = 1000,
                       alpha: float = 0.05, rng: np.random.Generator) -> tuple[float, float]:
    """Percentile (1 - alpha) interval of `statistic` under resampling whole groups with replacement.

    groups: (N,) group id of each unit (e.g. the recording of each pooled score). `statistic` gets an
    index array into the N units (a resample, duplicates included) and returns a number; resamples
    on which it is undefined (it returns NaN, e.g. one class missing) are dropped.
    """
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    if g.size == 0 or n_boot < 1 or not 0 < alpha < 1:
        raise ValueError(f"need units, n_boot >= 1 and alpha in (0, 1); got {g.size}, {n_boot}, {alpha}")
    ids, inverse = np.unique(g, return_inverse=True)
    members = np.argsort(inverse, kind="stable")  # unit indices sorted by group
    starts = np.r_[0, np.cumsum(np.bincount(inverse, minlength=ids.size))]
    values = np.empty(n_boot)
    for b in range(n_boot):
        pick = rng.integers(0, ids.size, size=ids.size)  # groups drawn with replacement
        idx = np.concatenate([members[starts[i]:starts[i + 1]] for i in pick])
        values[b] = statistic(idx)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return float("nan"), float("nan")
    lo, hi = np.quantile(values, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def rate_intervals(scores: np.ndarray, labels: np.ndarray, pred: np.ndarray, groups: np.ndarray, *,
                   fprs: tuple[float, ...], n_boot: int = 1000, alpha: float = 0.05,
                   rng: np.random.Generator, clusters: np.ndarray | None = None) -> dict[str, tuple[float, float]]:
    """Percentile (1 - alpha) intervals of AUC, balanced accuracy of `pred` and TPR at each FPR in
    `fprs`, resampling whole groups (recordings) with replacement.

    Same resampling as `bootstrap_interval`, computed with integer weights (how often each unit's
    group was drawn) on one fixed sort of the scores, so a resample costs O(N) instead of a sort.
    clusters: optional (N,) outer level (the target model that scored each unit): a two-level
    bootstrap then draws the clusters with replacement and, independently, the groups, and a unit
    weighs (draws of its cluster) x (draws of its group). The variation between targets then enters
    the interval instead of being averaged away; groups and clusters are crossed (a recording is
    scored by several targets), so neither nests in the other.
    Keys: "auc", "success", "tpr_at_<f>" for f in fprs. Resamples without both classes are dropped.
    """
    s, y = _check(scores, labels)
    pred = np.asarray(pred, dtype=bool).ravel()  # (*) -> (N,)
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    c = None if clusters is None else np.asarray(clusters).ravel()  # (*) -> (N,)
    if pred.shape != s.shape or g.shape != s.shape or n_boot < 1 or not 0 < alpha < 1:
        raise ValueError(f"pred {pred.shape} and groups {g.shape} must match scores {s.shape}; "
                         f"n_boot >= 1 and alpha in (0, 1), got {n_boot}, {alpha}")
    if c is not None and c.shape != s.shape:
        raise ValueError(f"clusters {c.shape} must match scores {s.shape}")
    ids, inverse = np.unique(g, return_inverse=True)
    c_ids, c_inverse = (None, None) if c is None else np.unique(c, return_inverse=True)
    order = np.argsort(-s, kind="stable")
    s_sorted = s[order]
    run = np.r_[0, np.cumsum(s_sorted[1:] != s_sorted[:-1])]  # descending tie-run id of each sorted unit
    n_runs = int(run[-1]) + 1
    y_sorted, pred_sorted, inv_sorted = y[order], pred[order], inverse[order]
    c_sorted = None if c_inverse is None else c_inverse[order]
    values = np.full((n_boot, 2 + len(fprs)), np.nan)
    for b in range(n_boot):
        counts = np.bincount(rng.integers(0, ids.size, size=ids.size), minlength=ids.size)
        w = counts[inv_sorted].astype(np.float64)  # (N,) weight of each sorted unit
        if c_sorted is not None:
            assert c_ids is not None
            w = w * np.bincount(rng.integers(0, c_ids.size, size=c_ids.size), minlength=c_ids.size)[c_sorted]
        wp = np.bincount(run, weights=w * y_sorted, minlength=n_runs)
        wn = np.bincount(run, weights=w * ~y_sorted, minlength=n_runs)
        n_pos, n_neg = wp.sum(), wn.sum()
        if n_pos == 0 or n_neg == 0:
            continue
        tp, fp = np.cumsum(wp), np.cumsum(wn)
        values[b, 0] = float(np.sum(wp * (n_neg - fp + 0.5 * wn)) / (n_pos * n_neg))
        hit_pos = np.sum(w * (y_sorted & pred_sorted)) / n_pos
        hit_neg = np.sum(w * (~y_sorted & ~pred_sorted)) / n_neg
        values[b, 1] = 0.5 * (hit_pos + hit_neg)
        tp, fp = np.r_[0.0, tp], np.r_[0.0, fp]
        for j, f in enumerate(fprs):
            idx = int(np.searchsorted(fp, f * n_neg * (1 + 1e-12), side="right") - 1)
            values[b, 2 + j] = tp[idx] / n_pos
    names = ["auc", "success", *[f"tpr_at_{f:g}" for f in fprs]]
    kept = values[np.isfinite(values[:, 0])]
    if kept.size == 0:
        return {k: (float("nan"), float("nan")) for k in names}
    lo, hi = np.quantile(kept, [alpha / 2, 1 - alpha / 2], axis=0)  # (B, S) -> (S,) each
    return {k: (float(lo[j]), float(hi[j])) for j, k in enumerate(names)}


def cluster_mean_interval(values: np.ndarray, groups: np.ndarray, *, n_boot: int = 1000, alpha: float = 0.05,
                          rng: np.random.Generator) -> tuple[float, float]:
    """Percentile (1 - alpha) interval of the mean of `values`, resampling whole groups with replacement.

    The same resampling as `bootstrap_interval` with the statistic "mean", computed with integer group
    weights: one resample costs O(groups) after one pass over the units.
    """
    v = np.asarray(values, dtype=np.float64).ravel()  # (*) -> (N,)
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    if v.size == 0 or g.shape != v.shape or n_boot < 1 or not 0 < alpha < 1:
        raise ValueError(f"need values and groups of one length (> 0), n_boot >= 1 and alpha in (0, 1); "
                         f"got {v.shape}, {g.shape}, {n_boot}, {alpha}")
    ids, inverse = np.unique(g, return_inverse=True)
    sums = np.bincount(inverse, weights=v, minlength=ids.size)  # (G,)
    sizes = np.bincount(inverse, minlength=ids.size).astype(np.float64)  # (G,)
    counts = rng.multinomial(ids.size, np.full(ids.size, 1.0 / ids.size), size=n_boot)  # (n_boot, G)
    means = (counts @ sums) / (counts @ sizes)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of b and c discordant pairs (a binomial test of b in b + c at
    1/2); 1.0 when no pair is discordant."""
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got {b}, {c}")
    if b + c == 0:
        return 1.0
    return float(stats.binomtest(int(b), int(b + c), 0.5).pvalue)


def cluster_binomial_interval(hits: np.ndarray, groups: np.ndarray, alpha: float = 0.05) -> tuple[float, float]:
    """(1 - alpha) interval of a rate whose trials are correlated within groups: Clopper-Pearson at the
    effective sample size n_eff = p (1 - p) / var, var the cluster-robust variance of the mean
    (Korn & Graubard 1998; without their small-sample degrees-of-freedom factor). n_eff is capped at
    n; at p = 0 or 1 the plain n is used (var is 0 there); one trial per group gives exactly n."""
    h = np.asarray(hits, dtype=np.float64).ravel()  # (*) -> (N,)
    g = np.asarray(groups).ravel()  # (*) -> (N,)
    if h.size == 0 or g.shape != h.shape:
        raise ValueError(f"need hits and groups of one length (> 0), got {h.shape}, {g.shape}")
    n, p = h.size, float(h.mean())
    ids, inverse = np.unique(g, return_inverse=True)
    n_eff = float(n)
    if 0.0 < p < 1.0 and ids.size > 1:
        resid = np.bincount(inverse, weights=h - p, minlength=ids.size)  # (G,) per-group sum of h - p
        var = float(np.sum(resid ** 2)) / n ** 2  # = p (1 - p) / n when each group holds one trial
        if var > 0:
            n_eff = min(float(n), p * (1.0 - p) / var)
    lo = clopper_pearson_lower(p * n_eff, n_eff, alpha / 2)
    hi = clopper_pearson_upper(p * n_eff, n_eff, alpha / 2)
    return float(lo), float(hi)
