"""Notes that write themselves: a kept run folder's provenance, its NOTES.md and the index of kept
folders (docs/results.md says how they are used; the headline table is reports/headline.py's).

Every text here is a pure function of a folder's own files (`config.json`, `results.jsonl`,
`provenance.json`), so regenerating it gives the same bytes, and a test can tell a hand-edited
or stale note from a current one. Nothing here measures: numbers come from the table pivot
(reports/table.py), and each rate is shown with its interval and sample size, each bound with its
ceiling, as in the tables.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from core.io import atomic_write_text
from core.results import Row
from core.schema import DIVERGED, JOB_FROM_CACHE, ONERUN_DIVERGED, RUN, WALL_S
from reports.headline import Cell, count, headline_table
from reports.table import build_table, row_label

GENERATOR = "python run_audit.py --write-notes"


@dataclasses.dataclass(frozen=True, kw_only=True)
class KeptFolder:
    """One kept run folder, as read by pipeline/notes.py: its rows, raw config and provenance, and
    whether re-running its command today would use the settings it was made with."""

    path: str  # relative to the repository, with "/" separators
    config: dict[str, Any]
    provenance: dict[str, Any] | None
    rows: tuple[Row, ...]
    differs: tuple[str, ...] | None  # dotted config keys that differ from today's; None: not comparable
    why_not_comparable: str = ""

    @property
    def current(self) -> bool:
        return self.differs is not None and not self.differs


def read_provenance(folder: str | Path) -> dict[str, Any] | None:
    """A run folder's provenance.json, or None when it has none (or an unreadable one)."""
    path = Path(folder) / "provenance.json"
    try:
        out = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return out if isinstance(out, dict) else None


def write_provenance(out_dir: str | Path, provenance: dict[str, Any]) -> None:
    """provenance.json of a run folder (core/provenance.py collects it), written atomically."""
    atomic_write_text(Path(out_dir) / "provenance.json", json.dumps(provenance, indent=2, sort_keys=True) + "\n")


def wall_s(rows: list[Row] | tuple[Row, ...]) -> float:
    """The rows' jobs' wall seconds, summed (`run/wall_s`)."""
    return sum(r.value for r in rows if (r.component, r.metric) == WALL_S and isinstance(r.value, float))


# -- a folder's notes --------------------------------------------------------------------------------
def _provenance_lines(folder: KeptFolder) -> list[str]:
    p = folder.provenance
    if not p:
        return ["- provenance: not recorded (the folder has no provenance.json)"]
    out = [f"- command: `{p.get('command') or 'not recorded'}`"]
    if p.get("commit"):
        out.append(f"- code: commit {p['commit']}" + (" with uncommitted changes" if p.get("dirty") else ""))
    if p.get("added_in"):
        out.append(f"- added to the repository in commit {p['added_in']}")
    machine = [f"{p['cores']} CPU cores" if p.get("cores") else "cores not recorded",
               f"device {p.get('device') or 'not recorded'}"]
    if p.get("gpu"):
        machine.append(str(p["gpu"]))
    if p.get("torch"):
        machine.append(f"torch {p['torch']}")
    out.append("- machine: " + ", ".join(machine))
    if not p.get("recorded", True):
        out.append(f"- how this was recorded: {p.get('note') or 'backfilled after the run'}")
    return out


def job_caveats(rows: list[Row]) -> list[str]:
    """What the run itself recorded that a reader must know: per job, from its rows."""
    by_job: dict[tuple, dict[tuple[str, str], Any]] = {}
    for r in rows:
        by_job.setdefault((r.defense, r.eps_target, r.seed), {})[(r.component, r.metric)] = r.value
    out = []
    for (defense, eps, seed), v in by_job.items():
        label = f"{row_label(defense, eps)} (seed {seed})"
        notes = []
        if v.get(DIVERGED):
            notes.append(f"training diverged: {v[DIVERGED]}")
        if v.get(ONERUN_DIVERGED):
            where = v[ONERUN_DIVERGED]
            notes.append(f"the one-run audit's model diverged ({where}); the step audit stands")
        for comp, name in (("audit.step", "step audit"), ("audit.onerun", "one-run audit")):
            lb, ceiling = v.get((comp, "eps_lb")), v.get((comp, "max_certifiable"))
            claim = v.get((comp, "eps_claimed"))
            if isinstance(lb, int | float) and isinstance(ceiling, int | float):
                if round(lb, 2) >= round(ceiling, 2):  # at the ceiling as the tables print it
                    notes.append(f"{name} bound at its ceiling {ceiling:.2f}: the true loss may be larger")
                elif lb <= 0:
                    notes.append(f"{name} bound 0: inconclusive, not evidence that the claim holds")
                if isinstance(claim, int | float) and math.isfinite(claim) and ceiling <= claim:
                    notes.append(f"{name} ceiling {ceiling:.2f} is not above the claim {claim:.3g}: this audit "
                                 "could not have refuted it")
        form = v.get(("audit.step", "form_p"))
        if isinstance(form, int | float) and form < 1e-3:
            notes.append(f"the step audit's closed form disagrees with the release (KS p = {form:.2g}): its bound "
                         "describes the formula, not the code")
        fpr_min = v.get(("mia.best", "fpr_min"))
        unresolved = [f"{f:g} %" for f in (1, 0.1) if isinstance(fpr_min, int | float) and fpr_min > f / 100]
        if unresolved:
            notes.append(f"MIA's smallest resolvable FPR is {100 * fpr_min:.2f} %: TPR at "
                         f"{' and '.join(unresolved)} FPR is n/a")
        if v.get(JOB_FROM_CACHE):
            notes.append("the job was read from the cache: its numbers and wall time are those of the run that "
                         "computed it")
        n_models, cached = v.get((RUN, "n_models")), v.get((RUN, "models_from_cache"))
        if isinstance(cached, int | float) and cached > 0:
            notes.append(f"{cached:.0f} of {count(n_models)} bank models came from the cache")
        if notes:
            out.append(f"- {label}: " + "; ".join(notes))
    return out


