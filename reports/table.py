"""results.jsonl rows -> the table: a pivot, computing no metric (docs/architecture.md section 3).

The column catalogue (`reports/columns.py`, read at call time through `views()`) fixes the CSV's
columns, the (component, metric) row each measured column comes from, the summary's columns and how
each cell is shown. Rows of several seeds are averaged (with a `_std` column when there is more
than one seed).
Columns whose attack has not run are left empty, never filled with a guess; a row whose training
diverged says where in its `diverged` column, and its unmeasured columns stay empty.
"""
from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from core.io import atomic_write_text
from core.results import Row
from core.schema import DIVERGED
from reports.columns import views
from reports.frontier import frontier_sentences
from reports.markdown import Cell, markdown_table, row_label
from reports.paper import PAPER_EPS, PAPER_LABELS, PAPER_ROWS
from reports.tuning import tuning_block


def file_stem(defense: str, eps: float | None) -> str:
    """How a row's plot files are named: 'roc-gani-eps1.png', 'roc-none.png' (stem after the kind)."""
    return defense if eps is None else f"{defense}-eps{eps:g}"


def build_table(rows: list[Row]) -> list[dict[str, Cell]]:
    """One dict per (defense, eps_target), in first-seen order, with the catalogue's columns as keys."""
    groups: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    seeds: dict[tuple, set[int]] = defaultdict(set)
    view = views()
    wanted = {src: col for col, src in view.sources.items()}
    for r in rows:
        key = (r.defense, r.eps_target)
        seeds[key].add(r.seed)
        col = wanted.get((r.component, r.metric))
        if col is not None:
            groups[key][col].append(r.value)
    table = []
    for key in seeds:
        out: dict[str, Cell] = {"defense": key[0], "eps_target": key[1], "seeds": len(seeds[key])}
        for col in view.columns:
            if col in out:
                continue
            # NaN is "measured but undefined" (e.g. an unresolvable TPR): like results.jsonl's null
            vals = [v for v in groups[key].get(col, [])
                    if v is not None and not (isinstance(v, float) and math.isnan(v))]
            out[col] = _mean(vals)
            # a number measured once over all seeds (e.g. pooled over them) has no spread
            if len(seeds[key]) > 1 and len(vals) > 1 and all(isinstance(v, int | float) for v in vals):
                m = float(sum(vals)) / len(vals)
                out[col + "_std"] = math.sqrt(sum((v - m) ** 2 for v in vals) / max(len(vals) - 1, 1))
        table.append(out)
    return table


def _mean(vals: list) -> Cell:
    if not vals:
        return None
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
        return float(sum(vals)) / len(vals)
    distinct = sorted({str(v) for v in vals})
    return distinct[0] if len(distinct) == 1 else "/".join(distinct)


def _fmt(v: Cell, col: str, percent: bool = False) -> str:
    if v is None:
        return "--" if percent else ""
    if isinstance(v, float):
        if percent and col in views().fractions:
            return f"{100 * v:.1f}"
        return f"{v:.4g}"
    return str(v)


def to_csv(table: list[dict[str, Cell]]) -> str:
    cols = list(views().columns) + sorted({k for row in table for k in row if k.endswith("_std")})
    lines = [",".join(cols)]
    for row in table:
        cells = []
        for c in cols:
            s = "" if row.get(c) is None else (repr(row[c]) if isinstance(row[c], float) else str(row[c]))
            cells.append(f'"{s}"' if "," in s else s)
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


PAPER_COLS = {"mia_success", "gia_similarity", "tra_success", "ate"}


def _cell(row: dict[str, Cell], col: str) -> str:
    """A summary cell: the mean, "± std" when the row has several seeds, "[lo, hi]" for a column with
    a 95% interval, and "n/a" where the sample cannot resolve the column."""
    v = views()
    if row.get(col) is None and col in v.resolved_by and row.get(v.resolved_by[col]) is not None:
        return "n/a"
    text = _fmt(row.get(col), col, percent=True)
    std = row.get(col + "_std")
    if isinstance(std, float) and isinstance(row.get(col), float) and col not in v.no_spread:
        text += " ± " + _fmt(std, col, percent=True)
    lo, hi = (row.get(c) for c in v.intervals.get(col, ("", "")))
    if isinstance(lo, float) and isinstance(hi, float):
        text += f" [{_fmt(lo, col, percent=True)}, {_fmt(hi, col, percent=True)}]"
    return text


def _summary_rows(table: list[dict[str, Cell]]) -> list[list[str]]:
    """Our rows, each followed by the paper's published row for the same configuration."""
    out = []
    summary = views().summary
    for row in table:
        out.append([_cell(row, c) for c in summary])
        paper = PAPER_ROWS.get(str(row["defense"]))
        if paper is not None and row["eps_target"] in (PAPER_EPS, None):
            label = f"paper: {PAPER_LABELS[str(row['defense'])]}"
            out.append([label] + [_fmt(paper.get(c), c, percent=True) if c in PAPER_COLS else ""
                                  for c in summary[1:]])
    return out


