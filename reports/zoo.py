"""The zoo's table (docs/audits.md section 8): one line per planted bug, beside its honest twin.

A zoo run holds pairs of rows, a bug `X` and its twin `X-twin` (tests/plugins/zoo/). For each, the
table shows what every check said: the step audit's bound (ceiling) against the per-step claim and
its verdict, the one-run audit's verdict, and the plan checks (`reports/check.py::plan_failures`:
steps, sampling rate and spread, closed form; with the batch-size spread test's p-value). A bug is
*caught* when a verdict is `violated` or a plan check fails; a twin should be caught by nothing.
Numbers come from the kept run folder only.
"""
from __future__ import annotations

from reports.check import plan_failures
from reports.markdown import STALE_NOTE, Cell, markdown_table, number

TWIN = "-twin"
HEAD = ("bug", "row", "step eps_lb (ceiling) / claim", "step verdict", "one-run verdict",
        "plan checks (sampling, closed form)", "caught")


def caught(row: dict[str, Cell]) -> bool:
    """Whether any check flagged the row: a `violated` verdict or a failed plan check."""
    return "violated" in (row.get("verdict_step"), row.get("verdict_onerun")) or bool(plan_failures(row))


def _cells(bug: str, label: str, row: dict[str, Cell]) -> list[str]:
    spread = row.get("inclusion_dispersion_p")
    sampling = ("failed" if plan_failures(row) else "passed") + (
        f" (spread p = {spread:.2g})" if isinstance(spread, int | float) else "")
    bound = f"{number(row.get('eps_lb_step'))} ({number(row.get('eps_lb_step_max'))})"
    return [f"`{bug}`", label, f"{bound} / {number(row.get('eps_step_claimed'))}",
            str(row.get("verdict_step") or "--"), str(row.get("verdict_onerun") or "--"), sampling,
            "yes" if caught(row) else "no"]


def zoo_pairs(table: list[dict[str, Cell]]) -> list[tuple[dict[str, Cell], dict[str, Cell]]]:
    """(bug row, twin row) for every bug whose twin is in the table, in the table's order."""
    by_name = {str(r["defense"]): r for r in table}
    return [(r, by_name[f"{r['defense']}{TWIN}"]) for r in table
            if not str(r["defense"]).endswith(TWIN) and f"{r['defense']}{TWIN}" in by_name]


def zoo_block(table: list[dict[str, Cell]], source: str, *, stale: bool) -> str:
    """The generated block: the pairs' lines, and how many bugs were caught and twins flagged."""
    pairs = zoo_pairs(table)
    body = []
    for bug, twin in pairs:
        body += [_cells(str(bug["defense"]), "bug", bug), _cells(str(bug["defense"]), "twin", twin)]
    n_bugs = sum(caught(b) for b, _ in pairs)
    n_twins = sum(caught(t) for _, t in pairs)
    lines = [f"From the kept folder `{source}` (how it was made: its NOTES.md). Each bug beside its honest "
             "twin; `caught`: a `violated` verdict or a failed plan check.", "",
             markdown_table(HEAD, body).rstrip("\n"), "",
             f"{n_bugs} of {len(pairs)} bugs caught; {n_twins} of {len(pairs)} twins flagged."]
    if stale:
        lines += ["", STALE_NOTE]
    return "\n".join(lines) + "\n"
