"""What each part of a defense costs: kept run folders that switch its parts on one at a time, each
beside the one before it (docs/findings.md, the `ablation FOLDER` generated block).

The folders under FOLDER are the steps, in the order of their paths (name them `1-...`, `2-...`).
Each holds one job, or the same jobs at other settings, so unlike the other blocks one job may be in
several folders. A step shows what its command set, its claimed eps, the share of per-example rows
its clipping shortened, and its bank ATE with Student's t interval over the bank's models. The
change from the step before (the step just before when both hold one job, whatever its defense, so
that `none` -> `dpsgd` is a step; else the latest earlier step that holds the same job) is the
difference of the two banks' mean ATE with its Welch interval (reports/frontier.py), which treats
the banks' models as independent draws. Banks trained on the same splits (same run seed and data)
have positively correlated errors, so a paired interval would usually be narrower: the Welch
interval is the cautious one.
"""
from __future__ import annotations

import math

from reports.frontier import Cell, difference, mean_interval, num
from reports.markdown import STALE_NOTE, markdown_table, number, row_label
from reports.notes import KeptFolder

HEAD = ("step", "folder", "what its command sets", "job", "claimed eps", "rows clipped", "bank ATE, m [95 %]",
        "models", "change from the step before, m [95 %]")
SHOWN_FLAGS = ("--defense", "--eps", "--set", "--tune", "--shadows", "--profile", "--attacks", "--seeds")


def command_settings(argv: list[str] | None) -> str:
    """The part of a recorded command that chooses what runs (not where it writes, its cache, or its output)."""
    if not argv:
        return "--"
    shown, i = [], 0
    while i < len(argv):
        flag = str(argv[i])
        takes_value = i + 1 < len(argv) and not str(argv[i + 1]).startswith("--")
        if flag in SHOWN_FLAGS:
            shown.append(f"{flag} {argv[i + 1]}" if takes_value else flag)
        i += 2 if takes_value else 1
    return "`" + " ".join(shown) + "`" if shown else "--"


def _eps(row: dict[str, Cell]) -> str:
    claimed = row.get("eps_claimed")
    if claimed == "inf" or (isinstance(claimed, float) and math.isinf(claimed)):
        return "none (no noise)"
    return number(claimed) if isinstance(claimed, float) else "--"


def _ate(row: dict[str, Cell]) -> str:
    interval = mean_interval(row)
    if num(row.get("ate")) is None:
        return "--"
    return number(row["ate"]) + ("" if interval is None else f" [{number(interval[0])}, {number(interval[1])}]")


def _change(row: dict[str, Cell], before: dict[str, Cell] | None) -> str:
    d = None if before is None else difference(row, before)
    return "--" if d is None else f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"


def _job(row: dict[str, Cell]) -> tuple[str, float | None]:
    eps = row.get("eps_target")
    return str(row["defense"]), eps if isinstance(eps, float) else None


def ablation_block(steps: list[tuple[KeptFolder, list[dict[str, Cell]]]], source: str, *, stale: bool) -> str:
    """The generated block: one line per job of each step folder (its table rows), in path order."""
    body, before, last = [], {}, []  # before: (defense, eps) -> its row in the latest step that held it
    for k, (folder, table) in enumerate(steps, start=1):
        for row in table:
            # a step of one job follows a step of one job whatever the defense (none -> dpsgd is a step too)
            prior = last[0] if len(last) == 1 and len(table) == 1 else before.get(_job(row))
            frac = num(row.get("clipped_frac"))
            body.append([str(k), f"`{folder.path}`", command_settings((folder.provenance or {}).get("argv")),
                         row_label(*_job(row)), _eps(row), "--" if frac is None else f"{100 * frac:.0f} %",
                         _ate(row), number(num(row.get("ate_n")), 0), _change(row, prior)])
        before.update({_job(r): r for r in table})
        last = table
    lines = [f"From the kept folders under `{source}` (how each was made: its NOTES.md), one step each, in order. "
             "Bank ATE: the mean over the bank's models with Student's t 95 % interval; the change from the step "
             "before (the step just before; where steps hold several jobs, the latest that holds the same one): "
             "the difference of the two means with Welch's 95 % "
             "interval, which treats the two banks as independent (cautious where they share their splits). "
             "Rows clipped: the share of per-example gradient rows that clipping shortened.", ""]
    if stale:
        lines += [STALE_NOTE, ""]
    lines.append(markdown_table(HEAD, body).rstrip("\n"))
    return "\n".join(lines) + "\n"