def trained_nothing(row: dict[str, Cell]) -> bool:
    """A row whose bank diverged: no model to attack or measure, only the divergence (an attack's own
    model diverging, such as the one-run audit's, leaves the rest of the row standing)."""
    return bool(row.get("diverged")) and row.get("ate") is None


def seed_pooled(row: dict[str, Cell], col: str) -> str:
    """`col`, or its pooled-over-seeds partner `col_seeds` where the row has one (several seeds)."""
    return col + "_seeds" if isinstance(row.get(col + "_seeds"), float) else col


def paper_rows(table: list[dict[str, Cell]]) -> list[list[str]]:
    """The paper's published rows for the defenses of `table` (at the paper's eps), once each, as
    cells of `PAPER_COLS` in summary order."""
    cols = [c for c in views().summary if c in PAPER_COLS]
    seen = dict.fromkeys(str(r["defense"]) for r in table if r["eps_target"] in (PAPER_EPS, None))
    return [[PAPER_LABELS[d]] + [_fmt(PAPER_ROWS[d].get(c), c, percent=True) for c in cols]
            for d in seen if d in PAPER_ROWS]


def to_markdown(table: list[dict[str, Cell]]) -> str:
    """Our rows, then the paper's published rows in a small table of their own (table.tex keeps them
    interleaved, in italics, as a paper's table would)."""
    v = views()
    ours = markdown_table([c + (" (%)" if c in v.fractions else "") for c in v.summary],
                          [[_cell(row, c) for c in v.summary] for row in table])
    paper = paper_rows(table)
    if not paper:
        return ours
    cols = [c for c in v.summary if c in PAPER_COLS]
    head = ["published in the paper (its settings, not re-run)"] + [c + (" (%)" if c in v.fractions else "")
                                                                    for c in cols]
    return ours + "\n" + markdown_table(head, paper)


def _tex_escape(s: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#")):
        s = s.replace(a, b)
    return s


def to_latex(table: list[dict[str, Cell]]) -> str:
    v = views()
    head = [_tex_escape(c) + (r" (\%)" if c in v.fractions else "") for c in v.summary]
    lines = [r"\begin{tabular}{" + "l" * 3 + "r" * (len(v.summary) - 3) + "}", r"\toprule",
             " & ".join(head) + r" \\", r"\midrule"]
    for cells in _summary_rows(table):
        text = [_tex_escape(c).replace(" ± ", r" $\pm$ ") for c in cells]
        if cells[0].startswith("paper: "):
            text = [r"\textit{" + t + "}" if t else t for t in text]
        lines.append(" & ".join(text) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_tables(rows: list[Row], out_dir: str | Path) -> str:
    """Write table.csv, table.tex, table.md atomically; returns the Markdown."""
    out_dir = Path(out_dir)
    table = build_table(rows)
    md = to_markdown(table) + frontier_block(table) + tuning_block(rows)
    atomic_write_text(out_dir / "table.csv", to_csv(table))
    atomic_write_text(out_dir / "table.tex", to_latex(table))
    atomic_write_text(out_dir / "table.md", md)
    return md


def frontier_block(table: list[dict[str, Cell]]) -> str:
    """table.md's closing section: per eps, the best ATE among the claims no audit refutes
    (reports/frontier.py); empty when no row has an eps."""
    lines = frontier_sentences(table)
    if not lines:
        return ""
    return "\nPrivacy-utility frontier (bank ATE; error bars: the sd over seeds, else over the bank's models):\n\n" + \
        "".join(f"- {line}\n" for line in lines)


def _context(row: dict[str, Cell], col: str) -> str:
    """What a status cell needs to be read: a bound's ceiling, a rate's sample size."""
    v = views()
    ceiling = v.ceilings.get(col)
    if ceiling is not None and row.get(ceiling) is not None:
        return f" (ceiling {_fmt(row[ceiling], ceiling, percent=True)})"
    n_col, what = v.sample_sizes.get(col, ("", ""))
    if row.get(n_col) is not None:
        n = row[n_col]
        return f" (n = {n:.0f} {what})" if isinstance(n, float) else f" (n = {n} {what})"
    return ""


def status_line(rows: list[Row]) -> str:
    """One finished job's summary in one line, for the CLI to print as soon as the job is done:
    'done gani eps=1 (seed 0): privacy_unit window, eps_lb_step 11.82 (ceiling 11.82), verdict_step
    violated, ...'."""
    (row,) = build_table(rows)
    seeds = sorted({r.seed for r in rows})
    v = views()
    cells = [f"{c} {_cell(row, c)}{' %' if c in v.fractions else ''}{_context(row, c)}" for c in v.status
             if row.get(c) is not None]
    return f"done {row_label(str(row['defense']), row['eps_target'])} (seed {seeds[0]}): " + ", ".join(cells)


def diverged_notes(rows: list[Row]) -> list[str]:
    """One line per row whose training diverged: 'gani eps=0.5 (seed 0): training diverged: ...'."""
    return [f"{row_label(r.defense, r.eps_target)} (seed {r.seed}): training diverged: {r.value}"
            for r in rows if (r.component, r.metric) == DIVERGED]
