"""The privacy-utility frontier (docs/results.md section 5): the bank's ATE against the *claimed*
eps and against the *audited* one, and, per eps, the defense with the lowest ATE among those whose
claim neither audit refutes.

A claim the audit refutes does not buy the utility it advertises, so the right panel puts each row
at the step audit's lower bound on its per-step eps, next to its per-step claim, with the ceiling
of the audit's sample marked (`frontier_plot`, reports/eps_plots.py). Drawn from the table's cells only.

A row's ATE is the mean over its bank's models (over its seeds when it has several), so its 95 %
interval is Student's t on that mean (`mean_interval`), and two rows are compared by the Welch
interval of their difference (`difference`): the models of two banks are independent draws of two
training recipes on the same data.
"""
from __future__ import annotations

import math
from collections import defaultdict

from core.intervals import fieller_independent, t_interval, welch_interval

Cell = float | str | None  # a table cell, as reports/table.py builds them
REFUTED = "violated"
VERDICTS = ("verdict_step", "verdict_onerun")


def num(v: Cell) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(float(v)) else None


def bar(row: dict[str, Cell]) -> float | None:
    """A row's ATE error bar: the sd over seeds when it has several, else the sd over the bank's models."""
    return num(row.get("ate_std")) if num(row.get("ate_std")) is not None else num(row.get("ate_sd"))


def draws(row: dict[str, Cell]) -> tuple[str, float | None, float | None]:
    """What a row's ATE spreads over: ("seeds", sd, n) when it has several seeds, else ("models", sd, n)
    over its bank."""
    seeds = num(row.get("seeds"))
    if seeds is not None and seeds > 1:
        return "seeds", num(row.get("ate_std")), seeds
    return "models", num(row.get("ate_sd")), num(row.get("ate_n"))


def spread(row: dict[str, Cell]) -> tuple[float, float, int] | None:
    """(mean, sd, n) a row's ATE interval rests on (`draws`); None without an ATE, a finite sd or two
    draws."""
    mean, (_, sd, n) = num(row.get("ate")), draws(row)
    if mean is None or sd is None or n is None or n < 2:
        return None
    return mean, sd, int(n)


def mean_interval(row: dict[str, Cell], level: float = 0.95) -> tuple[float, float] | None:
    """Student's t interval of the row's mean ATE (core/intervals.py)."""
    s = spread(row)
    return None if s is None else t_interval(*s, level=level)


def difference(a: dict[str, Cell], b: dict[str, Cell], level: float = 0.95) -> tuple[float, float, float] | None:
    """(a - b, lo, hi): the difference of two rows' mean ATE with its Welch t interval (core/intervals.py)."""
    sa, sb = spread(a), spread(b)
    return None if sa is None or sb is None else welch_interval(sa, sb, level=level)


def ratio(a: dict[str, Cell], b: dict[str, Cell], level: float = 0.95) -> tuple[float, float, float] | None:
    """(a / b, lo, hi): the ratio of two rows' mean ATE with Fieller's interval for independent samples
    (core/intervals.py); lo and hi are nan when it is unbounded."""
    sa, sb = spread(a), spread(b)
    return None if sa is None or sb is None else fieller_independent(sa, sb, level=level)


def refuted_by(row: dict[str, Cell]) -> list[str]:
    """The audits whose verdict on the row's claim is 'violated'."""
    return [v.removeprefix("verdict_").replace("onerun", "one-run") for v in VERDICTS if row.get(v) == REFUTED]


def _fmt_ate(row: dict[str, Cell]) -> str:
    b = bar(row)
    return f"{float(row['ate']):.2f} m" + (f" (sd {b:.2f})" if b is not None else "")


def frontier_sentences(table: list[dict[str, Cell]]) -> list[str]:
    """One sentence per eps: the lowest bank ATE among the rows whose claim no audit refutes, the
    rows within two error bars of it (not told apart), and the rows refuted or without an ATE."""
    by_eps: dict[float, list[dict[str, Cell]]] = defaultdict(list)
    for row in table:
        if row.get("eps_target") is not None:
            by_eps[float(row["eps_target"])].append(row)
    out = []
    for eps in sorted(by_eps):
        rows = by_eps[eps]
        refuted = [r for r in rows if refuted_by(r)]
        kept = [r for r in rows if not refuted_by(r) and num(r.get("ate")) is not None]
        missing = [r for r in rows if not refuted_by(r) and num(r.get("ate")) is None]
        parts = []
        if kept:
            best = min(kept, key=lambda r: float(r["ate"]))
            b0 = bar(best) or 0.0
            close = [r for r in kept if r is not best
                     and float(r["ate"]) - float(best["ate"]) <= 2 * max(b0, bar(r) or 0.0)]
            parts.append(f"lowest ATE among the claims no audit refutes: `{best['defense']}` {_fmt_ate(best)}")
            if close:
                parts.append("within two error bars of it, so not told apart: "
                             + ", ".join(f"`{r['defense']}` {_fmt_ate(r)}" for r in close))
        else:
            parts.append("no defense whose claim the audits do not refute has an ATE")
        if refuted:
            parts.append("refuted, so not compared: " + ", ".join(
                f"`{r['defense']}` ({' and '.join(refuted_by(r))} audit)" for r in refuted))
        if missing:
            parts.append("no ATE (" + ", ".join(
                f"`{r['defense']}`{': diverged' if r.get('diverged') else ''}" for r in missing) + ")")
        out.append(f"eps {eps:g}: " + "; ".join(parts) + ".")
    return out
