"""The audits' p-values and the gate's family-wise control: a p-value is where the bound crosses the
claim; Holm's procedure agrees with its definition; a gate of many rows does not fail on one
borderline violation, but does on a clear one or on a violation without a p-value."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from attacks.audit.bounds import eps_lb_from_rates, p_value_from_rates
from reports.check import check, holm, significant_violations


@pytest.mark.parametrize(("fp", "fn", "n", "eps"), [(0, 0, 1000, 2.0), (3, 40, 10_000, 3.0), (20, 300, 5000, 1.5),
                                                   (100, 120, 1000, 0.5)])
def test_the_p_value_is_where_the_bound_crosses_the_claim(fp: int, fn: int, n: int, eps: float) -> None:
    p = p_value_from_rates(fp=fp, n_neg=n, fn=fn, n_pos=n, delta=1e-5, eps=eps)
    bound = lambda a: eps_lb_from_rates(fp=fp, n_neg=n, fn=fn, n_pos=n, delta=1e-5, alpha=a)  # noqa: E731
    assert 0.0 < p < 1.0
    assert bound(min(p * 1.001, 0.999)) > eps >= bound(p * 0.999)
    grid = np.geomspace(1e-12, 0.999, 4000)  # the slow way: scan alpha
    first = next(a for a in grid if bound(a) > eps)
    assert first == pytest.approx(p, rel=0.01)


def test_no_evidence_gives_p_one() -> None:
    assert p_value_from_rates(fp=500, n_neg=1000, fn=500, n_pos=1000, delta=1e-5, eps=0.1) == 1.0


def brute_holm(p: list[float], alpha: float) -> list[bool]:
    """Holm by its closed-testing reading: H_i is rejected iff every intersection containing it has
    min p <= alpha / |intersection| (Bonferroni on each intersection)."""
    idx = range(len(p))
    out = []
    for i in idx:
        ok = True
        for k in range(1, len(p) + 1):
            for sub in itertools.combinations(idx, k):
                if i in sub and min(p[j] for j in sub) > alpha / k:
                    ok = False
        out.append(ok)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_holm_agrees_with_closed_testing(seed: int) -> None:
    p = list(np.random.default_rng(seed).uniform(0, 0.06, size=6))
    assert holm(p, 0.05) == brute_holm(p, 0.05)
    assert holm([0.01, 0.04, 0.03, 0.005], 0.05) == [True, False, False, True]


def _row(defense: str, p_step: float | None, verdict: str = "violated") -> dict:
    return {"defense": defense, "eps_target": 1.0, "guarantee": "(eps,delta)-DP", "verdict_step": verdict,
            "p_step": p_step, "verdict_onerun": "inconclusive", "p_onerun": 0.9}


def _baseline(table: list[dict]) -> dict:
    return {"rows": [{"defense": r["defense"], "eps_target": 1.0, "metrics": {}, "verdicts": {}} for r in table]}


def test_a_borderline_violation_among_many_audits_does_not_fail_the_gate_but_a_clear_one_does() -> None:
    table = [_row("a", 0.03)] + [_row(f"ok{i}", 0.8, "not refuted") for i in range(9)]
    assert significant_violations(table) == set() and check(table, _baseline(table)).passed
    table[0]["p_step"] = 1e-6
    assert significant_violations(table) == {(("a", 1.0), "verdict_step")}
    assert any("violated for a proven" in f for f in check(table, _baseline(table)).failures)
    table[0]["p_step"] = None  # a violation whose p-value was not recorded is never waved through
    assert not check(table, _baseline(table)).passed
