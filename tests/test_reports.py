"""Tables from results.jsonl (golden files), the CI gate's baseline and check, and plot arrays on disk."""
from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from core.arrays import load_arrays, save_arrays
from core.errors import InputError
from core.results import Row, read_rows
from reports.check import PROVEN, check, make_baseline, read_baseline, write_baseline
from reports.columns import views
from reports.table import (
    _context,
    build_table,
    frontier_block,
    status_line,
    to_csv,
    to_latex,
    to_markdown,
    write_tables,
)

GOLDEN = Path(__file__).parent / "golden"


def golden_rows() -> list[Row]:
    return read_rows(GOLDEN / "results.jsonl")


def test_golden_results_give_exactly_the_expected_csv_latex_and_markdown() -> None:
    table = build_table(golden_rows())
    assert to_csv(table) == (GOLDEN / "table.csv").read_text()
    assert to_latex(table) == (GOLDEN / "table.tex").read_text()
    assert to_markdown(table) + frontier_block(table) == (GOLDEN / "table.md").read_text()


def test_csv_has_the_design_columns_in_order_and_fractions_in_unit_interval() -> None:
    lines = to_csv(build_table(golden_rows())).splitlines()
    header = lines[0].split(",")
    required = ["defense", "eps_target", "delta", "guarantee", "privacy_unit", "eps_claimed", "eps_claimed_pld",
                "eps_claimed_printed", "eps_claimed_printed_epochs", "eps_claimed_lemma", "eps_step_claimed_printed",
                "eps_step_claimed_lemma", "verdict_step_printed", "verdict_step_lemma", "verdict_onerun_printed",
                "verdict_onerun_printed_epochs", "verdict_onerun_lemma", "eps_step_claimed",
                "eps_lb_onerun", "eps_lb_onerun_max", "eps_onerun_claimed", "eps_lb_onerun_fdp",
                "eps_lb_onerun_fdp_max", "onerun_score",
                "eps_lb_step", "eps_lb_step_max", "eps_lb_step_gdp",
                "p_step", "form_p", "power_step", "power_onerun", "p_onerun",
                "verdict_onerun", "verdict_step", "mia_attack", "mia_success", "mia_success_lo", "mia_success_hi",
                "mia_auc", "mia_auc_lo", "mia_auc_hi", "mia_auc_target_mean", "mia_auc_target_min",
                "mia_auc_target_max", "mia_auc_seeds", "mia_auc_seeds_lo", "mia_auc_seeds_hi", "mia_tpr_1pct_seeds",
                "mia_tpr_1pct_seeds_lo", "mia_tpr_1pct_seeds_hi", "mia_seeds_models", "mia_seeds_nonmembers",
                "mia_aggregation", "mia_tpr_1pct", "mia_tpr_1pct_lo", "mia_tpr_1pct_hi",
                "mia_tpr_01pct", "mia_fpr_min", "mia_nonmembers", "mia_nonmember_recordings", "mem_ratio",
                "mem_ratio_lo", "mem_ratio_hi", "mem_loss_member", "mem_loss_nonmember", "mem_member_recordings",
                "gia_attack",
                "gia_similarity", "gia_success", "gia_success_lo", "gia_success_hi", "gia_n", "tra_auc", "tra_auc_lo",
                "tra_auc_hi", "tra_auc_seeds", "tra_auc_seeds_lo", "tra_auc_seeds_hi", "tra_seeds_models",
                "tra_success",
                "tra_success_lo", "tra_success_hi", "tra_advantage", "tra_advantage_lo", "tra_advantage_hi", "tra_n",
                "tra_p", "ate", "ate_sd", "ate_n", "ate_euclid", "rte", "vel_rmse", "seeds", "wall_s"]
    assert header[:len(required)] == required == list(views().columns)[:len(required)]
    table = build_table(golden_rows())
    for row in table:
        for col in ("mia_success", "tra_success", "gia_success", "mia_tpr_1pct"):
            assert row[col] is None or 0.0 <= row[col] <= 1.0


