"""A whole run: the config from a profile and overrides, the job and seed loop, the run folder.

`build_config` merges a profile (configs/) with the CLI's choices and `--set` overrides; `run_all`
runs every (defense, eps) job for every seed; `start_run_dir` writes config.json before any work,
`write_results` the rows and plot arrays after it, `read_run` reads a finished folder back,
`merge_runs` several of the same settings as one, and `finish` writes the tables, plots and baseline
and applies the gate (docs/architecture.md section 3). A kept folder's config.json may be of an older
version: `read_run` reads it through `pipeline.config.migrate_saved`, and `folder_matches_today`
says whether its settings are still those of today's profile. Nothing here prints: the CLI
(run_audit.py) does.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from attacks.mia.seeds import pool_seeds as pool_mia_seeds
from attacks.tra.evaluate import pool_seeds as pool_tra_seeds
from core.arrays import load_arrays, save_arrays
from core.backends import BACKENDS, build_backend
from core.cache import Cache
from core.device import resolve_device
from core.errors import ConfigError, InputError
from core.io import atomic_write_text
from core.results import Row, read_rows, write_rows
from core.schema import ARRAY_MIA_SCORES, ARRAY_TRA_SCORES, MIA_SEEDS, TRA_SEEDS
from core.seeds import np_rng
from defenses import BUILTIN
from pipeline.config import AuditConfig, from_dict, gate_digest, jobs, load_profile, migrate_saved, run_digest
from pipeline.job import job_splits, run_job
from reports.check import CheckResult, check, make_baseline, read_baseline, write_baseline
from reports.exposure import write_exposure
from reports.html import write_report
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
    cfg = from_dict(AuditConfig.overridden(data, overrides))  # every override in before the config validates
    BACKENDS[cfg.compute.backend].check()  # e.g. Ray not installed: bad input, before anything is written
    device = resolve_device(cfg.run.device)  # auto -> what this machine has; an absent GPU is bad input
    if device == cfg.run.device:
        return cfg
    return dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, device=device))


def default_run_dir(cfg: AuditConfig) -> Path:
    return Path("runs") / f"{cfg.profile}-{run_digest(cfg)}"


def check_splits(cfg: AuditConfig, windows: WindowSet) -> None:
    """InputError, before the run folder exists, when the data cannot be split for some seed: the
    one refusal a job would otherwise meet only after config.json is written."""
    for seed in cfg.run.seed_list:
        job_splits(cfg, windows, seed)


def start_run_dir(cfg: AuditConfig, out: Path) -> None:
    """The run folder with its config.json, written before any work starts."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", cfg.to_json() + "\n")


def _job_task(context: tuple, job: tuple[str, float | None, int]) -> tuple[list[Row], dict[str, Any]]:
    """A backend task: one (defense, eps, seed) job; its bank and attack jobs are tasks of the same backend."""
    cfg, windows, root, backend = context  # cfg's catalog re-imports the run's plug-ins here (digests checked)
    name, eps, seed = job
    return run_job(cfg, name, eps, seed, windows, cache=Cache(root), backend=backend)


def run_all(cfg: AuditConfig, windows: WindowSet, *, cache: Cache,
            on_job: Callable[[list[Row]], None] | None = None) -> tuple[list[Row], Arrays]:
    """Every job for every seed, on the config's backend; the plots keep the first seed's arrays.
    `on_job` sees each job's rows as soon as the job is done (the CLI prints a status line); the
    rows come back in job order whatever order the jobs finish in."""
    todo = [(name, eps, seed) for name, eps in jobs(cfg) for seed in cfg.run.seed_list]
    backend = build_backend(cfg.compute)
    results: dict[int, tuple[list[Row], dict[str, Any]]] = {}
    try:
        if backend.remote and len(todo) > 1:  # jobs in parallel, each a task with its own bank tasks
            if cache.root is None:
                raise InputError("--backend ray needs a cache folder every worker sees (--cache DIR)")
            threads = max(1, math.ceil(cfg.compute.job_cpus))  # a job's own phases use what it asked for
            done = backend.imap_unordered(_job_task, (cfg, windows, str(cache.root), backend), todo, workers=1,
                                          threads=threads, job=True)
        else:
            done = ((i, run_job(cfg, n, e, s, windows, cache=cache, backend=backend))
                    for i, (n, e, s) in enumerate(todo))
        for i, result in done:
            results[i] = result
            if on_job is not None:
                on_job(result[0])
    finally:
        backend.close()
    rows: list[Row] = []
    arrays: Arrays = {}
    by_row: dict[tuple[str, float | None], list[dict[str, Any]]] = {}
    for i, (name, eps, _) in enumerate(todo):
        rows += results[i][0]
        arrays.setdefault((name, eps), results[i][1])
        by_row.setdefault((name, eps), []).append(results[i][1])
    for (name, eps), seed_arrays in by_row.items():
        rows += seed_pool_rows(cfg, name, eps, seed_arrays)
    return rows, arrays


