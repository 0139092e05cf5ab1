"""The audits' table (docs/findings.md): one line per row, every claim and every bound with its
ceiling, the power behind each verdict, and the closed-form check, from a kept run folder only.

Each line reads: the whole-run claim under RDP and under PLD and the one the one-run audit tests
(the tighter); the one-run audit's assumption-free bound (Steinke et al.) and its f-DP reading, each
with its ceiling, its power and verdict; the step audit's bound against the per-step claim, its
power and verdict; and the closed-form check's p-value (`form_p`). The sentence under the table
counts what the verdicts say; it is generated from the rows, like the table.
"""
from __future__ import annotations

import math

from reports.markdown import STALE_NOTE, Cell, markdown_table, number

HEAD = ("defense", "eps", "claim RDP / PLD (tested)", "one-run eps_lb (ceiling)", "f-DP reading (ceiling)",
        "one-run power, verdict", "step eps_lb (ceiling) / claim", "step power, verdict", "closed form p")


def _p(v: Cell) -> str:
    return f"{v:.2g}" if isinstance(v, int | float) and math.isfinite(float(v)) else "--"


def audit_cells(row: dict[str, Cell]) -> list[str]:
    def n(col: str) -> str:
        return number(row.get(col))

    eps = row.get("eps_target")
    return [
        f"`{row['defense']}`", number(eps, 1) if isinstance(eps, int | float) else "--",
        f"{n('eps_claimed')} / {n('eps_claimed_pld')} ({n('eps_onerun_claimed')})",
        f"{n('eps_lb_onerun')} ({n('eps_lb_onerun_max')})",
        f"{n('eps_lb_onerun_fdp')} ({n('eps_lb_onerun_fdp_max')})",
        f"{n('power_onerun')}, {row.get('verdict_onerun') or '--'}",
        f"{n('eps_lb_step')} ({n('eps_lb_step_max')}) / {n('eps_step_claimed')}",
        f"{n('power_step')}, {row.get('verdict_step') or '--'}",
        _p(row.get("form_p")),
    ]


def audit_block(table: list[dict[str, Cell]], source: str, *, stale: bool) -> str:
    """The generated block: the table, and a count of the verdicts."""
    verdicts = [str(r.get(v)) for r in table for v in ("verdict_step", "verdict_onerun") if r.get(v)]
    counts = ", ".join(f"{verdicts.count(w)} `{w}`" for w in ("violated", "not refuted", "inconclusive", "n/a")
                       if w in verdicts)
    lines = [f"From the kept folders under `{source}` (how each was made: its NOTES.md). The tested claim is the "
             "tighter reading of the one-run audit's own run, whose plan counts its canary slots. Power: the chance "
             "that the audit "
             "refutes a claim false by a factor of two (simulated); `not refuted` needs 0.8. The f-DP reading "
             "assumes a Gaussian trade-off curve and sets no verdict.", "",
             markdown_table(HEAD, [audit_cells(r) for r in table]).rstrip("\n"), "",
             f"{len(table)} rows, {len(verdicts)} verdicts: {counts or 'none'}."]
    if stale:
        lines += ["", STALE_NOTE]
    return "\n".join(lines) + "\n"
