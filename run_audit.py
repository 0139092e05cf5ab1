"""Privacy-attack audit harness for neural inertial navigation: the CLI and the orchestration.

    python run_audit.py --defense gani --eps 1.0
    python run_audit.py --defense all --eps 1.0 --profile default
    python run_audit.py --data ronin:/path/to/ronin --defense dpsgd --eps 0.5,1,2,4

A run is one config (a profile from configs/ plus flags and --set overrides), written to
<out>/config.json before any work starts; then, for each (defense, eps), the target model is
trained under the defense and evaluated; every number goes to results.jsonl and the tables
(table.csv, table.tex, table.md) are pivots of it. Exit codes: 0 success, 2 bad input.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from attacks.audit_run import AuditRunConfig, one_run_audit, step_audit
from attacks.bank import BankConfig, Recipe, compute_signals, train_bank
from attacks.gia_run import GiaRunConfig, run_gia
from attacks.mia_run import MiaResult, MiaRunConfig, run_mia
from attacks.tra import TraConfig, run_game
from core.arrays import load_arrays, pack, save_arrays, unpack
from core.cache import Cache, content_key
from core.config import Config, require
from core.errors import ConfigError, InputError, TrainingDiverged
from core.io import atomic_write_text
from core.results import Row, read_rows, write_rows
from core.seeds import np_rng
from defenses import DEFENSES
from reports.check import check, make_baseline, read_baseline, write_baseline
from reports.plots import write_plots
from reports.table import build_table, write_tables
from targets.data.sources import DataConfig, check_source, load_recordings, mean_speed
from targets.data.splits import SplitConfig, make_splits
from targets.data.windows import WindowSet, build_windows
from targets.evaluate import METRICS, evaluate_utility
from targets.model import ModelConfig, count_parameters
from targets.train import TrainConfig, predictor

PROFILES = Path(__file__).resolve().parent / "configs"
log = logging.getLogger("run_audit")
ATTACK_FAMILIES = ("mia", "gia", "tra", "audit")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig(Config):
    """What to run: defenses x eps, the run seed, the guarantee's delta."""

    defenses: tuple[str, ...] = ("none",)
    eps: tuple[float, ...] = (1.0,)
    delta: float = 1e-5
    seed: int = 0
    seeds: int = 1  # repetitions with run seeds seed, seed+1, ...; the data stay those of `seed`
    max_val_windows: int = 4000
    attacks: tuple[str, ...] = ATTACK_FAMILIES

    def validate(self) -> None:
        require(len(self.defenses) > 0, self, "defenses", self.defenses, "name at least one defense")
        for d in self.defenses:
            require(d in DEFENSES, self, "defenses", d, f"unknown defense; choose from {sorted(DEFENSES)} or 'all'")
        require(len(self.eps) > 0, self, "eps", self.eps, "give at least one epsilon")
        for e in self.eps:
            require(e > 0 and np.isfinite(e), self, "eps", e, "epsilon must be a finite number > 0")
        require(0 < self.delta < 1, self, "delta", self.delta, "must be in (0, 1)")
        for a in self.attacks:
            require(a in ATTACK_FAMILIES, self, "attacks", a, f"unknown attack family; choose from {ATTACK_FAMILIES}")
        require(self.seeds >= 1, self, "seeds", self.seeds, "must be >= 1")
        require(self.max_val_windows >= 1, self, "max_val_windows", self.max_val_windows, "must be >= 1")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AuditConfig(Config):
    """One run's whole configuration; `defense_settings` maps a defense name to its config dict."""

    profile: str = "default"
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    split: SplitConfig = dataclasses.field(default_factory=SplitConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    bank: BankConfig = dataclasses.field(default_factory=BankConfig)
    mia: MiaRunConfig = dataclasses.field(default_factory=MiaRunConfig)
    gia: GiaRunConfig = dataclasses.field(default_factory=GiaRunConfig)
    tra: TraConfig = dataclasses.field(default_factory=TraConfig)
    audit: AuditRunConfig = dataclasses.field(default_factory=AuditRunConfig)
    defense_settings: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        for name, settings in self.defense_settings.items():
            require(name in DEFENSES, self, "defense_settings", name, f"unknown defense; known {sorted(DEFENSES)}")
            DEFENSES[name].config_cls.from_dict(settings)  # raises ConfigError naming the bad key

    def defense_config(self, name: str) -> Config:
        return DEFENSES[name].config_cls.from_dict(self.defense_settings.get(name, {}))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="run_audit.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--defense", help=f"defense name(s), comma separated, or 'all' ({', '.join(DEFENSES)})")
    p.add_argument("--eps", help="target epsilon(s), comma separated, each > 0 (ignored by 'none')")
    p.add_argument("--delta", type=float, help="delta of the (eps, delta) guarantee (default 1e-5)")
    p.add_argument("--profile", default="default",
                   help="smoke | default | paper, or a path to a profile JSON file")
    p.add_argument("--data", help="synthetic | ronin:PATH | ridi:PATH | oxiod:PATH")
    p.add_argument("--attacks", help=f"attack families to run, comma separated ({', '.join(ATTACK_FAMILIES)})")
    p.add_argument("--shadows", type=int, metavar="K",
                   help="models in the bank, the target included (K-1 shadow models; default from profile)")
    p.add_argument("--seed", type=int, help="run seed; every other seed is derived from it per purpose")
    p.add_argument("--seeds", type=int, metavar="N",
                   help="repeat every row with N run seeds (seed, seed+1, ...); tables show mean and std")
    p.add_argument("--out", type=Path, help="run folder (default runs/<profile>-<config digest>)")
    p.add_argument("--cache", type=Path, default=Path("runs/cache"),
                   help="content-addressed cache of trained models (default runs/cache)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config value, e.g. --set train.epochs=3 (repeatable)")
    p.add_argument("--report-only", type=Path, metavar="DIR",
                   help="rebuild the tables and plots of the finished run in DIR without training")
    p.add_argument("--check", type=Path, metavar="BASELINE.json",
                   help="exit 1 when an attack is stronger than the baseline allows or a proven guarantee "
                        "is violated (the CI gate)")
    p.add_argument("--write-baseline", type=Path, metavar="PATH", help="write a baseline for --check from this run")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no table on stdout")
    p.add_argument("--verbose", action="store_true", help="log progress at INFO level")
    return p


