"""Audit statistics (attacks/audit/bounds.py, attacks/audit/one_run.py): hand-computed values and scipy, slow-vs-fast
comparisons, monotonicity and the sample-size ceiling. The step game is tests/test_step_audit.py."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from attacks.audit.bounds import eps_lb_from_rates, max_certifiable_from_rates
from attacks.audit.one_run import (
    best_one_run_guesses,
    eps_lb_one_run,
    max_certifiable_one_run,
    one_run_counts,
    one_run_p_value,
)
from attacks.audit.step import choose_threshold

# -- one-run (Steinke, Nasr, Jagielski 2023) ---------------------------------------------------------

def test_one_run_reference_values():
    # worked numbers of docs/audits.md section 4
    assert eps_lb_one_run(m=1000, r=100, v=100, delta=1e-5) == pytest.approx(3.47, abs=0.01)
    assert eps_lb_one_run(m=1000, r=100, v=90, delta=1e-5) == pytest.approx(1.63, abs=0.01)
    assert eps_lb_one_run(m=1000, r=1000, v=700, delta=1e-5) == pytest.approx(0.73, abs=0.01)
    assert eps_lb_one_run(m=5000, r=500, v=450, delta=1e-5) == pytest.approx(1.94, abs=0.01)
    # delta = 0 has a closed form: q* = beta^(1/r), eps = log(q*/(1 - q*))
    q = 0.05 ** (1 / 100)
    assert eps_lb_one_run(m=1000, r=100, v=100, delta=0.0) == pytest.approx(math.log(q / (1 - q)), abs=1e-6)


def test_one_run_p_value_matches_slow_formula():
    for m, r, v, e in [(1000, 100, 100, 3.0), (1000, 100, 90, 1.5), (500, 60, 41, 0.4), (20, 7, 3, 2.0)]:
        q = math.exp(e) / (1 + math.exp(e))
        tail = stats.binom.sf(v - 1, r, q)
        cdf = stats.binom.cdf
        worst = max((cdf(v - 1, r, q) - cdf(v - 1 - i, r, q)) / i for i in range(1, v + 1))
        slow = min(1.0, tail + 2 * m * 1e-5 * worst)
        assert one_run_p_value(m=m, r=r, v=v, eps=e, delta=1e-5) == pytest.approx(slow, rel=1e-8, abs=1e-14)
    assert one_run_p_value(m=10, r=5, v=0, eps=1.0, delta=1e-5) == 1.0


def test_one_run_monotone_and_ceiling():
    prev = -1.0
    for v in range(50, 101, 10):  # more correct guesses -> larger bound
        e = eps_lb_one_run(m=1000, r=100, v=v, delta=1e-5)
        assert e >= prev
        prev = e
    assert eps_lb_one_run(m=1000, r=100, v=50, delta=1e-5) == 0.0  # chance accuracy certifies nothing
    ceiling = max_certifiable_one_run(m=1000, delta=1e-5, beta=0.05)
    for r, v in [(100, 100), (1000, 1000), (300, 290), (10, 10)]:
        assert eps_lb_one_run(m=1000, r=r, v=v, delta=1e-5) <= ceiling + 1e-9
    assert ceiling == pytest.approx(eps_lb_one_run(m=1000, r=1000, v=1000, delta=1e-5), abs=1e-6)


def test_one_run_counts_by_hand():
    s = np.array([5.0, 4.0, 3.0, 2.0, 1.0, 0.0])
    inc = np.array([True, False, True, False, False, True])
    # top 2 guessed in: one right; bottom 3 guessed out: scores 2, 1 right, 0 wrong
    assert one_run_counts(s, inc, 2, 3) == (5, 3)


def test_best_one_run_guesses_valid_choices():
    rng = np.random.default_rng(0)
    inc = rng.random(600) < 0.5
    res = best_one_run_guesses(rng.normal(size=600) + 3.0 * inc, inc, delta=1e-5)
    assert res.eps_lb == res.holdout.eps_lb > 1.0
    assert res.holdout.m == 300 and res.bonferroni.m == 600
    assert res.bonferroni.beta < res.holdout.beta
    for c in (res.holdout, res.bonferroni):
        assert c.eps_lb <= c.max_certifiable + 1e-9
        assert c.eps_lb == pytest.approx(eps_lb_one_run(m=c.m, r=c.r, v=c.v, delta=1e-5, beta=c.beta))
    # under the null (scores carry no information) the bound is 0 in (nearly) every run
    hits = sum(best_one_run_guesses(rng.normal(size=200), rng.random(200) < 0.5, delta=1e-5).eps_lb > 0
               for _ in range(10))
    assert hits <= 1


# -- Clopper-Pearson bound from FPR / FNR ----------------------------------------------------------

def test_rates_hand_computed():
    fpr_hi = stats.beta.ppf(0.975, 3 + 1, 200 - 3)  # CP_hi(3, 200, alpha / 2)
    fnr_hi = stats.beta.ppf(0.975, 50 + 1, 150 - 50)  # CP_hi(50, 150, alpha / 2)
    want = max(math.log((1 - 1e-5 - fnr_hi) / fpr_hi), math.log((1 - 1e-5 - fpr_hi) / fnr_hi), 0.0)
    got = eps_lb_from_rates(fp=3, n_neg=200, fn=50, n_pos=150, delta=1e-5)
    assert got == pytest.approx(want, rel=1e-12) and got > 1.0
    # worked numbers of docs/audits.md section 2 (1000 IN, 1000 OUT, delta 1e-5)
    n = {"n_neg": 1000, "n_pos": 1000, "delta": 1e-5}
    assert eps_lb_from_rates(fp=1, fn=500, **n) == pytest.approx(4.43, abs=0.01)
    assert eps_lb_from_rates(fp=0, fn=900, **n) == pytest.approx(3.10, abs=0.01)
    assert max_certifiable_from_rates(n_neg=1000, n_pos=1000, delta=1e-5) == pytest.approx(5.60, abs=0.01)
    # fp = n_neg: the upper bound is 1; a useless test certifies 0
    assert eps_lb_from_rates(fp=100, n_neg=100, fn=0, n_pos=100, delta=1e-5) == 0.0
    assert eps_lb_from_rates(fp=50, n_neg=100, fn=50, n_pos=100, delta=1e-5) == 0.0


def test_rates_monotone_and_ceiling():
    ceiling = max_certifiable_from_rates(n_neg=500, n_pos=500, delta=1e-5)
    prev = math.inf
    for fp in range(0, 60, 5):  # more errors -> smaller bound, never above the ceiling
        e = eps_lb_from_rates(fp=fp, n_neg=500, fn=10, n_pos=500, delta=1e-5)
        assert e <= prev and e <= ceiling
        prev = e
    assert max_certifiable_from_rates(n_neg=5000, n_pos=5000, delta=1e-5) > ceiling


def test_threshold_choice_matches_brute_force():
    rng = np.random.default_rng(1)
    y = rng.random(300) < 0.5
    s = np.round(rng.normal(size=300) + 1.5 * y, 1)  # ties on purpose
    thr, eps = choose_threshold(s, y, delta=1e-5, alpha=0.05)
    brute = max(eps_lb_from_rates(fp=int(((s >= t) & ~y).sum()), n_neg=int((~y).sum()),
                                  fn=int(((s < t) & y).sum()), n_pos=int(y.sum()), delta=1e-5)
                for t in np.r_[np.unique(s), np.inf])
    assert eps == pytest.approx(brute, rel=1e-12)
    fp, fn = int(((s >= thr) & ~y).sum()), int(((s < thr) & y).sum())
    assert eps_lb_from_rates(fp=fp, n_neg=int((~y).sum()), fn=fn, n_pos=int(y.sum()), delta=1e-5) == eps
