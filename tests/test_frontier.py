"""reports/frontier.py and the frontier plot: per eps, the lowest ATE among the claims no audit
refutes, the rows it cannot be told apart from, and the refuted ones; the figure's two panels."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from reports.eps_plots import frontier_plot
from reports.frontier import bar, frontier_sentences, refuted_by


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


def test_the_headline_row_names_the_tuned_setting() -> None:
    from reports.headline import headline_cells
    assert headline_cells({**row("dpsgd", 1.0, 9.0), "tuned": "lr=0.01, C=16"})[0] == "`dpsgd` (lr=0.01, C=16)"
    assert headline_cells({**row("mine", 1.0, 9.0), "tuned": "untuned"})[0] == "`mine` (untuned)"
    assert headline_cells(row("dpsgd", 1.0, 9.0))[0] == "`dpsgd`"  # --tune off: nothing added