def _floats(text: str, flag: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ConfigError(f"{flag} {text!r}: expected comma-separated numbers") from exc


def load_config(args: argparse.Namespace) -> AuditConfig:
    """Profile JSON, then the CLI flags, then --set overrides; validated before anything runs."""
    path = Path(args.profile) if args.profile.endswith(".json") else PROFILES / f"{args.profile}.json"
    if not path.exists():
        known = sorted(p.stem for p in PROFILES.glob("*.json"))
        raise ConfigError(f"--profile {args.profile!r}: no such profile ({path}); known: {known}")
    try:
        data: dict[str, Any] = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    data.setdefault("profile", path.stem)
    run = data.setdefault("run", {})
    if args.defense:
        names = [d.strip() for d in args.defense.split(",") if d.strip()]
        run["defenses"] = list(DEFENSES) if names == ["all"] else names
    if args.eps:
        run["eps"] = _floats(args.eps, "--eps")
    if args.delta is not None:
        run["delta"] = args.delta
    if args.seed is not None:
        run["seed"] = args.seed
    if args.seeds is not None:
        run["seeds"] = args.seeds
    if args.data:
        data.setdefault("data", {})["source"] = args.data
    if args.attacks:
        run["attacks"] = [a.strip() for a in args.attacks.split(",") if a.strip()]
    if args.shadows is not None:
        data.setdefault("bank", {})["n_models"] = args.shadows
    return AuditConfig.from_dict(data).with_overrides(args.overrides)


def recipe_of(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> Recipe:
    return Recipe(model_cfg=cfg.model, train_cfg=cfg.train, defense=name,
                  defense_settings=cfg.defense_config(name).to_dict(), eps=eps, delta=cfg.run.delta, seed=seed)


def job_key(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> str:
    """Everything that determines one row's numbers: not the other rows' defenses, eps or seeds."""
    d = cfg.to_dict()
    d.pop("profile")
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("defenses", "eps", "seeds", "seed")}
    d["defense_settings"] = cfg.defense_config(name).to_dict()
    return content_key([d, name, eps, seed])


def mia_rows(result: MiaResult, row) -> list[Row]:
    """Every attack x scope x level number, plus the headline ('mia.best') the table shows."""
    out = [row(f"mia.{a}.{scope}.{level}", k, v)
           for (a, scope, level), nums in result.numbers.items() for k, v in nums.items()]
    out += [row("mia.best", k, v) for k, v in result.headline().items()]
    out += [row("mia.best", "attack", result.best), row("mia.best", "level", result.level)]
    return out


def run_job(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
            cache: Cache, progress: bool) -> tuple[list[Row], dict[str, Any]]:
    """One row's rows and plot arrays, from the cache when this exact job has finished before."""
    key = job_key(cfg, name, eps, seed)
    done = cache.load_state("job", key)
    if done is not None:
        rows, arrays = [Row(**r) for r in done["rows"]], unpack(done["arrays"])
    else:
        rows, arrays = run_defense(cfg, name, eps, seed, windows, cache=cache, progress=progress)
        cache.save_state("job", key, {"rows": [r.to_dict() for r in rows], "arrays": pack(arrays)})
    flag = Row(defense=name, eps_target=eps, seed=seed, component="run", metric="job_from_cache",
               value=float(done is not None))
    return rows + [flag], arrays


def run_defense(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
                cache: Cache, progress: bool) -> tuple[list[Row], dict[str, Any]]:
    """Train the bank under one (defense, eps) with run seed `seed`, measure utility, run the attacks.

    Returns the result rows and the arrays the plots need (ROC curves, sample trajectories).
    """
    start = time.perf_counter()
    splits = make_splits(windows.recordings, n_models=cfg.bank.n_models, cfg=cfg.split,
                         rng=np_rng(seed, "splits"))
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    recipe = recipe_of(cfg, name, eps, seed)
    models = train_bank(recipe, windows, splits, val_idx, cfg=cfg.bank, cache=cache, progress=progress)
    target, train_idx = models[0], windows.windows_of(splits.members(0))
    utility = evaluate_utility(target.model, windows, splits.test,
                               train_speed=mean_speed(windows.target[train_idx]))
    row = lambda component, metric, value, unit=None: Row(  # noqa: E731
        defense=name, eps_target=eps, seed=seed, component=component, metric=metric, value=value, unit=unit)
    rows = [row("utility", m, utility["model"][m], "m" if m != "scale_consistency" else None) for m in METRICS]
    rows += [row("utility.naive", m, utility["naive"][m]) for m in METRICS]
    g = target.defense.guarantee()
    rows += [row("guarantee", k, getattr(g, k)) for k in ("kind", "epsilon", "delta", "privacy_unit",
                                                           "accountant", "sampler")]
    rows.append(row("guarantee", "per_step_epsilon", target.defense.per_step_claim()))
    arrays: dict[str, Any] = {"trajectory": utility["example"]}
    if "mia" in cfg.run.attacks:
        bank_key = content_key([recipe.key(), splits.keep.tolist()])
        signals = compute_signals(models, windows, splits, cache=cache, key=bank_key)
        result = run_mia(signals, cfg.mia)
        rows += mia_rows(result, row)
        arrays["roc"] = result.roc
    if "gia" in cfg.run.attacks:
        gia = run_gia(target, recipe, windows, train_idx, cfg.gia, progress=progress)
        rows += [row(f"gia.{a}.{ckpt}", k, v) for (a, ckpt), nums in gia.numbers.items() for k, v in nums.items()]
        head = gia.headline()
        rows += [row("gia.best", "similarity", head["rs"]), row("gia.best", "success", head["success"]),
                 row("gia.best", "label_error", head["label_error"], "m/s"),
                 row("gia.best", "attack", gia.best), row("gia", "chance_rs", gia.chance_rs)]
        arrays["gia_example"] = gia.example
    if "tra" in cfg.run.attacks:
        nonmembers = np.setdiff1d(np.concatenate([splits.pool, splits.test]), splits.members(0))
        tra = run_game(windows.recordings, predictor(target.model), splits.members(0), nonmembers,
                       cfg.tra, np_rng(seed, "tra"))
        found = tra.scalars()
        rows += [row("tra", "success", found["tra_success"]), row("tra", "advantage", found["tra_advantage"]),
                 row("tra", "success_nonmember", found["tra_success_nonmember"]),
                 row("tra", "auc", found["tra_auc"])]
        rows += [row("tra.detail", k, v) for k, v in found.items()]
        arrays["tra_example"] = tra.example
    if "audit" in cfg.run.attacks:
        rows += [row("audit.step", k, v) for k, v in step_audit(target, recipe, windows, train_idx,
                                                                 cfg.audit).items()]
        if cfg.audit.onerun_canaries:
            found = one_run_audit(recipe, windows, train_idx, val_idx, windows.windows_of(splits.test),
                                  cfg.audit, cache=cache, progress=progress)
            rows += [row("audit.onerun", k, v) for k, v in found.items()]
    n_params = count_parameters(target.model)
    rows += [row("run", "model", f"{cfg.model.variant} ({n_params / 1e6:.2f}M)"),
             row("run", "n_params", n_params), row("run", "n_models", len(models)),
             row("run", "n_train_windows", len(train_idx)),
             row("run", "n_test_recordings", len(splits.test)), row("run", "steps", target.plan.steps),
             row("run", "final_train_loss", target.history[-1]["train_loss"]),
             row("run", "final_val_loss", target.history[-1]["val_loss"]),
             row("run", "models_from_cache", float(sum(m.from_cache for m in models))),
             row("run", "wall_s", time.perf_counter() - start, "s")]
    return rows, arrays


def jobs(cfg: AuditConfig) -> list[tuple[str, float | None]]:
    """(defense, eps) pairs; the non-private baseline has no epsilon and runs once."""
    out: list[tuple[str, float | None]] = []
    for name in cfg.run.defenses:
        if DEFENSES[name].takes_eps:
            out += [(name, e) for e in cfg.run.eps]
        else:
            out.append((name, None))
    return out


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM unwinds like Ctrl-C: worker pools are shut down, caches stay valid


def gate_digest(cfg: AuditConfig) -> str:
    """The config a baseline stands for; the number of seeds is not part of it (a 3-seed baseline
    gates single-seed runs)."""
    d = cfg.to_dict()
    d["run"].pop("seeds")
    return content_key(d)


def load_baseline(args: argparse.Namespace, cfg: AuditConfig) -> dict[str, Any] | None:
    """The --check baseline, read before any work so that a bad file fails fast (exit 2)."""
    if args.check is None:
        return None
    baseline = read_baseline(args.check)
    if baseline.get("profile") != cfg.profile:
        raise InputError(f"--check {args.check}: the baseline is for profile {baseline.get('profile')!r}, "
                         f"this run is {cfg.profile!r}; compare like with like")
    if baseline.get("config_digest") != gate_digest(cfg):
        log.warning("baseline %s was written from a different config (%s, this run %s); comparing anyway",
                    args.check, baseline.get("config_digest"), gate_digest(cfg))
    return baseline


def read_run(run_dir: Path) -> tuple[AuditConfig, list[Row], dict[tuple[str, float | None], dict[str, Any]]]:
    """A finished run folder's config, rows and plot arrays (for --report-only)."""
    try:
        cfg = AuditConfig.from_dict(json.loads((run_dir / "config.json").read_text(encoding="utf-8")))
        rows = read_rows(run_dir / "results.jsonl")
    except FileNotFoundError as exc:
        raise InputError(f"--report-only {run_dir}: {Path(exc.filename).name} missing; "
                         "give the folder of a finished run") from exc
    except (json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"--report-only {run_dir}: malformed config.json or results.jsonl ({exc})") from exc
    arrays = load_arrays(run_dir / "arrays.pt") if (run_dir / "arrays.pt").exists() else {}
    return cfg, rows, arrays


def finish(rows: list[Row], arrays: dict[tuple[str, float | None], dict[str, Any]], out: Path,
           cfg: AuditConfig, args: argparse.Namespace, baseline: dict[str, Any] | None) -> int:
    """Tables, plots, the baseline and the gate, shared by a run and --report-only; the exit code."""
    md = write_tables(rows, out)
    write_plots(rows, arrays, out)
    table = build_table(rows)
    if args.write_baseline:
        write_baseline(args.write_baseline, make_baseline(table, profile=cfg.profile, config_digest=gate_digest(cfg)))
    if not args.quiet:
        print(md, end="")
        print(f"results in {out}")
    if baseline is None:
        return 0
    result = check(table, baseline)
    for line in result.failures:
        print(f"check: {line}", file=sys.stderr)
    if result.failures:
        print(f"check FAILED against {args.check}: {len(result.failures)} regression(s)", file=sys.stderr)
        return 1
    print(f"check passed against {args.check}: {result.compared} numbers within tolerance, no verdict regressed")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    progress = not args.quiet and sys.stderr.isatty()
    try:
        if args.report_only is not None:
            cfg, rows, arrays = read_run(args.report_only)
            return finish(rows, arrays, args.report_only, cfg, args, load_baseline(args, cfg))
        cfg = load_config(args)
        baseline = load_baseline(args, cfg)
        check_source(cfg.data)
        recordings = load_recordings(cfg.data, seed=cfg.run.seed)
        windows = build_windows(recordings, stride=cfg.data.stride)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"{cfg.profile}-{cfg.digest()}"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", cfg.to_json() + "\n")
    cache = Cache(args.cache)
    rows: list[Row] = []
    arrays: dict[tuple[str, float | None], dict[str, Any]] = {}
    try:
        for name, eps in jobs(cfg):
            for seed in range(cfg.run.seed, cfg.run.seed + cfg.run.seeds):
                new_rows, new_arrays = run_job(cfg, name, eps, seed, windows, cache=cache, progress=progress)
                rows += new_rows
                arrays.setdefault((name, eps), new_arrays)  # plots show the first seed
    except (InputError, TrainingDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted; no results written to {out}; re-run the same command to resume from the cache",
              file=sys.stderr)
        return 130
    write_rows(out / "results.jsonl", rows)
    save_arrays(out / "arrays.pt", arrays)
    return finish(rows, arrays, out, cfg, args, baseline)


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _terminate)
    sys.exit(main())
