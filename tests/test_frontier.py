"""reports/frontier.py and the frontier plot: per eps, the lowest ATE among the claims no audit
refutes, the rows it cannot be told apart from, and the refuted ones; the figure's two panels."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from core.errors import InputError
from core.results import Row
from pipeline.notes import render_block
from reports.eps_plots import frontier_plot
from reports.frontier import bar, difference, frontier_sentences, mean_interval, refuted_by
from reports.notes import KeptFolder


def row(defense: str, eps: float | None, ate: float | None, sd: float | None = 1.0, *, step: str = "not refuted",
        onerun: str = "inconclusive", **extra: object) -> dict:
    return {"defense": defense, "eps_target": eps, "ate": ate, "ate_sd": sd, "verdict_step": step,
            "verdict_onerun": onerun, "eps_claimed": eps, "eps_lb_step": 1.0, "eps_lb_step_max": 11.8,
            "eps_step_claimed": 2.0 if eps else None, "ate_naive": 30.0, **extra}


def test_the_sentence_names_the_best_unrefuted_row_and_what_it_cannot_be_told_apart_from() -> None:
    table = [row("none", None, 5.0), row("a", 1.0, 10.0), row("b", 1.0, 8.0, step="violated"),
             row("c", 1.0, 11.5), row("d", 1.0, 20.0), row("e", 1.0, None, None, diverged="shadow 1 at epoch 2"),
             row("a", 2.0, 9.0, onerun="violated"), row("c", 2.0, 12.0)]
    one, two = frontier_sentences(table)
    assert one.startswith("eps 1: lowest ATE among the claims no audit refutes: `a` 10.00 m (sd 1.00)")
    assert "not told apart: `c` 11.50 m (sd 1.00)" in one and "`d`" not in one  # 10 m more: told apart
    assert "refuted, so not compared: `b` (step audit)" in one and "no ATE (`e`: diverged)" in one
    assert "`c` 12.00 m" in two and "`a` (one-run audit)" in two  # a lower ATE, but its claim is refuted


def test_the_bar_is_the_seed_sd_when_there_are_seeds_and_nothing_refuted_is_a_lower_bound_of_zero() -> None:
    assert bar({"ate_sd": 1.0, "ate_std": 0.3}) == 0.3 and bar({"ate_sd": 1.0, "ate_std": None}) == 1.0
    assert refuted_by(row("a", 1.0, 1.0, step="inconclusive", onerun="not refuted")) == []
    assert refuted_by(row("a", 1.0, 1.0, step="violated", onerun="violated")) == ["step", "one-run"]
    assert frontier_sentences([row("none", None, 5.0)]) == []


def test_the_plot_has_both_panels_and_is_skipped_without_an_eps(tmp_path: Path) -> None:
    assert not frontier_plot([row("none", None, 5.0)], tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()
    table = [row("none", None, 5.0)] + [row(d, e, a * e ** -0.3) for d, a in (("x", 12.0), ("y", 9.0))
                                        for e in (0.5, 1.0, 2.0, 4.0)]
    assert frontier_plot(table, tmp_path / "frontier.png")
    img = np.asarray(Image.open(tmp_path / "frontier.png").convert("L"), dtype=float)
    h, w = img.shape
    assert w > 1.8 * h  # two panels side by side
    left, right = img[:, : w // 2], img[:, w // 2:]
    assert (left < 128).mean() > 0.01 and (right < 128).mean() > 0.01  # both panels drew ink


def test_a_diverged_row_is_marked_at_the_top_of_both_panels(tmp_path: Path) -> None:
    """A defense whose training diverged has no ATE; the figure still shows it (an x at the top of each
    panel), and a grid where every row diverged still gets its figure."""
    lost = row("g", 0.5, None, None, diverged="target at epoch 2", eps_lb_step=8.0)
    assert frontier_plot([{**lost, "ate_naive": None}], tmp_path / "lost.png")  # no ATE at all: a linear axis
    table = [row("none", None, 5.0)] + [row("x", e, 12.0 * e ** -0.3) for e in (1.0, 2.0, 4.0)]
    frontier_plot(table, tmp_path / "kept.png")
    frontier_plot(table + [lost], tmp_path / "both.png")
    kept, both = (np.asarray(Image.open(tmp_path / f).convert("L"), dtype=float) for f in ("kept.png", "both.png"))

    def ink_at_top(img: np.ndarray) -> list[int]:  # inside each panel, below its title: the x marks and names
        h, w = img.shape
        top = img[int(0.08 * h): int(0.2 * h)]
        panels = (slice(0, int(0.40 * w)), slice(int(0.45 * w), int(0.80 * w)))
        return [int((top[:, panel] < 128).sum()) for panel in panels]

    assert all(b > k + 20 for b, k in zip(ink_at_top(both), ink_at_top(kept), strict=True))

    # two rows that diverged at the same audited eps: the second mark and name sit below the first,
    # where a mark drawn over the first would add no ink
    twin = row("g", 1.0, None, None, diverged="target at epoch 3", eps_lb_step=8.0)
    frontier_plot(table + [lost, twin], tmp_path / "twins.png")
    twins = np.asarray(Image.open(tmp_path / "twins.png").convert("L"), dtype=float)
    assert ink_at_top(twins)[1] > ink_at_top(both)[1] + 20


def test_the_headline_row_names_the_tuned_setting() -> None:
    from reports.headline import headline_cells
    assert headline_cells({**row("dpsgd", 1.0, 9.0), "tuned": "lr=0.01, C=16"})[0] == "`dpsgd` (lr=0.01, C=16)"
    assert headline_cells({**row("mine", 1.0, 9.0), "tuned": "untuned"})[0] == "`mine` (untuned)"
    assert headline_cells(row("dpsgd", 1.0, 9.0))[0] == "`dpsgd`"  # --tune off: nothing added


def test_the_ate_interval_is_students_t_on_the_mean_and_the_difference_is_welchs() -> None:
    from scipy import stats

    rng = np.random.default_rng(7)
    a, b = rng.normal(10.0, 2.0, size=5), rng.normal(8.0, 1.0, size=9)

    def as_row(x: np.ndarray, **extra: object) -> dict:
        return {"ate": float(x.mean()), "ate_sd": float(x.std(ddof=1)), "ate_n": float(len(x)), **extra}

    lo, hi = mean_interval(as_row(a))
    want = stats.t.interval(0.95, len(a) - 1, loc=a.mean(), scale=stats.sem(a))
    assert (lo, hi) == pytest.approx(want, rel=1e-12)
    d, dlo, dhi = difference(as_row(a), as_row(b))
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)  # from the raw samples
    assert d == pytest.approx(a.mean() - b.mean()) and (dlo, dhi) == pytest.approx((ci.low, ci.high), rel=1e-9)
    # several seeds: the sd over seeds and their count, not the bank's
    seeds = {"ate": 10.0, "ate_std": 1.0, "seeds": 4, "ate_sd": 9.0, "ate_n": 16.0}
    assert mean_interval(seeds) == pytest.approx(stats.t.interval(0.95, 3, loc=10.0, scale=0.5))
    assert mean_interval({"ate": 1.0, "ate_sd": 1.0, "ate_n": 1.0}) is None  # one model: no interval
    assert difference(as_row(a), {"ate": None}) is None


def test_the_ate_interval_covers_the_true_mean_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(11)
    hits = 0
    for _ in range(2000):  # 4 models a bank, as the frontier run keeps
        x = rng.normal(5.0, 1.5, size=4)
        lo, hi = mean_interval({"ate": float(x.mean()), "ate_sd": float(x.std(ddof=1)), "ate_n": 4.0})
        hits += lo <= 5.0 <= hi
    assert abs(hits / 2000 - 0.95) < 0.015  # binomial sd at n = 2000 is 0.005


FRONTIER = (("none", None, 6.0, 0.5, None), ("gani", 1.0, 7.0, 0.5, 11.8), ("dpsgd", 1.0, 12.0, 0.6, 0.1),
            ("gani-dp", 1.0, 7.3, 0.6, 0.2), ("gani", 2.0, None, None, None), ("dpsgd", 2.0, 9.0, 0.5, 0.2))


def _frontier_folder(jobs: tuple = FRONTIER, *, path: str = "results/frontier", tune: str = "off",
                     chosen: str = "") -> KeptFolder:
    rows = []
    for defense, eps, ate, sd, lb in jobs:
        def add(component: str, metric: str, value: float | str, defense: str = defense,
                eps: float | None = eps) -> None:
            rows.append(Row(defense=defense, eps_target=eps, seed=0, component=component, metric=metric, value=value))

        if ate is None:
            add("run", "diverged", "bank model 1 at epoch 3")
            continue
        add("utility.bank", "ate", ate)
        add("utility.bank", "ate_sd", sd)
        add("utility.bank", "n_models", 4.0)
        if lb is not None:
            add("audit.step", "eps_lb", lb)
            add("audit.step", "verdict", "violated" if lb > 3 else "inconclusive")
        if chosen:
            add("tuning", "tuned", chosen)
            add("tuning", "trials", 8.0)
            add("tuning", "failed_trials", 1.0)
            add("run", "time_tune_s", 412.4)
    return KeptFolder(path=path, config={"profile": "default", "tune": {"mode": tune}}, provenance={"commit": "abc"},
                      rows=tuple(rows), differs=())


def test_the_frontier_block_shows_intervals_and_compares_the_reference_at_equal_eps() -> None:
    block = render_block("frontier results/frontier ref=gani", [_frontier_folder()])
    assert "| 1.0 | `dpsgd` | off (`--tune off`) | -- | 12.00 [" in block and "| 4 models |" in block
    lines = [line for line in block.splitlines() if line.startswith("- eps 1: `gani` minus")]
    assert len(lines) == 1
    assert "minus `dpsgd` -5.00 m [" in lines[0]
    assert "(`gani` lower; `gani`'s claim is refuted (step audit))" in lines[0]
    assert "minus `gani-dp` -0.30 m [" in lines[0] and "not told apart" in lines[0]
    assert "- eps 2: `gani` has no ATE (diverged)." in block
    assert "refuted, so not compared: `gani` (step audit)" in block  # the frontier's own sentence
    assert "against each defense" not in render_block("frontier results/frontier", [_frontier_folder()])


@pytest.mark.parametrize("spec, message", [("frontier results/frontier eps=1", "the third part is ref=NAME"),
                                            ("frontier results/frontier ref=mine", "no row of 'mine'")])
def test_a_bad_frontier_spec_is_refused_naming_the_part(spec: str, message: str) -> None:
    with pytest.raises(InputError, match=message):
        render_block(spec, [_frontier_folder()])


def test_a_job_run_tuned_and_with_tune_off_stands_beside_itself_and_the_frontier_reads_the_tuned() -> None:
    tuned = _frontier_folder(path="results/frontier/tuned", tune="public", chosen="lr=0.01, C=16")
    off = _frontier_folder((("dpsgd", 1.0, 14.0, 0.6, 0.1),), path="results/frontier/untuned")
    block = render_block("frontier results/frontier ref=gani", [tuned, off])
    table_lines = [line for line in block.splitlines() if line.startswith("| ")]
    assert table_lines[-1].startswith("| 1.0 | `dpsgd` | off (`--tune off`) | -- | 14.00 [")  # untuned last
    assert "| 1.0 | `dpsgd` | lr=0.01, C=16 | 8 trials, 1 failed, 412 s | 12.00 [" in block
    from core.intervals import fieller_independent
    _, lo, hi = fieller_independent((12.0, 0.6, 4), (14.0, 0.6, 4))  # both banks: sd 0.6 over 4 models
    assert 0.6 < lo < 12 / 14 < hi < 1  # so this ratio is told apart from both 0.6 and 1
    assert "- `dpsgd` eps 1: tuned (lr=0.01, C=16) 12.00 m against 14.00 m with `--tune off`, a ratio of " \
           f"0.86 [{lo:.2f}, {hi:.2f}]; difference -2.00 m [" in block
    assert "minus `dpsgd` -5.00 m [" in block  # the comparison reads the tuned dpsgd, not the untuned one
    with pytest.raises(InputError, match="is in both"):  # two tuned folders holding one job still clash
        render_block("frontier results/frontier", [tuned, _frontier_folder(path="results/frontier/b", tune="public")])
