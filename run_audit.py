"""Privacy-attack audit harness for neural inertial navigation: the CLI (flags, exit codes, printing;
the run itself is pipeline/, docs/architecture.md).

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
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.text import Text
from tqdm import tqdm

from core.backends import BACKENDS, STATUS_LOGGER
from core.cache import Cache
from core.errors import ConfigError, InputError, TrainingDiverged
from core.io import atomic_write_text
from core.progress import PROGRESS_LOGGER, Tick
from core.provenance import collect
from core.results import Row
from core.tuning import tune_process
from defenses import BUILTIN, DEFENSES
from pipeline.config import ATTACK_FAMILIES, AuditConfig
from pipeline.notes import render_all
from pipeline.run import (
    build_config,
    check_splits,
    default_run_dir,
    finish,
    load_baseline,
    merge_runs,
    run_all,
    start_run_dir,
    write_results,
)
from reports.check import CheckResult
from reports.notes import read_provenance, write_provenance
from reports.summary import summary, summary_line
from reports.table import build_table, diverged_notes, row_label, status_line
from targets.data.sources import check_source, load_recordings
from targets.data.windows import build_windows

log = logging.getLogger("run_audit")
REPO = Path(__file__).resolve().parent


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="run_audit.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--defense", help=f"defense name(s), comma separated, or 'all' ({', '.join(DEFENSES)})")
    p.add_argument("--plugin", dest="plugins", action="append", default=[], metavar="FILE.py",
                   help="a file whose module-level dict DEFENSES adds defenses (repeatable; docs/plugins.md)")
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
    p.add_argument("--report-only", type=Path, action="append", metavar="DIR",
                   help="rebuild the tables and plots of the finished run in DIR without training; repeat it "
                        "with --out OUT to merge runs of the same settings (other defenses or eps) into OUT")
    p.add_argument("--check", type=Path, metavar="BASELINE.json",
                   help="exit 1 when an attack is stronger than the baseline allows or a proven guarantee "
                        "is violated (the CI gate)")
    p.add_argument("--write-baseline", type=Path, metavar="PATH", help="write a baseline for --check from this run")
    p.add_argument("--write-notes", action="store_true",
                   help="regenerate every kept folder's NOTES.md under results/, results/README.md and the generated "
                        "blocks of README.md and docs/ from the kept folders (docs/results.md), then exit")
    p.add_argument("--tune", choices=("public", "off"),
                   help="tune each defense's declared hyperparameters on public recordings first (docs/defenses.md "
                        "section 5), or run their defaults (default: the profile's tune.mode)")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N (default cpu); a missing GPU exits 2")
    p.add_argument("--backend", choices=sorted(BACKENDS),
                   help="where the bank's trainings and the jobs run: local processes (default) or Ray")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="join this existing Ray cluster (with --backend ray; default: start a local Ray)")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no status lines, no table on stdout")
    p.add_argument("--verbose", action="store_true", help="log each epoch and phase at INFO level")
    return p


def _floats(text: str, flag: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ConfigError(f"{flag} {text!r}: expected comma-separated numbers") from exc


def load_config(args: argparse.Namespace) -> AuditConfig:
    """Profile JSON, then the CLI flags, then --set overrides; validated before anything runs."""
    run: dict[str, Any] = {}
    choices: dict[str, dict[str, Any]] = {"run": run}
    if args.defense:
        names = [d.strip() for d in args.defense.split(",") if d.strip()]
        run["defenses"] = list(BUILTIN) if names == ["all"] else names
    if args.eps:
        run["eps"] = _floats(args.eps, "--eps")
    if args.delta is not None:
        run["delta"] = args.delta
    if args.seed is not None:
        run["seed"] = args.seed
    if args.seeds is not None:
        run["seeds"] = args.seeds
    if args.data:
        choices["data"] = {"source": args.data}
    if args.attacks:
        run["attacks"] = [a.strip() for a in args.attacks.split(",") if a.strip()]
    if args.shadows is not None:
        choices["bank"] = {"n_models": args.shadows}
    if args.plugins:
        run["plugins"] = [str(Path(f).expanduser().resolve()) for f in args.plugins]
    if args.device:
        run["device"] = args.device
    if args.tune:
        choices["tune"] = {"mode": args.tune}
    compute = {k: v for k, v in (("backend", args.backend), ("ray_address", args.ray_address)) if v}
    if compute:
        choices["compute"] = compute
    return build_config(args.profile, choices, args.overrides)


class _StatusHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a line is emitted (main() may run many times in one process)."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value: object) -> None:
        pass


def show_status(on: bool) -> None:
    """The phase status lines (one per phase of every job) on stderr, unless --quiet."""
    status = logging.getLogger(STATUS_LOGGER)
    status.setLevel(logging.INFO if on else logging.WARNING)
    if not any(isinstance(h, _StatusHandler) for h in status.handlers):
        handler = _StatusHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
        status.addHandler(handler)
    status.propagate = False  # not twice with --verbose


class _Bars(logging.Handler):
    """Draws each phase's ticks (core/progress.py) as one tqdm bar on stderr, removed when the phase ends."""

    def __init__(self) -> None:
        super().__init__()
        self.bars: dict[tuple[int, int], tqdm] = {}

    def emit(self, record: logging.LogRecord) -> None:
        tick = getattr(record, "tick", None)
        if not isinstance(tick, Tick):
            return
        key = (record.process or 0, tick.phase)  # phase ids are per process
        bar = self.bars.get(key)
        if bar is None:
            if tick.ended:
                return
            bar = self.bars[key] = tqdm(total=tick.total, desc=tick.desc, leave=False, file=sys.stderr)
        bar.n = tick.done
        if tick.note:
            bar.set_postfix_str(tick.note, refresh=False)
        bar.refresh()
        if tick.ended:
            bar.close()
            del self.bars[key]

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()
        super().close()


