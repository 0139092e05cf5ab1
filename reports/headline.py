"""The headline table of a run's rows, and the generated blocks of the README and docs/ that show it
(docs/results.md): the claim, both audits with their ceilings, each attack family's rate with its
interval and sample size, memorisation, and utility beside the constant-speed baseline. Intervals
and ceilings are each column's partners in the column catalogue (reports/columns.py).
"""
from __future__ import annotations

import re
from collections.abc import Callable

from reports.columns import views
from reports.markdown import markdown_table, number
from reports.table import trained_nothing

Cell = float | str | None
BEGIN = re.compile(r"<!-- begin generated: (?P<spec>[^>]*?) -->\n")
END = "<!-- end generated -->"


# -- cells -------------------------------------------------------------------------------------------
def _pm(row: dict[str, Cell], col: str, digits: int, scale: float = 1.0) -> str:
    """The mean, and '± sd' over seeds where the row has several."""
    v = row.get(col)
    if not isinstance(v, int | float):
        return "--"
    text = number(scale * v, digits)
    std = row.get(col + "_std")
    return text + (f" ± {number(scale * std, digits)}" if isinstance(std, int | float) else "")


def _interval(row: dict[str, Cell], col: str, digits: int, scale: float = 1.0) -> str:
    lo, hi = (row.get(c) for c in views().intervals[col])
    if not (isinstance(lo, int | float) and isinstance(hi, int | float)):
        return ""
    return f" [{number(scale * lo, digits)}, {number(scale * hi, digits)}]"


def count(v: Cell) -> str:
    return f"{v:.0f}" if isinstance(v, int | float) else "--"


def _bound(row: dict[str, Cell], col: str) -> str:
    return f"{_pm(row, col, 2)} ({number(row.get(views().ceilings[col]), 2)})"


HEADLINE_HEAD = ("defense", "unit", "eps", "claim: run / step", "step eps_lb (ceiling)", "verdict",
                 "one-run eps_lb (ceiling)", "verdict", "MIA: attack, AUC [95 %], n", "MIA per target: mean (min-max)",
                 "memorisation [95 %]",
                 "GIA success % [95 %] of n (a lower bound)",
                 "TRA calibrated AUC [95 %], n", "ATE, bank mean (sd), m", "naive ATE, m")


def headline_cells(row: dict[str, Cell]) -> list[str]:
    """One row of the headline table: the defense (with its tuned setting), the claim, both audits with
    their ceilings, the three attack families with intervals and sample sizes, and utility against the
    constant-speed baseline."""
    if trained_nothing(row):  # no trained model: nothing but the divergence to show
        tail = [f"diverged: {row['diverged']}"] + [""] * 6
    else:
        mia = "--" if row.get("mia_auc") is None else (
            f"{row.get('mia_attack')} {_pm(row, 'mia_auc', 3)}{_interval(row, 'mia_auc', 3)}, "
            f"{count(row.get('mia_nonmembers'))}")
        if isinstance(row.get("mia_auc_seeds"), float):  # several seeds: their targets pooled, one interval
            mia = (f"{row.get('mia_attack')} {number(row['mia_auc_seeds'], 3)}{_interval(row, 'mia_auc_seeds', 3)}, "
                   f"{count(row.get('mia_seeds_nonmembers'))}, {count(row.get('seeds'))} seeds pooled")
        spread = "--" if row.get("mia_auc_target_mean") is None else (
            f"{_pm(row, 'mia_auc_target_mean', 3)} ({number(row.get('mia_auc_target_min'), 3)}-"
            f"{number(row.get('mia_auc_target_max'), 3)})")
        mem = "--" if row.get("mem_ratio") is None else f"{_pm(row, 'mem_ratio', 2)}{_interval(row, 'mem_ratio', 2)}"
        gia = "--" if row.get("gia_success") is None else (
            f"{_pm(row, 'gia_success', 1, 100)}{_interval(row, 'gia_success', 1, 100)} of {count(row.get('gia_n'))}")
        tra = "--" if row.get("tra_auc") is None else (
            f"{_pm(row, 'tra_auc', 3)}{_interval(row, 'tra_auc', 3)}, {count(row.get('tra_n'))}")
        if isinstance(row.get("tra_auc_seeds"), float):  # several seeds: their games pooled, one interval
            tra = (f"{number(row['tra_auc_seeds'], 3)}{_interval(row, 'tra_auc_seeds', 3)}, "
                   f"{count(row.get('seeds'))} seeds pooled")
        ate = "--" if row.get("ate") is None else f"{_pm(row, 'ate', 2)} ({number(row.get('ate_sd'), 2)})"
        tail = [mia, spread, mem, gia, tra, ate, number(row.get("ate_naive"), 2)]
    claim = "--" if row.get("eps_claimed") in (None, "inf") else (
        f"{number(row.get('eps_claimed'), 3)} / {number(row.get('eps_step_claimed'), 2)}")
    eps = "--" if row.get("eps_target") is None else f"{row['eps_target']:g}"
    tuned = f" ({row['tuned']})" if row.get("tuned") else ""  # the setting public-data tuning chose, if any
    head = [f"`{row['defense']}`{tuned}", str(row.get("privacy_unit") or "--"), eps, claim, _bound(row, "eps_lb_step"),
            str(row.get("verdict_step") or "--"), _bound(row, "eps_lb_onerun"), str(row.get("verdict_onerun") or "--")]
    return head + tail


def headline_table(table: list[dict[str, Cell]], marks: dict[tuple[str, float | None], str] | None = None) -> str:
    """The headline table of table rows; `marks` appends a footnote mark to a row's defense."""
    body = []
    for row in table:
        cells = headline_cells(row)
        mark = (marks or {}).get((str(row["defense"]), row["eps_target"]), "")
        cells[0] += mark
        body.append(cells)
    return markdown_table(HEADLINE_HEAD, body)


# -- generated blocks --------------------------------------------------------------------------------
def replace_blocks(text: str, render: Callable[[str], str]) -> str:
    """Every `<!-- begin generated: SPEC -->` ... `<!-- end generated -->` block of `text` with its
    body replaced by `render(SPEC)`; ValueError names a block that is not closed."""
    out, at = [], 0
    for m in BEGIN.finditer(text):
        if m.start() < at:
            continue
        end = text.find(END, m.end())
        if end < 0:
            raise ValueError(f"generated block {m.group('spec')!r} has no {END!r}")
        out += [text[at:m.end()], render(m.group("spec").strip())]
        at = end
    return "".join(out) + text[at:]


def block_specs(text: str) -> list[str]:
    return [m.group("spec").strip() for m in BEGIN.finditer(text)]


def rows_block(table: list[dict[str, Cell]], source: str, *, n_folders: int,
               stale: set[tuple[str, float | None]]) -> str:
    """A generated block: the headline table of `table` (the rows of `n_folders` kept folders under
    `source`), with a mark on every (defense, eps) in `stale`: made with settings that differ from
    today's, or that cannot be compared with them."""
    marks = {k: " †" for k in stale}
    lines = [f"From the kept folders under `{source}` ({n_folders} folders; how each was made: its NOTES.md, "
             f"listed in results/README.md). One line per (defense, eps); `n` is the sample size behind each rate, "
             "the ceiling in brackets is the largest bound the audit could certify.", "",
             headline_table(table, marks).rstrip("\n")]
    if stale:
        lines += ["", "† from a folder whose settings differ from what its command gives today, or cannot be "
                  "compared with it (results/README.md says which and why); re-run the folder's command to "
                  "measure it with today's code."]
    return "\n".join(lines) + "\n"
