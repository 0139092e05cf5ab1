"""Membership-inference metrics (attacks/mia_metrics.py): hand-computed cases and library cross-checks."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from sklearn.metrics import roc_auc_score

from attacks.mia_metrics import (
    aggregate,
    auc,
    balanced_accuracy,
    clopper_pearson,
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
