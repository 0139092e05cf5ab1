"""The eps grid on `default` (docs/findings.md section 1) is kept as finished run folders, one per job, under
results/default-grid/. They are data, written by older versions: each must still be readable (its
config.json through `pipeline.config.migrate_saved`), hold the one job its config names, and together
they must merge into one table (`--report-only ... --out`). Whether a folder's settings are still
today's `default` is a fact about it (`pipeline.run.folder_matches_today`), not a condition of the
suite: a profile change makes folders stale, and the index of results/ says which."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

import run_audit
from pipeline.config import jobs, migrate_saved
from pipeline.run import folder_matches_today, read_config

GRID = Path(__file__).resolve().parents[1] / "results" / "default-grid"
FOLDERS = sorted(p for p in GRID.iterdir() if p.is_dir()) if GRID.exists() else []


def test_the_grid_has_finished_jobs() -> None:
    assert FOLDERS, "results/default-grid holds the kept grid's jobs"


@pytest.mark.parametrize("folder", FOLDERS, ids=[p.name for p in FOLDERS])
def test_each_kept_folder_is_readable_and_holds_its_one_job(folder: Path) -> None:
    cfg = read_config(folder)
    (job,) = jobs(cfg)
    rows = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert {(r["defense"], r["eps_target"], r["seed"]) for r in rows} == {(job[0], job[1], cfg.run.seed)}
    matches, differ = folder_matches_today(folder)
    assert matches == (not differ) and all(isinstance(k, str) and "." in k for k in differ)


def test_a_folder_differs_from_today_by_the_dotted_keys_it_changed(tmp_path: Path) -> None:
    # the grid was made under an earlier `default`: only the keys planted here may join its list
    _, before = folder_matches_today(GRID / "dpsgd-eps1")
    folder = tmp_path / "dpsgd-eps1"
    shutil.copytree(GRID / "dpsgd-eps1", folder)
    data = json.loads((folder / "config.json").read_text())
    data["train"]["batch_size"] += 1
    data["defense_settings"] = {"dpsgd": {"max_grad_norm": 2.0}}
    (folder / "config.json").write_text(json.dumps(data))
    matches, differ = folder_matches_today(folder)
    assert "train.batch_size" not in before and not matches
    assert sorted(set(differ) - set(before)) == ["defense_settings.dpsgd.max_grad_norm", "train.batch_size"]
    assert set(before) <= set(differ)


def test_an_old_config_is_read_through_the_migration(tmp_path: Path) -> None:
    data = json.loads((GRID / "none" / "config.json").read_text())
    # what the older version wrote: GIA choices by defense name, AdaCliP's C as clip_norm
    data["gia"]["headline"] = {"*": "invertgrad", "gani": "adaptive", "directional": "adaptive", "gani-dp": "adaptive"}
    data["gia"]["extra"] = {"gani": ["adaptive"], "directional": ["adaptive"], "gani-dp": ["adaptive"]}
    data["defense_settings"] = {"adaclip": {"clip_norm": 1.5}}
    migrated, notes = migrate_saved(data)
    assert migrated["gia"]["headline"] == {"low_rank": "adaptive", "default": "invertgrad"}
    assert migrated["gia"]["extra"] == {"low_rank": ["adaptive"], "default": []}
    assert migrated["defense_settings"] == {"adaclip": {"max_grad_norm": 1.5}} and len(notes) == 3
    folder = tmp_path / "none"
    shutil.copytree(GRID / "none", folder)
    (folder / "config.json").write_text(json.dumps(data))
    cfg = read_config(folder)
    assert cfg.defense_config("adaclip").max_grad_norm == 1.5 and cfg.gia.headline.low_rank == "adaptive"
    assert run_audit.main(["--report-only", str(folder), "--quiet"]) == 0


def test_an_old_config_that_cannot_be_read_exits_2_saying_why(tmp_path: Path, capsys) -> None:
    folder = tmp_path / "none"
    shutil.copytree(GRID / "none", folder)
    data = json.loads((folder / "config.json").read_text())
    data["gia"]["headline"] = {"*": "invertgrad", "gani": "adaptive", "directional": "dlg"}  # no per-kind form
    (folder / "config.json").write_text(json.dumps(data))
    before = sorted(p.name for p in folder.iterdir())
    assert run_audit.main(["--report-only", str(folder), "--quiet"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"error: --report-only {folder}: its config.json cannot be read by this version")
    assert "gia.headline" in line and "low_rank" in line
    assert sorted(p.name for p in folder.iterdir()) == before


def test_the_kept_jobs_merge_into_one_table(tmp_path: Path) -> None:
    args = [a for folder in FOLDERS for a in ("--report-only", str(folder))]
    assert run_audit.main([*args, "--out", str(tmp_path / "grid"), "--quiet"]) == 0
    with open(tmp_path / "grid" / "table.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(FOLDERS)


def test_an_old_empty_extra_means_no_extra_attacks_not_todays_default() -> None:
    data = json.loads((GRID / "none" / "config.json").read_text())
    data["gia"]["extra"] = {}  # an older version's "no extra attacks for any defense"
    migrated, _ = migrate_saved(data)
    assert migrated["gia"]["extra"] == {"low_rank": [], "default": []}