def test_intervals_are_shown_and_unresolvable_rates_are_na_not_missing() -> None:
    table = build_table(golden_rows())
    md = to_markdown(table)
    none_row = [line for line in md.splitlines() if line.startswith("| none ")][0]
    assert "0.7218 [0.66, 0.78]" in none_row and "68.4 [63.0, 74.0]" in none_row
    gani = [r for r in table if r["defense"] == "gani"][0]
    assert gani["mia_tpr_1pct"] is None and gani["mia_fpr_min"] == pytest.approx(0.05)
    gani_line = [line for line in md.splitlines() if line.startswith("| gani ")][0]
    assert "| n/a |" in gani_line  # measured, but 20 non-member scores cannot resolve 1% FPR
    assert ",,,,,0.05,20.0,10.0," in [line for line in to_csv(table).splitlines() if line.startswith("gani")][0]
    tex = to_latex(table)
    assert "n/a" in tex.split("gani")[1].split(r"\\")[0]


def test_the_gate_fails_when_the_non_member_sample_shrinks() -> None:
    table = build_table(golden_rows())
    baseline = make_baseline(table, profile="smoke", config_digest="x")
    assert baseline["rows"][0]["metrics"]["mia_fpr_min"]["tolerance"] == 0.0
    assert baseline["rows"][0]["metrics"]["mia_auc_lo"]["value"] == pytest.approx(0.66)
    assert check(table, baseline).passed
    smaller = copy.deepcopy(table)
    smaller[0]["mia_fpr_min"] = 0.01  # 100 instead of 324 non-member scores
    smaller[0]["mia_auc_lo"] = 0.9
    failures = check(smaller, baseline).failures
    assert any("mia_fpr_min" in f and "coarser FPR resolution" in f for f in failures)
    assert any("mia_auc_lo" in f and "attack stronger" in f for f in failures)


def test_several_seeds_are_averaged_with_a_sample_std() -> None:
    dpsgd = [r for r in build_table(golden_rows()) if r["defense"] == "dpsgd"][0]
    assert dpsgd["seeds"] == 2
    assert dpsgd["mia_success"] == pytest.approx(0.54)
    assert dpsgd["eps_lb_step_std"] == pytest.approx(abs(0.67 - 0.31) / np.sqrt(2))
    assert "0.54 ± 0.01414" in to_markdown(build_table(golden_rows()))


def test_latex_marks_the_paper_rows_and_escapes() -> None:
    tex = to_latex(build_table(golden_rows()))
    assert r"\toprule" in tex and r"\bottomrule" in tex
    assert r"\textit{paper: Standard DP-SGD}" in tex
    assert r"eps\_lb\_step" in tex and r"$\pm$" in tex
    assert "--" in tex.split("gani")[1].split(r"\\")[0]  # TRA did not run for gani: no number invented


# --- the CI gate -------------------------------------------------------------------------------

def _baseline() -> dict:
    return make_baseline(build_table(golden_rows()), profile="smoke", config_digest="abc")


def _doctor(rows: list[Row], defense: str, component: str, metric: str, value: object) -> list[Row]:
    return [dataclasses.replace(r, value=value) if (r.defense, r.component, r.metric) == (defense, component, metric)
            else r for r in rows]


def test_check_passes_on_the_baselines_own_run() -> None:
    result = check(build_table(golden_rows()), _baseline())
    assert result.passed, result.failures
    assert result.compared >= 25


def test_check_fails_when_an_attack_gets_stronger_than_the_tolerance() -> None:
    base = _baseline()
    tol = views().default_tolerance["mia_auc"]
    slightly = _doctor(golden_rows(), "gani", "mia.best", "auc", 0.54 + 0.5 * tol)
    assert check(build_table(slightly), base).passed
    stronger = _doctor(golden_rows(), "gani", "mia.best", "auc", 0.54 + 1.5 * tol)
    result = check(build_table(stronger), base)
    assert not result.passed
    assert len(result.failures) == 1 and "gani eps=1: mia_auc" in result.failures[0]
    weaker = _doctor(golden_rows(), "gani", "mia.best", "auc", 0.2)  # weaker attacks never fail the gate
    assert check(build_table(weaker), base).passed


