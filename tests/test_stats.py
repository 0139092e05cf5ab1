"""Shared statistics (attacks/stats.py): hand-computed cases, library cross-checks, slow references."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from sklearn.metrics import roc_auc_score

from attacks.stats import (
    AGGREGATIONS,
    aggregate,
    aggregate_by,
    auc,
    balanced_accuracy,
    balanced_accuracy_of,
    bootstrap_interval,
    clopper_pearson,
    clopper_pearson_lower,
    clopper_pearson_upper,
    rate_intervals,
    roc_curve,
    threshold_balanced_accuracy,
    tpr_at_fpr,
)


# -- metrics: hand-computed cases ----------------------------------------------------------------
def test_roc_and_auc_hand_case_with_ties() -> None:
    s = np.array([0.9, 0.8, 0.8, 0.3, 0.1])
    y = np.array([1, 1, 0, 0, 1])
    fpr, tpr, thr = roc_curve(s, y)
    np.testing.assert_allclose(fpr, [0, 0, 0.5, 1, 1])
    np.testing.assert_allclose(tpr, [0, 1 / 3, 2 / 3, 2 / 3, 1])
    np.testing.assert_allclose(thr, [np.inf, 0.9, 0.8, 0.3, 0.1])
    assert auc(s, y) == pytest.approx(7 / 12)  # pairs: 1 + 1 + 0.5 (tie) + 1 + 0 + 0 out of 6


def test_auc_matches_pairwise_count_and_sklearn() -> None:
    rng = np.random.default_rng(1)
    s = rng.integers(0, 8, size=300).astype(float)  # many ties
    y = rng.random(300) < 0.4
    pos, neg = s[y], s[~y]
    pairwise = ((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])).mean()
    assert auc(s, y) == pytest.approx(pairwise, abs=1e-12)
    assert auc(s, y) == pytest.approx(roc_auc_score(y, s), abs=1e-12)


def test_tpr_at_fpr_hand_case() -> None:
    neg = np.arange(10) / 10.0  # 0.0 .. 0.9
    pos = np.array([0.95, 0.85, 0.5, 0.05])
    s, y = np.r_[neg, pos], np.r_[np.zeros(10), np.ones(4)]
    r = tpr_at_fpr(s, y, 0.1)  # at most one false positive (0.9): threshold 0.85 catches 2 of 4
    assert (r["tpr"], r["threshold"], r["fpr"], r["resolvable_fpr"]) == (0.5, 0.85, 0.1, 0.1)
    assert (r["lo"], r["hi"]) == pytest.approx((stats.beta.ppf(0.025, 2, 3), stats.beta.ppf(0.975, 3, 2)))
    r0 = tpr_at_fpr(s, y, 0.0)
    assert (r0["tpr"], r0["threshold"], r0["fpr"]) == (0.25, 0.95, 0.0)
    assert tpr_at_fpr(s, y, 1.0)["tpr"] == 1.0


def test_clopper_pearson_known_values() -> None:
    assert clopper_pearson(5, 10) == pytest.approx((0.187086, 0.812914), abs=1e-6)
    assert clopper_pearson(0, 10) == pytest.approx((0.0, 0.308497), abs=1e-6)
    assert clopper_pearson(10, 10) == pytest.approx((0.691503, 1.0), abs=1e-6)
    # k = 0: the upper limit solves (1 - p)^n = alpha / 2
    assert clopper_pearson(0, 50, 0.1)[1] == pytest.approx(1 - 0.05 ** (1 / 50))
    lo, hi = clopper_pearson(np.array([0, 5, 10]), 10)
    np.testing.assert_allclose(lo, [0.0, 0.187086, 0.691503], atol=1e-6)
    with pytest.raises(ValueError):
        clopper_pearson(11, 10)


def test_balanced_accuracy_hand_case() -> None:
    s, y = np.array([0.1, 0.4, 0.6, 0.9]), np.array([0, 1, 0, 1])
    assert balanced_accuracy(s, y, 0.5) == 0.5  # tpr 1/2, tnr 1/2
    assert balanced_accuracy(s, y, 0.35) == 0.75  # tpr 1, tnr 1/2
    assert balanced_accuracy(s, y, np.inf) == 0.5


def test_threshold_balanced_accuracy_hand_and_brute_force() -> None:
    s, y = np.array([0.1, 0.2, 0.6, 0.7, 0.3]), np.array([0, 0, 1, 1, 1])
    assert threshold_balanced_accuracy(s, y) == pytest.approx(0.25)  # separates perfectly
    assert threshold_balanced_accuracy(-s, y) == np.inf  # anti-correlated: predict nobody
    rng = np.random.default_rng(2)
    s = rng.normal(size=400) + (y2 := rng.random(400) < 0.3)
    t = threshold_balanced_accuracy(s, y2)
    best = max(balanced_accuracy(s, y2, c) for c in np.r_[np.inf, s])
    assert balanced_accuracy(s, y2, t) == pytest.approx(best)


def test_aggregate_hand_case() -> None:
    g_scores, ids = aggregate(np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array(["b", "a", "b", "a", "c"]))
    assert ids.tolist() == ["a", "b", "c"]
    np.testing.assert_allclose(g_scores, [3.0, 2.0, 5.0])


def test_metrics_refuse_one_class_and_nan() -> None:
    with pytest.raises(ValueError):
        auc(np.array([0.1, 0.2]), np.array([1, 1]))
    with pytest.raises(ValueError):
        auc(np.array([np.nan, 0.2]), np.array([0, 1]))


# -- AUC is exact, the one-sided bounds agree with the two-sided interval ---------------------------

def test_auc_equals_the_mann_whitney_count_exactly() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        s = rng.integers(0, 6, size=40).astype(float)  # many ties
        y = rng.random(40) < 0.4
        pos, neg = s[y], s[~y]
        wins = sum((p > n) + 0.5 * (p == n) for p in pos for n in neg)  # the slow, obvious count
        assert auc(s, y) == wins / (len(pos) * len(neg))
    assert auc(np.r_[np.ones(7), np.zeros(9)], np.r_[np.ones(7), np.zeros(9)].astype(bool)) == 1.0


def test_one_sided_bounds_are_the_two_sided_interval_at_half_alpha() -> None:
    k, n = np.array([0, 3, 10, 20]), 20
    lo, hi = clopper_pearson(k, n, 0.1)
    np.testing.assert_allclose(clopper_pearson_lower(k, n, 0.05), lo)
    np.testing.assert_allclose(clopper_pearson_upper(k, n, 0.05), hi)
    # the defining property: P[Binom(n, hi) <= k] = a, and hi = 1 at k = n
    for kk, h in zip(k[:-1], clopper_pearson_upper(k[:-1], n, 0.05), strict=True):
        assert stats.binom.cdf(kk, n, h) == pytest.approx(0.05, abs=1e-9)
    assert clopper_pearson_upper(n, n, 0.05) == 1.0 and clopper_pearson_lower(0, n, 0.05) == 0.0


def test_balanced_accuracy_of_predictions_matches_the_threshold_form() -> None:
    rng = np.random.default_rng(2)
    s, y = rng.normal(size=50), rng.random(50) < 0.5
    assert balanced_accuracy_of(s >= 0.1, y) == balanced_accuracy(s, y, 0.1)


# -- the grouped bootstrap -------------------------------------------------------------------------

def _slow_bootstrap(statistic, groups, n_boot, alpha, rng):
    """Resample groups one by one in a plain loop: the obviously correct version."""
    ids = sorted(set(groups.tolist()))
    by_group = {g: [i for i in range(len(groups)) if groups[i] == g] for g in ids}
    values = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(ids), size=len(ids))
        idx = np.array([i for j in pick for i in by_group[ids[j]]])
        v = statistic(idx)
        if np.isfinite(v):
            values.append(v)
    return tuple(np.quantile(values, [alpha / 2, 1 - alpha / 2]))


def test_bootstrap_matches_a_slow_loop_and_resamples_whole_groups() -> None:
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(12), rng.integers(1, 6, size=12))  # unequal group sizes
    x = rng.normal(size=groups.size) + groups * 0.1
    stat = lambda idx: float(x[idx].mean())  # noqa: E731
    fast = bootstrap_interval(stat, groups, n_boot=300, rng=np.random.default_rng(9))
    slow = _slow_bootstrap(stat, groups, 300, 0.05, np.random.default_rng(9))
    assert fast == pytest.approx(slow, abs=1e-12)
    seen = []
    bootstrap_interval(lambda idx: seen.append(idx) or 0.0, groups, n_boot=20, rng=np.random.default_rng(1))
    for idx in seen:  # a resample holds each drawn group whole: its size is a sum of group sizes
        counts = np.bincount(groups[idx], minlength=12)
        sizes = np.bincount(groups, minlength=12)
        assert np.all(counts % sizes == 0)


def test_rate_intervals_match_explicit_resamples() -> None:
    # the weighted O(N) resample against concatenating the drawn recordings and recomputing
    rng = np.random.default_rng(2)
    groups = np.repeat(np.arange(30), rng.integers(1, 5, size=30))
    y = np.repeat(rng.random(30) < 0.5, np.bincount(groups))
    s = np.round(rng.normal(size=groups.size) + 0.8 * y, 1)  # rounded: many ties
    pred = s > 0.3
    fast = rate_intervals(s, y, pred, groups, fprs=(0.05, 0.2), n_boot=300, rng=np.random.default_rng(7))
    draw = np.random.default_rng(7)
    vals = []
    for _ in range(300):
        pick = draw.integers(0, 30, size=30)
        idx = np.concatenate([np.flatnonzero(groups == g) for g in pick])
        if y[idx].all() or not y[idx].any():
            continue
        vals.append([auc(s[idx], y[idx]), balanced_accuracy_of(pred[idx], y[idx]),
                     tpr_at_fpr(s[idx], y[idx], 0.05)["tpr"], tpr_at_fpr(s[idx], y[idx], 0.2)["tpr"]])
    lo, hi = np.quantile(np.array(vals), [0.025, 0.975], axis=0)
    got = [fast[k] for k in ("auc", "success", "tpr_at_0.05", "tpr_at_0.2")]
    np.testing.assert_allclose([g[0] for g in got], lo, atol=1e-12)
    np.testing.assert_allclose([g[1] for g in got], hi, atol=1e-12)
    with pytest.raises(ValueError, match="groups"):
        rate_intervals(s, y, pred, groups[:-1], fprs=(0.1,), rng=rng)


def test_two_level_rate_intervals_match_explicit_resamples() -> None:
    # targets (clusters) crossed with recordings: each resample draws recordings, then targets, and a
    # unit appears (draws of its recording) x (draws of its target) times
    rng = np.random.default_rng(3)
    n_rec, n_tgt = 25, 4
    rec = np.tile(np.arange(n_rec), n_tgt)
    tgt = np.repeat(np.arange(n_tgt), n_rec)
    y = rng.random(rec.size) < 0.5
    s = np.round(rng.normal(size=rec.size) + (0.3 + 0.4 * tgt) * y, 1)  # targets leak unequally
    pred = s > 0.4
    fast = rate_intervals(s, y, pred, rec, fprs=(0.1,), n_boot=200, rng=np.random.default_rng(5), clusters=tgt)
    draw = np.random.default_rng(5)
    vals = []
    for _ in range(200):
        c_rec = np.bincount(draw.integers(0, n_rec, size=n_rec), minlength=n_rec)
        c_tgt = np.bincount(draw.integers(0, n_tgt, size=n_tgt), minlength=n_tgt)
        idx = np.repeat(np.arange(rec.size), c_rec[rec] * c_tgt[tgt])
        if y[idx].all() or not y[idx].any():
            continue
        vals.append([auc(s[idx], y[idx]), balanced_accuracy_of(pred[idx], y[idx]),
                     tpr_at_fpr(s[idx], y[idx], 0.1)["tpr"]])
    lo, hi = np.quantile(np.array(vals), [0.025, 0.975], axis=0)
    got = [fast[k] for k in ("auc", "success", "tpr_at_0.1")]
    np.testing.assert_allclose([g[0] for g in got], lo, atol=1e-12)
    np.testing.assert_allclose([g[1] for g in got], hi, atol=1e-12)
    with pytest.raises(ValueError, match="clusters"):
        rate_intervals(s, y, pred, rec, fprs=(), rng=rng, clusters=tgt[:-1])


def test_two_level_interval_holds_the_spread_between_targets() -> None:
    # 8 targets, half leak strongly and half not at all: the pooled AUC's recording-only interval
    # hides that the leak depends on the target; the two-level one is wider by a stated margin
    rng = np.random.default_rng(11)
    n_rec, n_tgt = 200, 8
    rec = np.tile(np.arange(n_rec), n_tgt)
    tgt = np.repeat(np.arange(n_tgt), n_rec)
    y = np.tile(rng.random(n_rec) < 0.5, n_tgt)
    s = rng.normal(size=rec.size) + np.where(tgt % 2 == 0, 1.5, 0.0) * y
    pred = s > 0.5
    one = rate_intervals(s, y, pred, rec, fprs=(), n_boot=400, rng=np.random.default_rng(1))
    two = rate_intervals(s, y, pred, rec, fprs=(), n_boot=400, rng=np.random.default_rng(1), clusters=tgt)
    assert (two["auc"][1] - two["auc"][0]) > 1.5 * (one["auc"][1] - one["auc"][0])


@pytest.mark.parametrize("how", AGGREGATIONS)
def test_aggregate_by_matches_a_per_group_loop(how: str) -> None:
    rng = np.random.default_rng(4)
    s, g = rng.random(300), rng.integers(0, 17, size=300)
    got, ids = aggregate_by(s, g, how)
    want = []
    for i in ids:
        x = np.sort(s[g == i])
        n = x.size
        if how == "mean":
            want.append(x.mean())
        elif how == "trim20":
            cut = int(np.floor(0.2 * n))
            want.append(x[cut:n - cut].mean())
        else:
            want.append(x[n - max(1, int(np.floor(0.25 * n))):].mean())
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_array_equal(ids, np.unique(g))
    with pytest.raises(ValueError, match="aggregation"):
        aggregate_by(s, g, "median")


def test_bootstrap_covers_the_mean_of_clustered_data() -> None:
    # 200 clusters of 5 strongly correlated units: a unit-level interval would be too narrow
    hits, width_group, width_unit = 0, [], []
    for rep in range(60):
        rng = np.random.default_rng(100 + rep)
        groups = np.repeat(np.arange(40), 5)
        x = rng.normal(size=40)[groups] + 0.1 * rng.normal(size=200)  # true mean 0
        mean = lambda idx, x=x: float(x[idx].mean())  # noqa: E731
        lo, hi = bootstrap_interval(mean, groups, n_boot=200, rng=rng)
        hits += lo <= 0.0 <= hi
        width_group.append(hi - lo)
        ulo, uhi = bootstrap_interval(mean, np.arange(200), n_boot=200, rng=rng)
        width_unit.append(uhi - ulo)
    assert hits >= 51  # 95% nominal; 51 of 60 is below the 1st percentile of Binom(60, 0.95)
    assert np.mean(width_group) > 1.8 * np.mean(width_unit)  # sqrt(5) ~ 2.2 wider when clustered


def test_bootstrap_drops_undefined_resamples_and_refuses_bad_input() -> None:
    groups = np.arange(4)
    y = np.array([True, False, False, False])
    lo, hi = bootstrap_interval(lambda idx: float(y[idx].mean()) if y[idx].any() else float("nan"), groups,
                                n_boot=200, rng=np.random.default_rng(3))
    assert 0 < lo <= hi <= 1
    with pytest.raises(ValueError):
        bootstrap_interval(lambda idx: 0.0, np.array([]), rng=np.random.default_rng(0))


def test_fieller_paired_is_the_set_of_ratios_a_t_test_does_not_reject() -> None:
    from scipy import stats as sps

    from core.intervals import fieller_paired
    rng = np.random.default_rng(7)
    b = rng.uniform(8.0, 16.0, size=9)
    a = 0.8 * b + rng.normal(0.0, 1.0, size=9)  # paired: a tracks b
    ratio, lo, hi = fieller_paired(a, b)
    assert ratio == pytest.approx(a.mean() / b.mean())
    grid = np.linspace(0.0, 2.0, 200_001)  # the slow way: test every ratio r on a - r b
    d = a[None, :] - grid[:, None] * b[None, :]  # (R, n)
    t = d.mean(axis=1) / (d.std(axis=1, ddof=1) / np.sqrt(len(a)))  # (R,)
    kept = grid[np.abs(t) <= sps.t.ppf(0.975, len(a) - 1)]
    assert (lo, hi) == pytest.approx((kept.min(), kept.max()), abs=2e-5)
    assert lo < ratio < hi
    _, lo, hi = fieller_paired(np.array([1.0, 2.0, 0.5, 1.5]), np.array([1.0, -1.0, 2.0, -1.5]))
    assert np.isnan(lo) and np.isnan(hi)  # a denominator not told apart from 0: unbounded


def test_fieller_independent_is_the_set_of_ratios_welchs_test_does_not_reject() -> None:
    from scipy import stats as sps

    from core.intervals import fieller_independent
    a, b = (12.08, 0.95, 4), (14.13, 0.96, 4)
    ratio, lo, hi = fieller_independent(a, b)
    assert ratio == pytest.approx(12.08 / 14.13)
    va, vb = a[1] ** 2 / a[2], b[1] ** 2 / b[2]
    r2vb = ratio ** 2 * vb
    dof = (va + r2vb) ** 2 / (va ** 2 / (a[2] - 1) + r2vb ** 2 / (b[2] - 1))
    grid = np.linspace(0.0, 2.0, 200_001)  # the slow way: Welch's t of a - r b at every ratio r
    t = np.abs(a[0] - grid * b[0]) / np.sqrt(va + grid ** 2 * vb)  # (R,)
    kept = grid[t <= sps.t.ppf(0.975, dof)]
    assert (lo, hi) == pytest.approx((kept.min(), kept.max()), abs=2e-5)
    assert lo < ratio < hi
    _, lo, hi = fieller_independent((1.0, 1.0, 3), (0.5, 2.0, 3))  # mean_b not told apart from 0
    assert np.isnan(lo) and np.isnan(hi)
