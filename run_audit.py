"""Privacy-attack audit harness for neural inertial navigation: the CLI (the work of one table row,
and the run's config, are in attacks/suite.py).

    python run_audit.py --defense gani --eps 1.0
    python run_audit.py --defense all --eps 1.0 --profile default
    python run_audit.py --data ronin:/path/to/ronin --defense dpsgd --eps 0.5,1,2,4

A run is one config (a profile from configs/ plus flags and --set overrides), written to
<out>/config.json before any work starts; then, for each (defense, eps), the target model is
trained under the defense and evaluated; every number goes to results.jsonl and the tables
(table.csv, table.tex, table.md) are pivots of it. Exit codes: 0 success, 1 --check regression,
2 bad input, 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from attacks.suite import ATTACK_FAMILIES, AuditConfig, jobs, run_job
from core.arrays import load_arrays, save_arrays
from core.cache import Cache, content_key
from core.errors import ConfigError, InputError, TrainingDiverged
from core.io import atomic_write_text
from core.results import Row, read_rows, write_rows
from defenses import DEFENSES
from reports.check import check, make_baseline, read_baseline, write_baseline
from reports.plots import write_plots
from reports.table import build_table, write_tables
from targets.data.sources import check_source, load_recordings
from targets.data.windows import build_windows

PROFILES = Path(__file__).resolve().parent / "configs"
log = logging.getLogger("run_audit")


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
