"""The column catalogue (reports/columns.py): each record validates itself, the catalogue's partners
exist, docs/columns.md is what the catalogue gives, and one added record is all a new column takes."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

import reports.columns as columns
from core.errors import ConfigError
from core.results import Row, read_rows
from core.schema import MIA_AUC, TRA
from reports.check import check, make_baseline
from reports.column import Column, check_catalogue
from reports.columns import CATALOGUE, views
from reports.glossary import DOC, glossary_markdown, write_glossary
from reports.table import build_table, status_line, to_csv, to_latex, to_markdown

GOLDEN = Path(__file__).parent / "golden"


def test_docs_columns_md_is_what_the_catalogue_gives(tmp_path: Path) -> None:
    text = DOC.read_text(encoding="utf-8")
    assert text == glossary_markdown(), "docs/columns.md is stale: run python -m reports.glossary"
    planted = text.replace("balanced accuracy at a threshold", "balanced accuracy at some threshold", 1)
    assert planted != text and planted != glossary_markdown()  # a hand edit of the generated file is caught
    assert write_glossary(tmp_path / "columns.md").read_text(encoding="utf-8") == text
    assert text.startswith("<!-- generated from reports/columns.py") and "`python -m reports.glossary`" in text
    for c in CATALOGUE:  # one line per column, with its description
        assert f"| `{c.name}` | {c.kind} |" in text and c.description in text


def test_every_record_validates_and_the_catalogue_is_consistent() -> None:
    for c in CATALOGUE:
        assert dataclasses.replace(c) == c  # __post_init__ runs again on the same fields
        assert (c.gate is None) == (c.tolerance is None), c.name
    check_catalogue(CATALOGUE)
    names = [c.name for c in CATALOGUE]
    assert len(set(names)) == len(names)
    assert all(p in names for c in CATALOGUE for p in c.partners())
    v = views()
    assert set(v.gated) == set(v.default_tolerance) and set(v.gate_reason) <= set(v.gated)
    assert v.verdicts == ("verdict_step", "verdict_onerun") and v.keys == ("defense", "eps_target")
    # a column without a source is a key or one the table counts itself: build_table fills every column
    table = build_table([Row(defense="none", eps_target=None, seed=0, component=MIA_AUC[0], metric=MIA_AUC[1],
                             value=0.5)])
    assert set(v.columns) <= set(table[0])


@pytest.mark.parametrize(("fields", "bad"), [
    ({"kind": "percent"}, "'percent'"),
    ({"name": "Mia AUC"}, "'Mia AUC'"),
    ({"name": "mia_auc_std"}, "'mia_auc_std'"),
    ({"gate": "up", "tolerance": 0.1}, "'up'"),
    ({"gate": "rising"}, "tolerance=None"),
    ({"tolerance": 0.1}, "tolerance=0.1"),
    ({"gate": "rising", "tolerance": -1.0}, "tolerance=-1.0"),
    ({"gate": "falling", "tolerance": 0.0}, "gate_reason=None"),
    ({"kind": "count"}, "spread=True"),
    ({"kind": "text", "gate": "rising", "tolerance": 0.1}, "'rising'"),
    ({"kind": "key"}, "source=('tra', 'made_up')"),
    ({"summary_at": 0}, "summary_at=0"),
    ({"status_at": True}, "status_at=True"),
    ({"interval": ("tra_made_up", "x")}, "interval=('tra_made_up', 'x')"),
    ({"description": "two\nlines"}, "description='two\\nlines'"),
])
def test_a_bad_record_is_refused_naming_the_bad_value(fields: dict, bad: str) -> None:
    good = {"name": "tra_made_up", "source": (TRA, "made_up"), "kind": "fraction", "description": "made up"}
    with pytest.raises(ConfigError, match="Column") as err:
        Column(**{**good, **fields})
    assert bad in str(err.value)


def test_the_catalogue_refuses_twins_and_unknown_partners() -> None:
    extra = Column(name="tra_made_up", source=(TRA, "made_up"), kind="fraction", description="made up")
    with pytest.raises(ValueError, match="tra_made_up.*named twice"):
        check_catalogue((*CATALOGUE, extra, extra))
    with pytest.raises(ValueError, match="tra_made_up.*'nowhere'"):
        check_catalogue((*CATALOGUE, dataclasses.replace(extra, ceiling="nowhere")))
    with pytest.raises(ValueError, match="summary_at"):
        check_catalogue((*CATALOGUE, dataclasses.replace(extra, summary_at=CATALOGUE[0].summary_at)))
    with pytest.raises(ValueError, match="two columns"):
        check_catalogue((*CATALOGUE, dataclasses.replace(extra, source=MIA_AUC)))


MADE_UP = Column(name="tra_made_up", source=(TRA, "made_up"), kind="fraction", summary_at=255, status_at=85,
                 gate="rising", tolerance=0.05, description="a made-up rate, to show that one record is a column")


def _rows(made_up: float) -> list[Row]:
    def row(component: str, metric: str, value: object) -> Row:
        return Row(defense="dpsgd", eps_target=1.0, seed=0, component=component, metric=metric, value=value)
    return [row(TRA, "made_up", made_up), row(TRA, "advantage", 0.1), row(TRA, "auc", 0.61), row(TRA, "p", 0.2),
            row(*MIA_AUC, 0.55)]


def test_one_added_record_is_a_whole_column(monkeypatch: pytest.MonkeyPatch) -> None:
    at = [c.name for c in CATALOGUE].index("tra_p") + 1
    monkeypatch.setattr(columns, "CATALOGUE", (*CATALOGUE[:at], MADE_UP, *CATALOGUE[at:]))
    table = build_table(_rows(0.4))
    assert table[0]["tra_made_up"] == pytest.approx(0.4)
    header, line = to_csv(table).splitlines()
    names = header.split(",")
    assert names.index("tra_made_up") == names.index("tra_p") + 1  # where the record sits in the catalogue
    assert line.split(",")[names.index("tra_made_up")] == "0.4"
    md_head = to_markdown(table).splitlines()[0].split(" | ")
    assert md_head.index("tra_made_up (%)") == md_head.index("tra_advantage (%)") + 1  # summary_at 255: 250 < 255 < 260
    md_cells = to_markdown(table).splitlines()[2].split(" | ")
    assert md_cells[md_head.index("tra_made_up (%)")] == "40.0"
    assert r"tra\_made\_up (\%)" in to_latex(table)
    assert "tra_auc 0.61, tra_made_up 40.0 %, tra_p 0.2" in status_line(_rows(0.4))  # status_at 80 < 85 < 90
    baseline = make_baseline(table, profile="smoke", config_digest="x")
    assert baseline["rows"][0]["metrics"]["tra_made_up"] == {"value": pytest.approx(0.4), "tolerance": 0.05}
    assert check(build_table(_rows(0.44)), baseline).passed
    failures = check(build_table(_rows(0.46)), baseline).failures
    assert len(failures) == 1 and "tra_made_up = 0.46 exceeds the baseline 0.4 + tolerance 0.05" in failures[0]
    assert "attack stronger" in failures[0]
    assert "| `tra_made_up` | fraction | `tra` `made_up` | csv, summary, status |  | rising 0.05 | a made-up rate" \
        in glossary_markdown()


def test_a_tolerance_follows_its_column_whatever_the_order(monkeypatch: pytest.MonkeyPatch) -> None:
    golden = build_table(read_rows(GOLDEN / "results.jsonl"))
    before, baseline = views(), make_baseline(golden, profile="smoke", config_digest="x")
    shuffled = CATALOGUE[::-1][1::2] + CATALOGUE[::-1][0::2]
    assert [c.name for c in shuffled] != [c.name for c in CATALOGUE]
    monkeypatch.setattr(columns, "CATALOGUE", shuffled)
    assert views().columns != before.columns  # the CSV order follows the catalogue ...
    assert views().default_tolerance == before.default_tolerance  # ... a tolerance follows its name
    assert views().default_tolerance["mia_fpr_min"] == 0.0 and views().default_tolerance["gia_success"] == 0.5
    assert make_baseline(golden, profile="smoke", config_digest="x") == baseline
    # the summary, the status line and the verdicts are placed by their own fields, not by catalogue order
    assert (views().summary, views().status, views().verdicts) == (before.summary, before.status, before.verdicts)