def test_check_fails_when_a_proven_guarantee_is_violated_or_a_verdict_turns() -> None:
    base = _baseline()
    broken = _doctor(golden_rows(), "dpsgd", "audit.step", "verdict", "violated")
    result = check(build_table(broken), base)
    assert any("proven" in f and PROVEN in f for f in result.failures)
    # gani's violated verdict is in the baseline: it stays a finding, not a regression
    assert not any(f.startswith("gani") for f in result.failures)
    turned = _doctor(golden_rows(), "gani", "audit.onerun", "verdict", "violated")
    assert any("gani eps=1: verdict_onerun turned violated" in f for f in check(build_table(turned), base).failures)


def test_check_fails_when_a_row_or_a_number_is_missing() -> None:
    base = _baseline()
    without_none = [r for r in golden_rows() if r.defense != "none"]
    assert any("none: row missing" in f for f in check(build_table(without_none), base).failures)
    without_tra = [r for r in golden_rows() if not (r.defense == "none" and r.component == "tra")]
    assert any("tra_success was not measured" in f for f in check(build_table(without_tra), base).failures)


def test_baseline_tolerance_grows_with_the_seed_spread() -> None:
    base = _baseline()
    dpsgd = [r for r in base["rows"] if r["defense"] == "dpsgd"][0]["metrics"]
    spread = 3 * abs(0.67 - 0.31) / np.sqrt(2)
    assert dpsgd["eps_lb_step"]["tolerance"] == pytest.approx(max(views().default_tolerance["eps_lb_step"], spread))
    assert dpsgd["mia_auc"]["tolerance"] == pytest.approx(views().default_tolerance["mia_auc"])  # spread 0.04 < floor
    gani = [r for r in base["rows"] if r["defense"] == "gani"][0]["metrics"]
    assert "tra_success" not in gani  # not measured: nothing to hold the run to