def _sizes(table: list[dict[str, Cell]]) -> list[str]:
    out = []
    for row in table:
        parts = []
        if row.get("mia_nonmembers") is not None:
            parts.append(f"MIA {count(row['mia_nonmembers'])} non-member scores from "
                         f"{count(row.get('mia_nonmember_recordings'))} recordings")
        if row.get("gia_n") is not None:
            parts.append(f"GIA {count(row['gia_n'])} windows")
        if row.get("tra_n") is not None:
            parts.append(f"TRA {count(row['tra_n'])} segment pairs")
        if parts:
            out.append(f"- {row_label(str(row['defense']), row['eps_target'])}: " + ", ".join(parts))
    return out


def folder_notes(folder: KeptFolder) -> str:
    """NOTES.md of one kept folder."""
    cfg = folder.config
    run = cfg.get("run", {}) if isinstance(cfg.get("run"), dict) else {}
    rows = list(folder.rows)
    table = build_table(rows)
    seeds = sorted({r.seed for r in rows})
    lines = [f"# `{folder.path}`", "",
             f"Generated by `{GENERATOR}` from this folder's config.json, results.jsonl and provenance.json. "
             "Do not edit: regenerate.", "", "## How it was made", ""]
    lines += _provenance_lines(folder)
    lines += [f"- profile: {cfg.get('profile', 'not recorded')}; defenses: {', '.join(run.get('defenses', []))}; "
              f"eps: {', '.join(f'{e:g}' for e in run.get('eps', []))}; run seeds: {', '.join(map(str, seeds))}",
              f"- wall time: {wall_s(rows):.0f} s over {sum((r.component, r.metric) == WALL_S for r in rows)} job(s) "
              "(`run/wall_s` in results.jsonl)", "",
              "## Results", "", headline_table(table).rstrip("\n"), "",
              "Every column of every row: `table.md`, `table.csv`, `table.tex`; every number: `results.jsonl`. "
              "Columns: docs/columns.md.", "", "## Sample sizes", ""]
    lines += _sizes(table) or ["- none recorded"]
    lines += ["", "## Caveats the run recorded", ""]
    lines += job_caveats(rows) or ["- none"]
    return "\n".join(lines) + "\n"


# -- the index ---------------------------------------------------------------------------------------
def _status(folder: KeptFolder) -> str:
    if folder.differs is None:
        return f"not comparable ({folder.why_not_comparable})" if folder.why_not_comparable else "not comparable"
    if not folder.differs:
        return "current"
    shown = ", ".join(f"`{k}`" for k in folder.differs[:4]) + (" ..." if len(folder.differs) > 4 else "")
    return f"older settings: {len(folder.differs)} differ ({shown})"


def index_markdown(folders: list[KeptFolder], root: str) -> str:
    """results/README.md: one line per kept folder, and whether today's code would run it alike."""
    lines = [f"# Kept run folders under `{root}/`", "",
             f"Generated by `{GENERATOR}`; do not edit. Each folder is a finished run, kept as data: its `NOTES.md` "
             "says how it was made and what it recorded, and `python run_audit.py --report-only FOLDER --out DIR` "
             "rebuilds its tables. \"current\" means re-running the folder's command with today's code and "
             "profiles would use the same settings; \"older settings\" lists the config keys that differ, so its "
             "numbers are an earlier experiment's and are not merged with current ones silently.", "",
             "| folder | profile | jobs | seeds | wall time, s | settings | notes |", "|---|---|---|---|---|---|---|"]
    for f in folders:
        jobs = sorted({row_label(r.defense, r.eps_target) for r in f.rows})
        seeds = sorted({r.seed for r in f.rows})
        rel = f.path[len(root) + 1:] if f.path.startswith(root + "/") else f.path
        lines.append(f"| `{rel}` | {f.config.get('profile', '--')} | {', '.join(jobs)} | "
                     f"{', '.join(map(str, seeds))} | {wall_s(f.rows):.0f} | {_status(f)} | "
                     f"[NOTES.md]({rel}/NOTES.md) |")
    current = sum(f.current for f in folders)
    lines += ["", f"{current} of {len(folders)} folders are current."]
    return "\n".join(lines) + "\n"
