"""reports/summary.py: the terminal summary fits 120 characters whatever the numbers, keeps the
columns a reader needs, and marks verdicts up for colour without changing the plain widths."""
from __future__ import annotations

from pathlib import Path

from rich.text import Text

from core.results import read_rows
from reports.summary import WIDTH, cells, header, summary, summary_line
from reports.table import build_table

GOLDEN = Path(__file__).parent / "golden"


def test_every_line_fits_and_the_header_names_each_field() -> None:
    table = build_table(read_rows(GOLDEN / "results.jsonl"))
    lines = summary(table).splitlines()
    assert len(lines) == 1 + len(table) and all(len(x) <= WIDTH for x in lines)
    assert header().split()[:3] == ["defense", "eps", "claim"]
    assert [x.split()[0] for x in lines[1:]] == [str(r["defense"]) for r in table]


def test_extreme_values_are_cut_to_their_field_not_the_line() -> None:
    row = {"defense": "a-very-long-plugin-name", "eps_target": 0.125, "eps_claimed": 1234.5678,
           "eps_step_claimed": 99.999, "eps_lb_step": 123.456, "eps_lb_step_max": 1234.5, "verdict_step": "violated",
           "eps_lb_onerun": 0.0, "eps_lb_onerun_max": 4.41, "verdict_onerun": "inconclusive", "mia_auc": 0.51234,
           "mia_auc_lo": 0.4, "mia_auc_hi": 1.0, "gia_success": 1.0, "tra_auc": 0.5, "ate": 123456.78}
    line = summary_line(row)
    assert len(line) <= WIDTH and "~" in line and "violated" in line and "inconclusive" in line
    assert cells(row)[7] == ".512 [.400,1.000]"


def test_colour_markup_leaves_the_plain_text_as_it_was() -> None:
    row = {"defense": "gani", "eps_target": 1.0, "eps_claimed": 1.0, "eps_step_claimed": 1.96, "eps_lb_step": 11.8,
           "eps_lb_step_max": 11.8, "verdict_step": "violated", "verdict_onerun": "not refuted", "eps_lb_onerun": 1.0,
           "eps_lb_onerun_max": 4.4, "ate": 7.1}
    coloured = summary_line(row, colour=True)
    assert "[bold red]" in coloured and "[green]" in coloured
    assert Text.from_markup(coloured).plain == summary_line(row)
    # a bank that diverged trained nothing to attack; an attack's own model diverging leaves the rest standing
    assert summary_line({**row, "diverged": "shadow 1 at epoch 2", "ate": None}).split()[-4:] == \
        ["diverged", "--", "--", "--"]
    assert "diverged" not in summary_line({**row, "diverged": "audit: audit at epoch 2", "mia_auc": 0.8})


def test_a_row_of_several_seeds_shows_its_pooled_readings() -> None:
    row = {"defense": "none", "eps_target": None, "mia_auc": 0.574, "mia_auc_lo": 0.483, "mia_auc_hi": 0.663,
           "mia_auc_seeds": 0.569, "mia_auc_seeds_lo": 0.514, "mia_auc_seeds_hi": 0.621, "tra_auc": 0.645,
           "tra_auc_seeds": 0.644, "ate": 13.4}
    assert cells(row)[7] == ".569 [.514,.621]" and cells(row)[9] == ".644"
    assert cells({k: v for k, v in row.items() if "seeds" not in k})[7] == ".574 [.483,.663]"
