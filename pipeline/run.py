"""A whole run: the config from a profile and overrides, the job and seed loop, the run folder.

`build_config` merges a profile (configs/) with the CLI's choices and `--set` overrides; `run_all`
runs every (defense, eps) job for every seed; `start_run_dir` writes config.json before any work,
`write_results` the rows and plot arrays after it, `read_run` reads a finished folder back, and
`finish` writes the tables, plots and baseline and applies the gate (docs/architecture.md section 3).
Nothing here prints: the CLI (run_audit.py) does.
"""
from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from core.arrays import load_arrays, save_arrays
from core.cache import Cache
from core.errors import InputError
from core.io import atomic_write_text
from core.results import Row, read_rows, write_rows
from pipeline.config import AuditConfig, from_dict, gate_digest, jobs, load_profile, run_digest
from pipeline.job import run_job
from reports.check import CheckResult, check, make_baseline, read_baseline, write_baseline
from reports.plots import write_plots
from reports.table import build_table, write_tables
from targets.data.windows import WindowSet

log = logging.getLogger(__name__)
Arrays = dict[tuple[str, float | None], dict[str, Any]]


def build_config(profile: str, choices: dict[str, dict[str, Any]], overrides: list[str]) -> AuditConfig:
    """Profile JSON, then `choices` ({section: {key: value}}, e.g. the CLI flags), then --set overrides."""
    data = load_profile(profile)
    for section, values in choices.items():
        data.setdefault(section, {}).update(values)
    return from_dict(data).with_overrides(overrides)


def default_run_dir(cfg: AuditConfig) -> Path:
    return Path("runs") / f"{cfg.profile}-{run_digest(cfg)}"


def start_run_dir(cfg: AuditConfig, out: Path) -> None:
    """The run folder with its config.json, written before any work starts."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", cfg.to_json() + "\n")


def run_all(cfg: AuditConfig, windows: WindowSet, *, cache: Cache, progress: bool,
            on_job: Callable[[list[Row]], None] | None = None) -> tuple[list[Row], Arrays]:
    """Every job for every seed; the plots keep the first seed's arrays. `on_job` sees each job's
    rows as soon as the job is done (the CLI prints a status line)."""
    rows: list[Row] = []
    arrays: Arrays = {}
    for name, eps in jobs(cfg):
        for seed in cfg.run.seed_list:
            new_rows, new_arrays = run_job(cfg, name, eps, seed, windows, cache=cache, progress=progress)
            rows += new_rows
            arrays.setdefault((name, eps), new_arrays)
            if on_job is not None:
                on_job(new_rows)
    return rows, arrays


def write_results(out: Path, rows: list[Row], arrays: Arrays) -> None:
    write_rows(out / "results.jsonl", rows)
    save_arrays(out / "arrays.pt", arrays)


def read_run(run_dir: Path) -> tuple[AuditConfig, list[Row], Arrays]:
    """A finished run folder's config, rows and plot arrays (for --report-only)."""
    try:
        cfg = from_dict(json.loads((run_dir / "config.json").read_text(encoding="utf-8")))
        rows = read_rows(run_dir / "results.jsonl")
    except FileNotFoundError as exc:
        raise InputError(f"--report-only {run_dir}: {Path(exc.filename).name} missing; "
                         "give the folder of a finished run") from exc
    except (json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"--report-only {run_dir}: malformed config.json or results.jsonl ({exc})") from exc
    arrays = load_arrays(run_dir / "arrays.pt") if (run_dir / "arrays.pt").exists() else {}
    return cfg, rows, arrays


def load_baseline(path: Path | None, cfg: AuditConfig) -> dict[str, Any] | None:
    """The --check baseline, read before any work so that a bad file fails fast (InputError)."""
    if path is None:
        return None
    baseline = read_baseline(path)
    if baseline.get("profile") != cfg.profile:
        raise InputError(f"--check {path}: the baseline is for profile {baseline.get('profile')!r}, "
                         f"this run is {cfg.profile!r}; compare like with like")
    if baseline.get("config_digest") != gate_digest(cfg):
        log.warning("baseline %s was written from a different config (%s, this run %s); comparing anyway",
                    path, baseline.get("config_digest"), gate_digest(cfg))
    return baseline


def finish(rows: list[Row], arrays: Arrays, out: Path, cfg: AuditConfig, *, write_baseline_to: Path | None,
           baseline: dict[str, Any] | None) -> tuple[str, CheckResult | None]:
    """Tables, plots, the baseline and the gate, shared by a run and --report-only: (Markdown, check)."""
    md = write_tables(rows, out)
    write_plots(rows, arrays, out)
    table = build_table(rows)
    if write_baseline_to is not None:
        write_baseline(write_baseline_to, make_baseline(table, profile=cfg.profile, config_digest=gate_digest(cfg)))
    return md, (None if baseline is None else check(table, baseline))
