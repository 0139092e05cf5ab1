"""Runs of the same settings merge into one run folder (`--report-only DIR ... --out OUT`): a grid run
in parts is reported as one table and one set of eps plots; different settings, a job held twice, or
several folders without --out are bad input."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import table

import run_audit
from core import schema
from core.results import Row, write_rows

SOURCES = (schema.ATE, schema.ATE_SD, schema.MIA_AUC, schema.MIA_AUC_LO, schema.MIA_AUC_HI, schema.PRIVACY_UNIT)


def finished_run(folder: Path, defenses: str, eps: str, *extra: str) -> Path:
    """A run folder as a run leaves it: its config.json, and rows for each of its jobs (no training)."""
    cfg = run_audit.load_config(run_audit.build_parser().parse_args(
        ["--profile", "smoke", "--defense", defenses, "--eps", eps, *extra]))
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(cfg.to_json() + "\n")
    rows = []
    for d in cfg.run.defenses:
        for e in cfg.run.eps:
            values = (10.0 / e, 0.5, 0.5 + 0.01 * e, 0.45, 0.6, "window")
            rows += [Row(defense=d, eps_target=e, seed=0, component=c, metric=m, value=v)
                     for (c, m), v in zip(SOURCES, values, strict=True)]
    write_rows(folder / "results.jsonl", rows)
    return folder


def test_parts_of_a_grid_merge_into_one_run(tmp_path: Path) -> None:
    a = finished_run(tmp_path / "eps1", "gani,dpsgd", "1")
    b = finished_run(tmp_path / "eps2-4", "dpsgd,gani", "4,2")
    out = tmp_path / "all"
    assert run_audit.main(["--report-only", str(a), "--report-only", str(b), "--out", str(out), "--quiet"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["run"]["defenses"] == ["dpsgd", "gani"] and cfg["run"]["eps"] == [1.0, 2.0, 4.0]
    rows = table(out)  # in the order of one run of them all: defenses as the registry has them, eps ascending
    got = [(r["defense"], float(r["eps_target"]), float(r["ate"])) for r in rows]
    assert got == [(d, e, 10.0 / e) for d in ("dpsgd", "gani") for e in (1.0, 2.0, 4.0)]
    assert (out / "ate_vs_eps.png").exists() and (out / "mia_auc_vs_eps.png").exists()
    # the merged folder is a finished run of its own: it re-reports alone, to the same table
    first = (out / "table.csv").read_text()
    assert run_audit.main(["--report-only", str(out), "--quiet"]) == 0
    assert (out / "table.csv").read_text() == first
    assert not (a / "table.csv").exists()  # the parts are read, never written


@pytest.mark.parametrize("second, message", [
    (("dpsgd", "2", "--set", "train.lr=0.01"), "settings differ"),
    (("gani", "1"), "is in both"),
])
def test_runs_that_cannot_make_one_table_exit_2(tmp_path: Path, capsys, second: tuple, message: str) -> None:
    a = finished_run(tmp_path / "a", "gani", "1")
    b = finished_run(tmp_path / "b", *second)
    out = tmp_path / "all"
    assert run_audit.main(["--report-only", str(a), "--report-only", str(b), "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_several_folders_need_an_out_folder(tmp_path: Path, capsys) -> None:
    a, b = finished_run(tmp_path / "a", "gani", "1"), finished_run(tmp_path / "b", "gani", "2")
    assert run_audit.main(["--report-only", str(a), "--report-only", str(b), "--quiet"]) == 2
    assert "--out" in capsys.readouterr().err and not (a / "table.csv").exists()