def show_progress(on: bool) -> None:
    """Progress bars on stderr (a terminal, not --quiet); otherwise the ticks are DEBUG records,
    which no CLI level shows."""
    progress = logging.getLogger(PROGRESS_LOGGER)
    for handler in [h for h in progress.handlers if isinstance(h, _Bars)]:
        progress.removeHandler(handler)
        handler.close()
    progress.setLevel(logging.DEBUG if on else logging.NOTSET)  # ticks are DEBUG records
    progress.propagate = not on  # a bar, not also a log line
    if on:
        progress.addHandler(_Bars())


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM unwinds like Ctrl-C: worker pools are shut down, caches stay valid


def _print(text: str) -> None:
    """Print a summary, its verdicts in colour on a terminal (rich markup), plain when piped."""
    if sys.stdout.isatty():
        Console(highlight=False, soft_wrap=True).print(text, end="")
    else:
        print(Text.from_markup(text).plain, end="", flush=True)


def report(rows: list[Row], out: Path, result: CheckResult | None, args: argparse.Namespace) -> int:
    """Print the compact summary and the gate's findings; the exit code (1 when the gate failed). The
    full table (every column, n and interval, the paper's rows) is table.md, not the terminal."""
    if not args.quiet:
        _print(summary(build_table(rows), colour=True))
        print("full table (every column, its n and interval, the paper's rows): table.md, table.csv, table.tex")
        print(f"results in {out}")
    if result is None:
        return 0
    for line in result.failures:
        print(f"check: {line}", file=sys.stderr)
    if result.failures:
        print(f"check FAILED against {args.check}: {len(result.failures)} regression(s)", file=sys.stderr)
        return 1
    print(f"check passed against {args.check}: {result.compared} numbers within tolerance, no verdict regressed")
    return 0


def job_done(rows: list[Row]) -> None:
    """As each job finishes: a short 'done' line and its summary line; the full status line goes to the log."""
    log.info("%s", status_line(rows))
    (row,) = build_table(rows)
    seed = min(r.seed for r in rows)
    print(f"done {row_label(str(row['defense']), row['eps_target'])} (seed {seed})", flush=True)
    _print(summary_line(row, colour=True) + "\n")


def _argv(argv: list[str] | None) -> list[str]:
    return list(sys.argv[1:] if argv is None else argv)


def resolve_command(argv: list[str]) -> AuditConfig:
    """The config a recorded command would run with today's code and profiles (a kept folder's
    settings are compared with it); ConfigError when today's CLI refuses the command's flags."""
    try:
        args, unknown = build_parser().parse_known_args(argv)
    except SystemExit as exc:  # argparse refused a value (it has printed why)
        raise ConfigError(f"this version's CLI refuses {' '.join(argv)!r}") from exc
    if unknown:
        raise ConfigError(f"flags this version does not know: {' '.join(unknown)}")
    return load_config(args)


def write_notes(args: argparse.Namespace) -> int:
    """--write-notes: every generated note of the repository, written atomically."""
    texts = render_all(REPO, resolve_command)
    for path, text in texts.items():
        atomic_write_text(path, text)
    if not args.quiet:
        print(f"wrote {len(texts)} generated files (NOTES.md of each kept folder, results/README.md, docs blocks)")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    show_status(not args.quiet)
    tune_process()  # numpy BLAS on one thread, malloc keeps its pages (core/tuning.py)
    show_progress(not args.quiet and sys.stderr.isatty())
    try:
        if args.write_notes:
            return write_notes(args)
        if args.report_only is not None:
            if len(args.report_only) > 1 and args.out is None:
                raise InputError("--report-only given several folders: name the merged run's folder with --out")
            cfg, rows, arrays = merge_runs(args.report_only)
            baseline = load_baseline(args.check, cfg)
            out = args.out or args.report_only[0]
            if args.out is not None:  # a new run folder, complete: config, rows, arrays, then tables and plots
                if any(args.out.resolve() == d.resolve() for d in args.report_only):
                    raise InputError(f"--out {args.out} is one of the --report-only folders: its config and "
                                     "provenance would be overwritten; give a new folder")
                prov = collect(_argv(argv), device="cpu", merged_from=[read_provenance(d) for d in args.report_only])
                start_run_dir(cfg, out)
                write_provenance(out, prov)
                write_results(out, rows, arrays)
            _, result = finish(rows, arrays, out, cfg, write_baseline_to=args.write_baseline, baseline=baseline)
            return report(rows, out, result, args)
        cfg = load_config(args)
        baseline = load_baseline(args.check, cfg)
        check_source(cfg.data)
        recordings = load_recordings(cfg.data, seed=cfg.run.seed)
        windows = build_windows(recordings, stride=cfg.data.stride)
        check_splits(cfg, windows)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or default_run_dir(cfg)
    prov = collect(_argv(argv), device=cfg.run.device)
    start_run_dir(cfg, out)
    write_provenance(out, prov)
    try:
        on_job = None if args.quiet else job_done
        rows, arrays = run_all(cfg, windows, cache=Cache(args.cache), on_job=on_job)
    except (InputError, TrainingDiverged) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted; no results written to {out}; re-run the same command to resume from the cache",
              file=sys.stderr)
        return 130
    write_results(out, rows, arrays)
    _, result = finish(rows, arrays, out, cfg, write_baseline_to=args.write_baseline, baseline=baseline)
    for line in diverged_notes(rows):  # a result, not an error: the run goes on and exits 0
        print(f"note: {line}", file=sys.stderr)
    return report(rows, out, result, args)


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _terminate)
    sys.exit(main())
