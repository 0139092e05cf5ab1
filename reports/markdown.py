"""The Markdown pieces every table and generated block shares: how a row is named, how a number is
shown, a table, and the stale-folder sentence. Kept apart from reports/table.py so that the sections
table.md is built from (reports/tuning.py) can use them without importing the table."""
from __future__ import annotations

import math

Cell = float | str | None


def row_label(defense: str, eps: float | None) -> str:
    """How a (defense, eps_target) row is named in plots and messages: 'gani eps=1', 'none'."""
    return defense if eps is None else f"{defense} eps={eps:g}"


# a generated block's closing line when a folder it reads is stale (pipeline/notes.py decides which)
STALE_NOTE = ("The folder's settings differ from what its command gives today, or cannot be compared with it "
              "(results/README.md says which and why): re-run it to measure today's code.")


def number(v: Cell, digits: int = 2) -> str:
    """A finite number at fixed digits, else "--" (the generated blocks' cells)."""
    return f"{v:.{digits}f}" if isinstance(v, int | float) and math.isfinite(float(v)) else "--"


def markdown_table(head: list[str] | tuple[str, ...], body: list[list[str]]) -> str:
    """A Markdown table: the header, the rule, one line per row of cells."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body]) + "\n"
