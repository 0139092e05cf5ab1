"""The CI regression gate (docs/gate.md): `--write-baseline PATH` and `--check BASELINE.json`.

A baseline is a JSON file holding, for every table row (defense, eps_target), each attack-strength
column with a value and an absolute tolerance, plus the audit verdicts:

    {"format": 1, "profile": "smoke", "config_digest": "...", "seeds": 1,
     "rows": [{"defense": "dpsgd", "eps_target": 1.0, "guarantee": "(eps,delta)-DP",
               "metrics": {"mia_auc": {"value": 0.52, "tolerance": 0.1}, ...},
               "verdicts": {"verdict_step": "not refuted", "verdict_onerun": "inconclusive"}}, ...]}

`check` fails a row when an attack got stronger than `value + tolerance` (for the attack metrics
"higher = stronger attack"), when a sample size (gia_n, tra_n; mia_fpr_min rising) shrank, when a
proven guarantee's verdict is `violated`, when any verdict turns
from not violated to `violated`, or when the run lacks a row or a number the baseline has (a gate
that cannot compare must not pass). A `violated` verdict fails the gate only if it survives Holm's
step-down correction over every audit verdict the run's rows give (each audit tests its claim at
5 %; a run of 7 rows x 2 audits would otherwise fail by chance far more often than 5 %): `holm`.
Which columns are gated, in which direction and with which
default tolerance is each column's own record in the catalogue (`reports/columns.py`), so a
tolerance follows its column's name. Tolerances: with one seed, those defaults, sized from the
seed-to-seed spread measured on the `smoke` profile (docs/gate.md); with several seeds, the
larger of that default and 3 standard deviations across the seeds. Edit the file to tighten them.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.io import atomic_write_text
from core.schema import PROVEN
from reports.columns import views
from reports.table import row_label

FORMAT = 1
Z_SEEDS = 3.0
INCLUSION_P = 1e-3  # a sampling rate this unlikely under the plan (`inclusion_p`) fails the gate
FAMILY_ALPHA = 0.05  # the gate's family-wise error rate over its audit verdicts
P_OF_VERDICT = {"verdict_step": "p_step", "verdict_onerun": "p_onerun"}  # each verdict's p-value column
Cell = float | str | None


@dataclasses.dataclass(frozen=True)
class CheckResult:
    failures: list[str]
    compared: int  # numbers compared

    @property
    def passed(self) -> bool:
        return not self.failures


def _key(defense: Any, eps: Any) -> tuple[str, float | None]:
    return str(defense), None if eps is None else float(eps)


def _label(key: tuple[str, float | None]) -> str:
    return row_label(*key)


def make_baseline(table: list[dict[str, Cell]], *, profile: str, config_digest: str) -> dict[str, Any]:
    """A baseline from a finished run's table rows (reports.table.build_table)."""
    rows = []
    view = views()
    for row in table:
        metrics = {}
        for m, floor in view.default_tolerance.items():
            v = row.get(m)
            if isinstance(v, int | float) and math.isfinite(v):
                std = row.get(m + "_std")
                tol = max(floor, Z_SEEDS * std) if isinstance(std, int | float) and math.isfinite(std) else floor
                metrics[m] = {"value": float(v), "tolerance": float(tol)}
        rows.append({"defense": row["defense"], "eps_target": row["eps_target"], "guarantee": row.get("guarantee"),
                     "metrics": metrics, "verdicts": {v: row.get(v) for v in view.verdicts}})
    seeds = max([int(r.get("seeds") or 1) for r in table] or [1])
    return {"format": FORMAT, "profile": profile, "config_digest": config_digest, "seeds": seeds, "rows": rows}


def write_baseline(path: str | Path, baseline: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(baseline, indent=2, sort_keys=True) + "\n")


def read_baseline(path: str | Path) -> dict[str, Any]:
    """Parse and validate a baseline file; InputError (exit 2) names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--check {path}: no such baseline file (write one with --write-baseline {path})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"--check {path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("rows"), list):
        raise InputError(f"--check {path}: not a baseline file of format {FORMAT} (expected keys format, rows)")
    for i, row in enumerate(data["rows"]):
        if not isinstance(row, dict) or "defense" not in row or not isinstance(row.get("metrics"), dict):
            raise InputError(f"--check {path}: rows[{i}] needs 'defense', 'eps_target' and 'metrics'")
        for m, entry in row["metrics"].items():
            ok = isinstance(entry, dict) and all(isinstance(entry.get(k), int | float) for k in ("value", "tolerance"))
            if not ok or entry["tolerance"] < 0:
                raise InputError(f"--check {path}: rows[{i}].metrics.{m} needs a numeric value and a tolerance >= 0")
    return data


def holm(p_values: list[float], alpha: float = FAMILY_ALPHA) -> list[bool]:
    """Holm's step-down procedure: which hypotheses are rejected with family-wise error <= alpha
    (S. Holm, "A simple sequentially rejective multiple test procedure", Scand. J. Statist. 1979)."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    rejected = [False] * len(p_values)
    for rank, i in enumerate(order):
        if p_values[i] > alpha / (len(p_values) - rank):
            break
        rejected[i] = True
    return rejected