# what a row of several seeds pools: (the plot array each seed saves, the pooled rows' component, how,
# the config section whose n_boot the bootstrap takes)
SEED_POOLS = ((ARRAY_MIA_SCORES, MIA_SEEDS, pool_mia_seeds, "mia"),
              (ARRAY_TRA_SCORES, TRA_SEEDS, pool_tra_seeds, "tra"))


def seed_pool_rows(cfg: AuditConfig, name: str, eps: float | None, seed_arrays: list[dict[str, Any]]) -> list[Row]:
    """The headline MIA and the calibrated TRA pooled over a row's seeds (attacks/seeds.py), as rows of
    the first seed; none for one seed, or for a family some seed kept no scores of."""
    out: list[Row] = []
    for key, component, pool, section in SEED_POOLS:
        runs = [a.get(key) for a in seed_arrays]
        if len(runs) < 2 or not all(r is not None and len(r) for r in runs):
            continue
        try:
            pooled = pool(runs, n_boot=getattr(cfg, section).n_boot,
                          rng=np_rng(cfg.run.seed, "seeds", component, name, str(eps)))
        except ValueError as exc:
            log.warning("%s eps=%s: the %s scores of its seeds cannot be pooled (%s)", name, eps, component, exc)
            continue
        out += [Row(defense=name, eps_target=eps, seed=cfg.run.seed, component=component, metric=k, value=v)
                for k, v in pooled.items()]
    return out


def write_results(out: Path, rows: list[Row], arrays: Arrays) -> None:
    write_rows(out / "results.jsonl", rows)
    save_arrays(out / "arrays.pt", arrays)


def read_run(run_dir: Path) -> tuple[AuditConfig, list[Row], Arrays]:
    """A finished run folder's config, rows and plot arrays (for --report-only)."""
    try:
        cfg = read_config(run_dir)
        rows = read_rows(run_dir / "results.jsonl")
    except FileNotFoundError as exc:
        raise InputError(f"--report-only {run_dir}: {Path(exc.filename).name} missing; "
                         "give the folder of a finished run") from exc
    except (json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"--report-only {run_dir}: malformed config.json or results.jsonl ({exc})") from exc
    arrays = load_arrays(run_dir / "arrays.pt") if (run_dir / "arrays.pt").exists() else {}
    return cfg, rows, arrays


def read_config(run_dir: Path) -> AuditConfig:
    """A run folder's config.json, also as an older version wrote it (`migrate_saved`); ConfigError
    naming the folder and why when this version cannot read it."""
    return config_from_saved(json.loads((run_dir / "config.json").read_text(encoding="utf-8")), run_dir)


def config_from_saved(data: Any, run_dir: Path) -> AuditConfig:
    """`read_config` of config.json's parsed contents `data` (from the folder `run_dir`)."""
    try:
        data, notes = migrate_saved(data)
        for note in notes:
            log.info("%s/config.json: read as today's config: %s", run_dir, note)
        return from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"--report-only {run_dir}: its config.json cannot be read by this version ({exc})") from exc


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts as {dotted key: leaf}; lists are leaves."""
    if not isinstance(d, dict) or (prefix and not d):
        return {prefix: d}
    return {k: v for key, sub in d.items() for k, v in _flat(sub, f"{prefix}.{key}" if prefix else key).items()}


def _what_computes(cfg: AuditConfig) -> dict[str, Any]:
    """Everything in a config that determines its jobs' numbers, flattened: not the backend, not the
    profile's name, not which defenses and eps it covers, not where plug-in files lay; each covered
    defense's complete settings."""
    d = cfg.to_dict()
    d.pop("profile")
    d.pop("compute")
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("defenses", "eps", "plugins")}
    d["defense_settings"] = {name: cfg.defense_spec(name).settings for name in cfg.run.defenses}
    return _flat(d)


