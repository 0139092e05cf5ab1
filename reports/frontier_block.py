"""The privacy-utility frontier as a generated block (docs/findings.md, `frontier FOLDER [ref=NAME]`):
per eps, every row's bank ATE with its 95 % interval and the setting tuning chose, next to what the
step audit says of its claim; the frontier's sentences (reports/frontier.py); and, with `ref=NAME`,
the difference between that defense's ATE and each other defense's at the same claimed eps, with
its Welch interval (the paper's comparison: GANI against DP-SGD and GANI-DP at equal eps).

Drawn from the kept folder's own rows only, like every generated block.
"""
from __future__ import annotations

import math

from reports.frontier import difference, draws, frontier_sentences, mean_interval, num, ratio, refuted_by
from reports.markdown import STALE_NOTE, Cell, markdown_table, number

HEAD = ("eps", "defense", "tuned", "its search", "bank ATE, m [95 %]", "n", "per-step claim",
        "step audit's bound (ceiling)", "step audit", "one-run audit")


def _tuned(row: dict[str, Cell]) -> str:
    return str(row.get("tuned") or "off (`--tune off`)")


def _search(row: dict[str, Cell]) -> str:
    """The search behind the setting: its trials, the failed ones, and its wall time."""
    trials = num(row.get("tune_trials"))
    if trials is None:
        return "--"
    return f"{trials:.0f} trials, {num(row.get('tune_failed')) or 0:.0f} failed, {number(row.get('tune_s'), 0)} s"


def _ate(row: dict[str, Cell]) -> str:
    if num(row.get("ate")) is None:
        return "diverged" if row.get("diverged") else "--"
    ci = mean_interval(row)
    return number(row["ate"]) + (f" [{number(ci[0])}, {number(ci[1])}]" if ci else "")


def _n(row: dict[str, Cell]) -> str:
    what, _, n = draws(row)
    return f"{n:.0f} {what}" if n is not None else "--"


def _diff(d: tuple[float, float, float]) -> str:
    return f"{d[0]:+.2f} m [{d[1]:+.2f}, {d[2]:+.2f}]"


def frontier_cells(row: dict[str, Cell]) -> list[str]:
    eps = row.get("eps_target")
    return [number(eps, 1) if isinstance(eps, int | float) else "--", f"`{row['defense']}`", _tuned(row),
            _search(row), _ate(row), _n(row), number(row.get("eps_step_claimed")),
            f"{number(row.get('eps_lb_step'))} ({number(row.get('eps_lb_step_max'))})",
            str(row.get("verdict_step") or "--"), str(row.get("verdict_onerun") or "--")]


def comparisons(table: list[dict[str, Cell]], ref: str) -> list[str]:
    """One line per eps at which `ref` has a row: its ATE minus each other defense's, with the interval."""
    out = []
    mine_eps = {float(r["eps_target"]) for r in table if r["defense"] == ref and r.get("eps_target") is not None}
    for eps in sorted(mine_eps):
        at = [r for r in table if r.get("eps_target") is not None and float(r["eps_target"]) == eps]
        mine = next(r for r in at if r["defense"] == ref)
        if num(mine.get("ate")) is None:
            out.append(f"eps {eps:g}: `{ref}` has no ATE" + (" (diverged)" if mine.get("diverged") else "") + ".")
            continue
        parts = []
        for other in (r for r in at if r is not mine):
            d = difference(mine, other)
            if d is None:
                parts.append(f"`{other['defense']}`: no interval (" + ("diverged" if other.get("diverged")
                                                                         else "too few models") + ")")
                continue
            told = f"`{ref}` lower" if d[2] < 0 else f"`{ref}` higher" if d[1] > 0 else "not told apart"
            refuted = [f"`{r['defense']}`'s claim is refuted ({' and '.join(refuted_by(r))} audit)"
                       for r in (mine, other) if refuted_by(r)]
            parts.append(f"minus `{other['defense']}` {_diff(d)} ({told}"
                         + ("; " + ", ".join(refuted) if refuted else "") + ")")
        out.append(f"eps {eps:g}: `{ref}` " + "; ".join(parts or ["has no other defense to compare with"]) + ".")
    return out


def against_untuned(table: list[dict[str, Cell]], untuned: list[dict[str, Cell]]) -> list[str]:
    """One line per job run both tuned and with `--tune off`: the ATE of each, their ratio and difference."""
    out = []
    for off in untuned:
        on = next((r for r in table if (r["defense"], r.get("eps_target")) == (off["defense"], off.get("eps_target"))),
                  None)
        if on is None:
            continue
        label = f"`{off['defense']}`" + (f" eps {float(off['eps_target']):g}" if off.get("eps_target") is not None
                                         else "")
        a, b = num(on.get("ate")), num(off.get("ate"))
        if a is None or b is None:
            out.append(f"{label}: no ATE to compare (" + ("tuned" if a is None else "`--tune off`") + " row)")
            continue
        d, r = difference(on, off), ratio(on, off)
        ends = "" if r is None else " [unbounded]" if math.isnan(r[1]) else f" [{r[1]:.2f}, {r[2]:.2f}]"
        out.append(f"{label}: tuned ({_tuned(on)}) {a:.2f} m against {b:.2f} m with `--tune off`, a ratio of "
                   f"{a / b:.2f}{ends}" + (f"; difference {_diff(d)}" if d else "") + ".")
    return out


def frontier_block(table: list[dict[str, Cell]], source: str, *, ref: str | None, stale: bool,
                   untuned: list[dict[str, Cell]] | None = None) -> str:
    """The generated block: the table by eps (then the rows run with `--tune off`, if any), the
    frontier's sentences and the comparisons with `ref` (on `table` only), and tuned against untuned."""
    by_eps = sorted(table, key=lambda r: -1.0 if r.get("eps_target") is None else float(r["eps_target"]))
    rows = by_eps + list(untuned or [])
    lines = [f"From the kept folders under `{source}` (how each was made: its NOTES.md). Bank ATE: the mean over "
             "the bank's models (over the seeds where there are several), with Student's t 95 % interval of that "
             "mean; `tuned`: the setting public-data tuning chose, after its search (a failed trial diverged; "
             "the wall time of the whole search). The step audit's bound is on the per-step eps, "
             "against the per-step claim.", "",
             markdown_table(HEAD, [frontier_cells(r) for r in rows]).rstrip("\n"), "",
             "At each eps, among the claims no audit refutes (error bars: the sd over seeds, else over the bank's "
             "models):", ""]
    lines += [f"- {s}" for s in frontier_sentences(table)] or ["- no row has an eps."]
    if ref is not None:
        lines += ["", f"`{ref}` against each defense at the same claimed eps (difference of bank ATE, Welch 95 % "
                  f"interval; negative: `{ref}` navigates better):", ""]
        lines += [f"- {s}" for s in comparisons(table, ref)] or [f"- no row of `{ref}` has an eps."]
    if untuned:
        lines += ["", "The jobs run both tuned and with `--tune off` (the table's last rows):", ""]
        lines += [f"- {s}" for s in against_untuned(table, untuned)] or ["- no job was run both ways."]
    if stale:
        lines += ["", STALE_NOTE]
    return "\n".join(lines) + "\n"