def test_baseline_file_round_trip_and_malformed_files(tmp_path: Path) -> None:
    path = tmp_path / "baseline.json"
    write_baseline(path, _baseline())
    assert read_baseline(path) == json.loads(json.dumps(_baseline()))
    with pytest.raises(InputError, match="no such baseline"):
        read_baseline(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_baseline(tmp_path / "bad.json")
    doc = copy.deepcopy(_baseline())
    doc["rows"][0]["metrics"]["mia_auc"]["tolerance"] = -1
    (tmp_path / "neg.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="tolerance >= 0"):
        read_baseline(tmp_path / "neg.json")


def test_write_tables_writes_all_three_files(tmp_path: Path) -> None:
    md = write_tables(golden_rows(), tmp_path)
    assert md == (GOLDEN / "table.md").read_text()
    assert (tmp_path / "table.csv").read_text() == (GOLDEN / "table.csv").read_text()
    assert (tmp_path / "table.tex").read_text() == (GOLDEN / "table.tex").read_text()


def test_plot_arrays_round_trip_without_pickled_code(tmp_path: Path) -> None:
    arrays = {("lira", "window"): (np.linspace(0, 1, 5), np.ones(5, dtype=np.float32)),
              "example": {"recording": "s00_r1", "truth": np.zeros((3, 2)), "n": np.int64(4)}}
    save_arrays(tmp_path / "arrays.pt", {("none", None): arrays})
    back = load_arrays(tmp_path / "arrays.pt")[("none", None)]
    fpr, tpr = back[("lira", "window")]
    np.testing.assert_array_equal(fpr, np.linspace(0, 1, 5))
    assert tpr.dtype == np.float32 and back["example"]["recording"] == "s00_r1" and back["example"]["n"] == 4


def test_the_gate_fails_when_gia_or_tra_attempts_fall_but_not_when_they_grow() -> None:
    table = copy.deepcopy(build_table(golden_rows()))
    table[0].update(gia_n=128.0, tra_n=240.0, tra_advantage_hi=0.05)
    baseline = make_baseline(table, profile="smoke", config_digest="x")
    assert baseline["rows"][0]["metrics"]["gia_n"] == {"value": 128.0, "tolerance": 0.0}
    more = copy.deepcopy(table)
    more[0].update(gia_n=256.0, tra_n=480.0)
    assert check(more, baseline).passed  # a larger sample is never a regression
    fewer = copy.deepcopy(table)
    fewer[0].update(gia_n=64.0, tra_advantage_hi=0.5)
    failures = check(fewer, baseline).failures
    assert any("gia_n" in f and "below the baseline" in f and "fewer attacked windows" in f for f in failures)
    assert any("tra_advantage_hi" in f and "attack stronger" in f for f in failures)
    assert not any("tra_n" in f for f in failures)


def _grid_rows() -> list[Row]:
    """Two defenses (one window-level, one recording-level) at three eps with two seeds, and `none`."""
    def row(d, e, seed, component, metric, value):
        return Row(defense=d, eps_target=e, seed=seed, component=component, metric=metric, value=value)

    rows = []
    for d, unit in (("dpsgd", "window"), ("dpsgd-user", "recording")):
        for e in (0.5, 1.0, 4.0):
            for seed in (0, 1):
                ate = 10.0 / e + seed + (5.0 if unit == "recording" else 0.0)
                rows += [row(d, e, seed, "utility.bank", "ate", ate), row(d, e, seed, "utility.bank", "ate_sd", 0.3),
                         row(d, e, seed, "guarantee", "privacy_unit", unit),
                         row(d, e, seed, "mia.best", "auc", 0.5 + 0.01 * e),
                         row(d, e, seed, "mia.best", "auc_lo", 0.45), row(d, e, seed, "mia.best", "auc_hi", 0.6)]
    rows += [row("none", None, 0, "utility.bank", "ate", 3.0), row("none", None, 0, "mia.best", "auc", 0.7)]
    return rows


def test_ate_series_has_seed_sd_bars_and_marks_the_unit() -> None:
    from reports.eps_plots import ate_series
    series, bars = ate_series(_grid_rows())
    assert bars == "sd over 2 seeds" and set(series) == {"dpsgd", "dpsgd-user"}
    user = series["dpsgd-user"]
    assert user["unit"] == "recording" and user["eps"] == [0.5, 1.0, 4.0]
    assert user["mean"] == pytest.approx([25.5, 15.5, 8.0]) and user["bar"] == pytest.approx([np.sqrt(0.5)] * 3)
    one_seed = [r for r in _grid_rows() if r.seed == 0]
    series, bars = ate_series(one_seed)  # one seed: the bank models' spread
    assert bars.startswith("sd over the bank") and series["dpsgd"]["bar"] == [0.3, 0.3, 0.3]


def test_an_eps_grid_writes_both_eps_plots(tmp_path: Path) -> None:
    from reports.plots import write_plots
    written = {p.name for p in write_plots(_grid_rows(), {}, tmp_path)}
    assert {"ate_vs_eps.png", "mia_auc_vs_eps.png"} <= written
    single = [r for r in _grid_rows() if r.eps_target in (None, 1.0)]
    assert not {"ate_vs_eps.png", "mia_auc_vs_eps.png"} & {p.name for p in write_plots(single, {}, tmp_path / "one")}


def test_the_ate_plot_draws_the_constant_speed_baseline_and_plain_eps_ticks(tmp_path: Path, monkeypatch) -> None:
    import reports.eps_plots as plots
    figures = []
    monkeypatch.setattr(plots, "save", lambda fig, path: figures.append(fig))
    rows = _grid_rows()
    plots.ate_eps_plot(rows, tmp_path / "a.png")
    (ax,) = figures[-1].axes
    assert "constant-speed baseline" not in ax.get_legend_handles_labels()[1]  # no naive rows, no line
    naive = [Row(defense="dpsgd", eps_target=e, seed=s, component="utility.naive", metric="ate", value=20.0 + s)
             for e in (0.5, 1.0, 4.0) for s in (0, 1)]
    plots.ate_eps_plot(rows + naive, tmp_path / "b.png")
    (ax,) = figures[-1].axes
    handles, labels = ax.get_legend_handles_labels()
    line = handles[labels.index("constant-speed baseline")]
    assert line.get_ydata()[0] == pytest.approx(20.5)  # the mean over every row's naive ATE
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0.5", "1", "4"]
    figures[-1].canvas.draw()  # tick labels are formatted at draw time
    labels = [t.get_text() for t in ax.get_yticklabels(minor=True) + ax.get_yticklabels() if t.get_text()]
    assert labels and all(x.replace(".", "", 1).isdigit() for x in labels), labels  # plain metres


def test_the_eps_plots_set_defenses_side_by_side_in_one_colour_each(tmp_path: Path, monkeypatch) -> None:
    import matplotlib.colors as mcolors

    import reports.eps_plots as plots
    figures = []
    monkeypatch.setattr(plots, "save", lambda fig, path: figures.append(fig))
    rows = _grid_rows()
    plots.ate_eps_plot(rows, tmp_path / "a.png")
    plots.mia_eps_plot(rows, tmp_path / "b.png")
    colour_of = []
    for fig in figures:
        (ax,) = fig.axes
        handles, labels = ax.get_legend_handles_labels()
        lines = {lab.split(" ")[0]: h[0] for h, lab in zip(handles, labels, strict=True) if "(" in lab
                 and hasattr(h, "lines")}  # the errorbar containers: (data line, caps, bars)
        xs = {d: np.asarray(line.get_xdata(), dtype=float) for d, line in lines.items() if d != "none"}
        assert set(xs) == {"dpsgd", "dpsgd-user"}
        for k, eps in enumerate((0.5, 1.0, 4.0)):
            at = sorted(x[k] for x in xs.values())
            assert at[0] < eps < at[1]  # apart, one either side of the true eps
            assert np.sqrt(at[0] * at[1]) == pytest.approx(eps, rel=0.011)  # centred on it on the log axis
        assert fig.axes[0].get_legend().get_bbox_to_anchor().x0 > ax.bbox.x1 - 1  # the legend is outside
        colour_of.append({d: mcolors.to_hex(line.get_color()) for d, line in lines.items() if d != "none"})
    assert colour_of[0] == colour_of[1] and len(set(colour_of[0].values())) == 2


def test_the_status_line_gives_each_bound_its_ceiling_and_each_rate_its_n() -> None:
    rows = [r for r in golden_rows() if r.defense == "dpsgd"]
    line = status_line(rows)
    assert line.startswith("done dpsgd eps=1 (seed 0): privacy_unit window, ")
    assert "eps_lb_step 0.49 ± 0.2546 (ceiling 9.488), verdict_step not refuted" in line
    assert "eps_lb_onerun 0 ± 0 (ceiling 4.405), verdict_onerun inconclusive" in line
    assert "mia_auc 0.54 ± 0.01414 [0.48, 0.6] (n = 324 non-member scores)" in line
    # a rate whose sample size the rows lack is shown without one, never with a made-up n
    assert "gia_success 0.0 ± 0.0 %, " in line and "(n = " not in line.split("gia_success")[1].split(", ")[0]
    assert "clipped_frac 99.0 ± 1.4 % (n = 96224 rows per model)" in line  # a count of every row
    # counts are whole numbers however large (a `paper`-sized MIA pools over 10^5 scores)
    big = _context({"mia_auc": 0.5, "mia_nonmembers": 136080.0}, "mia_auc")
    assert big == " (n = 136080 non-member scores)"


def test_the_audits_block_shows_every_bound_with_its_ceiling_power_and_verdict() -> None:
    from reports.audit_block import audit_block
    table = build_table(golden_rows())
    dp = next(r for r in table if r["defense"] == "dpsgd")
    dp.update(eps_claimed_pld=0.84, eps_onerun_claimed=0.84, eps_lb_onerun=0.31, eps_lb_onerun_max=7.28,
              eps_lb_onerun_fdp=0.52, eps_lb_onerun_fdp_max=15.0, power_onerun=0.1, form_p=0.42, power_step=0.95)
    block = audit_block(table, "results/x", stale=True)
    line = next(x for x in block.splitlines() if x.startswith("| `dpsgd`"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2:] == ["1.00 / 0.84 (0.84)", "0.31 (7.28)", "0.52 (15.00)", "0.10, inconclusive",
                         "0.49 (9.49) / 3.65", "0.95, not refuted", "0.42"]
    assert sum(x.startswith("| `") for x in block.splitlines()) == len(table)
    assert "3 rows, 6 verdicts: 1 `violated`, 1 `not refuted`, 2 `inconclusive`, 2 `n/a`." in block
    assert "re-run it to measure today's code" in block