def significant_violations(table: list[dict[str, Cell]], alpha: float = FAMILY_ALPHA) -> set[tuple]:
    """(row key, verdict column) of the `violated` verdicts that Holm's correction keeps, over every
    verdict with a claim in the table. A violated verdict without a p-value (a run before the
    p-values were recorded) counts as significant: the gate must not pass on a missing number."""
    tests = []
    for row in table:
        for vname, pname in P_OF_VERDICT.items():
            if row.get(vname) not in (None, "n/a"):
                p = row.get(pname)
                p = float(p) if isinstance(p, int | float) and math.isfinite(p) else (
                    0.0 if row.get(vname) == "violated" else 1.0)
                tests.append(((_key(row["defense"], row["eps_target"]), vname), p, row.get(vname) == "violated"))
    rejected = holm([p for _, p, _ in tests], alpha)
    return {key for (key, _, violated), rej in zip(tests, rejected, strict=True) if violated and rej}


def plan_failures(row: dict[str, Cell]) -> list[str]:
    """A row whose evidence does not describe its training: other steps, another sampling rate or
    spread than the claim was accounted with, or a step audit whose closed form is not the release."""
    out = []
    steps, ran, p = row.get("steps"), row.get("steps_run"), row.get("inclusion_p")
    if isinstance(steps, int | float) and isinstance(ran, int | float) and ran != steps:
        out.append(f"the target's training ran {ran:.0f} of its {steps:.0f} planned steps (the claim counts them all)")
    if isinstance(p, int | float) and p < INCLUSION_P:
        out.append(f"the target's sampler drew units at rate {row.get('inclusion_rate')}, not the plan's q "
                   f"(binomial p = {p:.2g}; the accountant assumes q)")
    form = row.get("form_p")
    if isinstance(form, int | float) and form < INCLUSION_P:
        out.append(f"the step audit's closed form disagrees with the defense's release (KS p = {form:.2g}): its "
                   "bound speaks of the formula, not of the code that trained the target")
    spread = row.get("inclusion_dispersion_p")
    if isinstance(spread, int | float) and spread < INCLUSION_P:
        out.append(f"the target's batch sizes do not vary as Poisson sampling at the plan's q would make them "
                   f"(dispersion p = {spread:.2g}): batches were not drawn as the accountant assumes")
    return out


def check(table: list[dict[str, Cell]], baseline: dict[str, Any]) -> CheckResult:
    """Compare a run's table rows with a baseline; every failure is one readable line."""
    ours = {_key(r["defense"], r["eps_target"]): r for r in table}
    kept = significant_violations(table)
    failures: list[str] = []
    compared = 0
    view = views()
    for base in baseline["rows"]:
        key = _key(base["defense"], base.get("eps_target"))
        row = ours.get(key)
        if row is None:
            failures.append(f"{_label(key)}: row missing from this run (run it, or write a new baseline)")
            continue
        for m, entry in sorted(base["metrics"].items()):
            v = row.get(m)
            if not isinstance(v, int | float) or not math.isfinite(v):
                failures.append(f"{_label(key)}: {m} was not measured in this run (baseline {entry['value']:.4g})")
                continue
            compared += 1
            why = view.gate_reason.get(m, "attack stronger")
            falling = view.gated.get(m) == "falling"
            if falling and v < entry["value"] - entry["tolerance"]:
                failures.append(f"{_label(key)}: {m} = {v:.4g} is below the baseline {entry['value']:.4g} "
                                f"- tolerance {entry['tolerance']:.4g} ({why})")
            elif not falling and v > entry["value"] + entry["tolerance"]:
                failures.append(f"{_label(key)}: {m} = {v:.4g} exceeds the baseline {entry['value']:.4g} "
                                f"+ tolerance {entry['tolerance']:.4g} ({why})")
        failures += [f"{_label(key)}: {f}" for f in plan_failures(row)]
        for vname in view.verdicts:
            now, before = row.get(vname), (base.get("verdicts") or {}).get(vname)
            if now != "violated" or (key, vname) not in kept:  # not violated, or not after Holm's correction
                continue
            if row.get("guarantee") == PROVEN:
                failures.append(f"{_label(key)}: {vname} is violated for a proven {PROVEN} guarantee "
                                f"(eps_lb above the accounted epsilon: the implementation leaks)")
            elif before != "violated":
                failures.append(f"{_label(key)}: {vname} turned violated (baseline: {before})")
    return CheckResult(failures=failures, compared=compared)
