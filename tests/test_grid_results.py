"""The README's eps grid on `default` is kept as finished run folders, one per job, under
results/default-grid/. Each must be a job of `python run_audit.py --defense all --eps 0.5,1,2,4,8` at
today's `default` settings (a change to the profile that moves the job keys makes them stale, and this
test says so), and together they must merge into one table (`--report-only ... --out`)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import run_audit
from pipeline.config import from_dict, job_key, jobs

GRID = Path(__file__).resolve().parents[1] / "results" / "default-grid"
FOLDERS = sorted(p for p in GRID.iterdir() if p.is_dir()) if GRID.exists() else []


def grid_keys() -> dict[str, tuple[str, float | None]]:
    cfg = run_audit.load_config(run_audit.build_parser().parse_args(
        ["--profile", "default", "--defense", "all", "--eps", "0.5,1,2,4,8"]))
    return {job_key(cfg, name, eps, cfg.run.seed): (name, eps) for name, eps in jobs(cfg)}


def test_the_grid_has_finished_jobs() -> None:
    assert FOLDERS, "results/default-grid holds the README's grid figures' jobs"


@pytest.mark.parametrize("folder", FOLDERS, ids=[p.name for p in FOLDERS])
def test_each_kept_folder_is_one_job_of_the_grid_at_todays_settings(folder: Path) -> None:
    cfg = from_dict(json.loads((folder / "config.json").read_text()))
    (job,) = jobs(cfg)
    key = job_key(cfg, *job, cfg.run.seed)
    assert grid_keys().get(key) == job, f"{folder.name}: not a job of today's default grid (stale?)"
    rows = [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()]
    assert {(r["defense"], r["eps_target"], r["seed"]) for r in rows} == {(job[0], job[1], cfg.run.seed)}


def test_the_kept_jobs_merge_into_one_table(tmp_path: Path) -> None:
    args = [a for folder in FOLDERS for a in ("--report-only", str(folder))]
    assert run_audit.main([*args, "--out", str(tmp_path / "grid"), "--quiet"]) == 0
    with open(tmp_path / "grid" / "table.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(FOLDERS)