def settings_differ(kept: AuditConfig, today: AuditConfig) -> list[str]:
    """The dotted config keys whose values differ between a kept run's config and today's, or that
    only one of them has."""
    then, now = _what_computes(kept), _what_computes(today)
    return sorted(k for k in then.keys() | now.keys() if then.get(k, _MISSING) != now.get(k, _MISSING))


def folder_matches_today(folder: Path) -> tuple[bool, list[str]]:
    """Whether a finished run folder's settings are those of today's profile (the one it names, for
    the same defenses and eps), and the dotted config keys that differ. InputError when the folder
    or its profile cannot be read. (The index of results/ compares with the folder's own recorded
    command instead: pipeline/notes.py.)"""
    cfg = read_config(Path(folder))
    data = load_profile(cfg.profile)
    data["run"] = {**data.get("run", {}), "defenses": list(cfg.run.defenses), "eps": list(cfg.run.eps)}
    differ = settings_differ(cfg, from_dict(data))
    return not differ, differ


_MISSING = object()


def _settings(cfg: AuditConfig) -> dict[str, Any]:
    """What must agree for runs to share one table: everything but the profile's name, where the
    jobs ran, and which defenses and eps they covered."""
    d = cfg.to_dict()
    d.pop("profile")
    d.pop("compute")
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("defenses", "eps")}
    return d


def merge_runs(run_dirs: list[Path]) -> tuple[AuditConfig, list[Row], Arrays]:
    """Finished run folders of the same settings as one run: the config covers every defense and eps
    of them, rows and arrays are theirs, both in the order one run of all their jobs would have. A grid run in
    parts (one eps, one job, one machine at a time) is reported as one table this way."""
    runs = [(d, *read_run(d)) for d in run_dirs]
    first = runs[0]
    owner: dict[tuple, Path] = {}
    rows: list[Row] = []
    arrays: Arrays = {}
    for d, cfg, run_rows, run_arrays in runs:
        if _settings(cfg) != _settings(first[1]):
            raise InputError(f"--report-only {d}: its settings differ from {first[0]}'s; only runs of the same "
                             "settings (other defenses or eps) make one table")
        for job in sorted({(r.defense, r.eps_target, r.seed) for r in run_rows}, key=str):
            if job in owner:
                raise InputError(f"--report-only: job {job} is in both {owner[job]} and {d}; give folders that "
                                 "hold different jobs")
            owner[job] = d
        rows += run_rows
        arrays.update(run_arrays)
    # built-in defenses in registry order (that of `--defense all`), then plug-ins as first seen
    seen = list(dict.fromkeys(n for _, cfg, _, _ in runs for n in cfg.run.defenses))
    names = sorted(seen, key=lambda n: BUILTIN.index(n) if n in BUILTIN else len(BUILTIN))
    eps = sorted({e for _, cfg, _, _ in runs for e in cfg.run.eps})
    cfg = dataclasses.replace(first[1], run=dataclasses.replace(first[1].run, defenses=tuple(names), eps=tuple(eps)))
    order = {job: i for i, job in enumerate(jobs(cfg))}  # the job order one run of the merged config has
    rows.sort(key=lambda r: (order[(r.defense, r.eps_target)], r.seed))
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
    """Tables, plots, exposure, report.html, the baseline and the gate, shared by a run and --report-only:
    (Markdown, check)."""
    md = write_tables(rows, out)
    write_plots(rows, arrays, out)
    write_exposure(arrays, out)
    write_report(rows, arrays, out)  # last: it embeds the plots just drawn
    table = build_table(rows)
    if write_baseline_to is not None:
        write_baseline(write_baseline_to, make_baseline(table, profile=cfg.profile, config_digest=gate_digest(cfg)))
    return md, (None if baseline is None else check(table, baseline))
