"""The terminal summary: one line per row, at most `WIDTH` characters (docs/usage.md section 2).

What the CLI prints at the end of a run and as each job finishes: the defense, eps, the claim (run /
step), both audits' bounds with their ceilings and verdicts, the headline MIA AUC with its interval,
GIA success, the TRA AUC and the bank's ATE. A row of several seeds shows the MIA and TRA readings
pooled over the seeds' targets, as the table's headline cells do (not the mean of per-seed AUCs).
Every number's n, the other columns and the paper's reference rows stay in table.md / table.csv /
table.tex. With `colour`, verdicts carry `rich` markup (red violated, green not refuted, yellow
inconclusive); the widths are those of the plain text.
"""
from __future__ import annotations

import math

from reports.table import seed_pooled, trained_nothing

Cell = float | str | None
WIDTH = 120
VERDICT_SHORT = {"violated": "violated", "not refuted": "not refuted", "inconclusive": "inconclusive", "n/a": "n/a"}
VERDICT_STYLE = {"violated": "bold red", "not refuted": "green", "inconclusive": "yellow"}
# (header, width, right-aligned); the cells below fill them in this order
FIELDS = (("defense", 11, False), ("eps", 4, True), ("claim", 10, True), ("step (ceil)", 14, True),
          ("verdict", 12, False), ("1-run (ceil)", 14, True), ("verdict", 12, False),
          ("MIA AUC [95%]", 18, False), ("GIA", 4, True), ("TRA", 4, True), ("ATE m", 6, True))


def _f(v: Cell, digits: int) -> str:
    return f"{float(v):.{digits}f}" if isinstance(v, int | float) and math.isfinite(float(v)) else "--"


def _short(v: Cell) -> str:
    """0.799 -> .799, 1.0 -> 1.00: AUCs in three characters after the point."""
    text = _f(v, 3)
    return text[1:] if text.startswith("0.") else text


def _bound(row: dict[str, Cell], col: str, ceil: str) -> str:
    return "--" if row.get(col) is None else f"{_f(row.get(col), 2)} ({_f(row.get(ceil), 2)})"


def cells(row: dict[str, Cell]) -> list[str]:
    """The summary's cells of one table row (reports/table.py `build_table`), plain text."""
    eps = "--" if row.get("eps_target") is None else f"{float(row['eps_target']):g}"
    run_claim = row.get("eps_claimed")
    claimed = isinstance(run_claim, int | float) and math.isfinite(float(run_claim))
    claim = f"{_f(run_claim, 2)}/{_f(row.get('eps_step_claimed'), 2)}" if claimed else "--"
    auc = seed_pooled(row, "mia_auc")  # several seeds: the table's pooled reading, not a mean
    mia = "--" if row.get(auc) is None else \
        f"{_short(row[auc])} [{_short(row.get(auc + '_lo'))},{_short(row.get(auc + '_hi'))}]"
    gia = "--" if row.get("gia_success") is None else f"{100 * float(row['gia_success']):.0f}%"
    tra_col = seed_pooled(row, "tra_auc")
    tra = "--" if row.get(tra_col) is None else _short(row[tra_col])
    if trained_nothing(row):
        mia, gia, tra = "diverged", "--", "--"
    return [str(row["defense"]), eps, claim, _bound(row, "eps_lb_step", "eps_lb_step_max"),
            VERDICT_SHORT.get(str(row.get("verdict_step")), "--"), _bound(row, "eps_lb_onerun", "eps_lb_onerun_max"),
            VERDICT_SHORT.get(str(row.get("verdict_onerun")), "--"), mia, gia, tra, _f(row.get("ate"), 2)]


def _line(values: list[str], colour: bool, verdicts: tuple[int, ...] = ()) -> str:
    out = []
    for i, ((_, width, right), v) in enumerate(zip(FIELDS, values, strict=True)):
        v = v if len(v) <= width else v[: width - 1] + "~"  # never wider than its field
        padded = v.rjust(width) if right else v.ljust(width)
        if colour and i in verdicts and v in VERDICT_STYLE:
            padded = f"[{VERDICT_STYLE[v]}]{padded}[/]"
        out.append(padded)
    return " ".join(out).rstrip()


def header() -> str:
    return _line([h for h, _, _ in FIELDS], False)


def summary_line(row: dict[str, Cell], *, colour: bool = False) -> str:
    """One row's line (verdicts marked up for `rich` when `colour`)."""
    return _line(cells(row), colour, verdicts=(4, 6))


def summary(table: list[dict[str, Cell]], *, colour: bool = False) -> str:
    """The header and one line per row, then where the full table is."""
    lines = [header(), *(summary_line(r, colour=colour) for r in table)]
    return "\n".join(lines) + "\n"
