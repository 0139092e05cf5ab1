"""reports/tuning.py's trend lines: a defense searched at several eps, its bank ATE at the highest eps
against the lowest, checked against a by-hand Welch computation; jobs without a search, and a
defense searched at one eps, give no line."""
from __future__ import annotations

import math

from scipy import stats

from core.results import Row
from reports.tuning import eps_trend_lines, tuning_block


def _job(defense: str, eps: float | None, mean: float, sd: float, n: float, *, searched: bool = True) -> list[Row]:
    def row(component: str, metric: str, value: object) -> Row:
        return Row(defense=defense, eps_target=eps, seed=0, component=component, metric=metric, value=value)
    trial = [row("tuning.trial", "0.setting", "lr=1"), row("tuning.trial", "0.val_ate", mean)] if searched else []
    return trial + [row("utility.bank", "ate", mean), row("utility.bank", "ate_sd", sd),
                    row("utility.bank", "n_models", n)]


def test_the_trend_is_the_highest_eps_against_the_lowest_with_welch() -> None:
    rows = (_job("dpsgd", 0.5, 14.0, 1.3, 4.0) + _job("dpsgd", 2.0, 30.0, 1.0, 4.0) + _job("dpsgd", 8.0, 10.0, 1.8, 5.0)
            + _job("dpsgd", 16.0, 1.0, 0.1, 4.0, searched=False)  # not searched: not the highest eps
            + _job("gani", 1.0, 9.0, 1.0, 4.0) + _job("none", None, 6.0, 1.0, 4.0))
    lines = eps_trend_lines(rows)
    assert len(lines) == 1  # gani at one eps and none without eps have no trend
    va, vb = 1.8**2 / 5, 1.3**2 / 4
    dof = (va + vb) ** 2 / (va**2 / 4 + vb**2 / 3)
    half = stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    assert lines[0] == (f"- `dpsgd` (seed 0): bank ATE at eps 8 minus eps 0.5: -4.00 m [{-4 - half:+.2f}, "
                        f"{-4 + half:+.2f}], a fall of {4 / 1.8:.2f} times the larger bank sd "
                        "(1.80 m; 5 and 4 models).")
    assert lines[0] in tuning_block(rows)


def test_a_rise_is_called_a_rise_and_a_bank_without_spread_is_left_out() -> None:
    rows = _job("dpsgd", 1.0, 10.0, 1.0, 4.0) + _job("dpsgd", 4.0, 13.0, 2.0, 4.0)
    assert "a rise of 1.50 times" in eps_trend_lines(rows)[0]
    one_model = _job("dpsgd", 1.0, 10.0, 1.0, 4.0) + _job("dpsgd", 4.0, 13.0, math.nan, 1.0)
    assert eps_trend_lines(one_model) == []
