"""The plots of a grid over eps: ATE and the headline MIA AUC versus eps, claimed versus audited eps,
and the privacy-utility frontier (`frontier_plot`; its reading rules are reports/frontier.py's).

Window-level defenses are drawn solid, recording- or subject-level ones dashed; the defenses sit side
by side at each eps, one colour each in both plots; an x at the top marks a (defense, eps) whose
training diverged. Drawn from the results rows only (docs/usage.md section 2).
"""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.ticker import LogFormatter

from core.results import Row
from core.schema import (
    ATE,
    ATE_NAIVE,
    ATE_SD,
    DIVERGED,
    MIA_AUC,
    MIA_AUC_HI,
    MIA_AUC_LO,
    ONERUN_BOUND,
    ONERUN_CLAIM,
    PRIVACY_UNIT,
    STEP_BOUND,
    STEP_CLAIM,
)
from reports.figures import key_label, plt, save
from reports.frontier import Cell, bar, num


def _values(rows: list[Row], source: tuple[str, str]) -> dict[tuple[str, Any], float]:
    return {k: float(np.mean(v)) for k, v in _per_seed(rows, source).items()}


def _per_seed(rows: list[Row], source: tuple[str, str]) -> dict[tuple[str, Any], list[float]]:
    """(defense, eps) -> the value of every seed, in seed order."""
    component, metric = source
    out: dict[tuple[str, Any], list[tuple[int, float]]] = defaultdict(list)
    for r in rows:
        if r.component == component and r.metric == metric and isinstance(r.value, int | float):
            out[(r.defense, r.eps_target)].append((r.seed, float(r.value)))
    return {k: [v for _, v in sorted(vals)] for k, vals in out.items()}


def _units(rows: list[Row]) -> dict[str, str]:
    """defense -> its privacy unit ("window", "recording", ...), as its guarantee states it."""
    component, metric = PRIVACY_UNIT
    return {r.defense: str(r.value) for r in rows if r.component == component and r.metric == metric}


def _colours(rows: list[Row]) -> dict[str, str]:
    """defense -> its colour, the same in every eps plot (sorted names over the rows with an eps)."""
    names = sorted({r.defense for r in rows if r.eps_target is not None})
    return {d: f"C{i}" for i, d in enumerate(names)}


def _dodge(i: int, n: int, *, width: float = 0.035) -> float:
    """The x factor of series i of n at one eps: side by side on the log axis, centred on the eps,
    so that the error bars of defenses at the same eps do not hide each other."""
    return float(np.exp(width * (i - (n - 1) / 2)))


def _legend(ax: plt.Axes) -> None:
    """The legend right of the axes: inside, it covered the points and bars (savefig's tight box keeps it)."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _style(unit: str) -> dict[str, Any]:
    """Window-level defenses solid with circles; unit-level ones dashed with squares."""
    return {"ls": "-", "marker": "o"} if unit in ("window", "none") else {"ls": "--", "marker": "s"}


def _curves(values: dict[tuple[str, Any], list[float]]) -> dict[str, list[tuple[float, list[float]]]]:
    out: dict[str, list[tuple[float, list[float]]]] = defaultdict(list)
    for (d, e), v in values.items():
        if e is not None:
            out[d].append((float(e), v))
    return {d: sorted(pts) for d, pts in out.items()}


def ate_series(rows: list[Row]) -> tuple[dict[str, dict[str, Any]], str]:
    """Per defense with an eps: its unit, eps values, mean ATE over seeds and the error bar (sd over
    seeds; the bank models' sd when a point has one seed); and what the bars are."""
    ate, bank_sd, units = _per_seed(rows, ATE), _per_seed(rows, ATE_SD), _units(rows)
    seeds = max((len(v) for v in ate.values()), default=1)
    out = {}
    for d, pts in sorted(_curves(ate).items()):
        out[d] = {"unit": units.get(d, "window"), "eps": [e for e, _ in pts],
                  "mean": [float(np.mean(v)) for _, v in pts],
                  "bar": [float(np.std(v, ddof=1)) if len(v) > 1 else float(np.mean(bank_sd.get((d, e), [np.nan])))
                          for e, v in pts]}
    return out, (f"sd over {seeds} seeds" if seeds > 1 else "sd over the bank's models (one seed)")


def ate_eps_plot(rows: list[Row], path: Path) -> None:
    series, bars_are = ate_series(rows)
    colours = _colours(rows)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (d, c) in enumerate(series.items()):
        xs = [e * _dodge(i, len(series)) for e in c["eps"]]
        ax.errorbar(xs, c["mean"], yerr=c["bar"], capsize=3, label=f"{d} ({c['unit']})", color=colours[d],
                    **_style(c["unit"]))
    for (d, e), v in _per_seed(rows, ATE).items():
        if e is None:
            ax.axhline(float(np.mean(v)), color="k", ls=":", label=f"{d} (no privacy)")
    naive = [x for v in _per_seed(rows, ATE_NAIVE).values() for x in v]
    if naive:  # a model above this line navigates worse than walking on at constant speed
        ax.axhline(float(np.mean(naive)), color="grey", ls="-.", label="constant-speed baseline")
    ax.set(xscale="log", yscale="log", xlabel="target eps", ylabel="ATE (m)",
           title=f"utility versus privacy (bars: {bars_are})")
    lost = _mark_diverged(ax, rows, ATE)
    _eps_ticks(ax, series_eps=[e for c in series.values() for e in c["eps"]] + lost)
    for set_formatter in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
        set_formatter(LogFormatter())  # metres as plain numbers (14, 20), not 1.4 x 10^1
    _legend(ax)
    save(fig, path)


def _mark_diverged(ax: plt.Axes, rows: list[Row], source: tuple[str, str]) -> list[float]:
    """An x at the top of the plot where a (defense, eps) has no value for `source` because its
    training diverged; returns those eps (the ticks must show them)."""
    measured = _per_seed(rows, source)
    lost = sorted({(r.defense, float(r.eps_target)) for r in rows if (r.component, r.metric) == DIVERGED
                   and r.eps_target is not None and (r.defense, r.eps_target) not in measured})
    for i, (d, e) in enumerate(lost):
        _x_at_top(ax, e, d, label="training diverged" if i == 0 else None)
    return [e for _, e in lost]


def _x_at_top(ax: plt.Axes, x: float, name: str, *, label: str | None, row: int = 0) -> None:
    """An x near the top of `ax` at `x`, named: a value that cannot be drawn because training diverged.
    Marks of a later `row` sit lower, so that two marks at nearly the same x keep their names apart."""
    y = 0.96 - 0.06 * row  # in axes fraction
    ax.plot([x], [y], marker="x", color="k", ms=8, ls="none", transform=ax.get_xaxis_transform(), label=label)
    ax.annotate(name, (x, y), xycoords=ax.get_xaxis_transform(), xytext=(5, -3), textcoords="offset points",
                fontsize=7)


def _eps_ticks(ax: plt.Axes, *, series_eps: list[float]) -> None:
    """The grid's eps values as plain tick labels on the log axis (0.5, 1, 2, ... not 2 x 10^0)."""
    ticks = sorted(set(series_eps))
    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
    ax.xaxis.minorticks_off()


def mia_eps_plot(rows: list[Row], path: Path) -> None:
    """The headline MIA AUC per (defense, eps) with its 95% interval, one point per seed (seeds side
    by side); 0.5 is chance."""
    auc, lo, hi = _per_seed(rows, MIA_AUC), _per_seed(rows, MIA_AUC_LO), _per_seed(rows, MIA_AUC_HI)
    units, colours, curves = _units(rows), _colours(rows), sorted(_curves(auc).items())
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (d, pts) in enumerate(curves):
        unit = units.get(d, "window")
        n = max(len(v) for _, v in pts)
        for s in range(n):  # defenses side by side, and each defense's seeds side by side within its slot
            shift = _dodge(i, len(curves)) * _dodge(s, n, width=0.01)
            xs, ys, err = [], [], [[], []]
            for e, v in pts:
                if s < len(v):
                    xs.append(e * shift)
                    ys.append(v[s])
                    err[0].append(max(v[s] - lo.get((d, e), [np.nan] * n)[s], 0.0))
                    err[1].append(max(hi.get((d, e), [np.nan] * n)[s] - v[s], 0.0))
            ax.errorbar(xs, ys, yerr=err, capsize=3, label=f"{d} ({unit})" if s == 0 else None,
                        color=colours[d], **_style(unit))
    for (d, e), v in auc.items():
        if e is None:
            ax.axhline(float(np.mean(v)), color="k", ls=":", label=f"{d} (no privacy)")
    ax.axhline(0.5, color="grey", lw=0.8, label="chance")
    ax.set(xscale="log", xlabel="target eps", ylabel="headline MIA AUC",
           title="membership inference versus privacy (95% intervals)")
    lost = _mark_diverged(ax, rows, MIA_AUC)
    _eps_ticks(ax, series_eps=[e for _, pts in curves for e, _ in pts] + lost)
    _legend(ax)
    save(fig, path)


def eps_plots(rows: list[Row], out_dir: Path) -> None:
    if any(len(v) > 1 for v in _curves(_per_seed(rows, ATE)).values()):
        ate_eps_plot(rows, out_dir / "ate_vs_eps.png")
    if any(len(v) > 1 for v in _curves(_per_seed(rows, MIA_AUC)).values()):
        mia_eps_plot(rows, out_dir / "mia_auc_vs_eps.png")
    claimed = _values(rows, STEP_CLAIM)
    audited = _values(rows, STEP_BOUND)
    onerun = _values(rows, ONERUN_BOUND)
    run_claim = _values(rows, ONERUN_CLAIM)
    if audited or onerun:
        fig, ax = plt.subplots(figsize=(6, 5))
        for name, lb, cl, marker in (("step", audited, claimed, "o"), ("one run", onerun, run_claim, "s")):
            for key, v in lb.items():
                if key in cl:
                    ax.scatter(cl[key], v, marker=marker, s=40)
                    ax.annotate(f"{key_label(key)} ({name})", (cl[key], v), fontsize=7)
        hi = max([1.0] + list(claimed.values()) + list(audited.values()) + list(run_claim.values()))
        ax.plot([0, hi], [0, hi], "k:", lw=0.8, label="lower bound = claim")
        ax.set(xlabel="claimed eps", ylabel="audited lower bound", title="claimed versus audited eps")
        ax.legend(fontsize=8)
        save(fig, out_dir / "audit_eps.png")


def frontier_series(table: list[dict[str, Cell]]) -> dict[str, list[dict[str, Any]]]:
    """defense -> its rows with an eps and an ATE, in eps order."""
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in table:
        if row.get("eps_target") is not None and num(row.get("ate")) is not None:
            out[str(row["defense"])].append(row)
    return {d: sorted(rows, key=lambda r: float(r["eps_target"])) for d, rows in sorted(out.items())}


def frontier_plot(table: list[dict[str, Cell]], path: Path) -> bool:
    """frontier.png: ATE against the claimed eps (left, log axis) and against the step audit's lower
    bound (right; hollow marks the per-step claim, a triangle a bound at its ceiling, the dotted line
    the ceiling; an x at the top, a row whose training diverged). False (nothing written) when no row
    with an eps has an ATE or diverged."""
    series = frontier_series(table)
    lost = [r for r in table if r.get("eps_target") is not None and r.get("diverged") and num(r.get("ate")) is None]
    if not series and not lost:
        return False
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for i, (d, rows) in enumerate(series.items()):
        colour = f"C{i}"
        claimed = [num(r.get("eps_claimed")) or float(r["eps_target"]) for r in rows]
        ate = [float(r["ate"]) for r in rows]
        bars = [bar(r) or 0.0 for r in rows]
        left.errorbar(claimed, ate, yerr=bars, capsize=3, marker="o", color=colour, label=d)
        for r, y, b in zip(rows, ate, bars, strict=True):
            lb, top, claim = (num(r.get(c)) for c in ("eps_lb_step", "eps_lb_step_max", "eps_step_claimed"))
            if lb is None:
                continue
            at_ceiling = top is not None and lb >= top - 1e-9
            right.errorbar([lb], [y], yerr=[b], capsize=3, marker=">" if at_ceiling else "o", color=colour,
                           ls="none", label=d if r is rows[0] else None)
            if claim is not None:
                right.plot([claim, lb], [y, y], color=colour, lw=0.8)
                right.plot([claim], [y], marker="o", mfc="none", color=colour, ls="none")
    named = {left: False, right: False}  # the legend (on one panel) names the mark once
    for i, r in enumerate(lost):  # no ATE to draw: an x at the top, at its claim and at its audited eps
        audited = num(r.get("eps_lb_step"))
        # audited eps of several rows can nearly coincide: on the right one line each, with its claim
        for ax, x, name, at in ((left, num(r.get("eps_claimed")) or float(r["eps_target"]), str(r["defense"]), 0),
                                (right, audited, f"{r['defense']} (claimed {float(r['eps_target']):g})", i)):
            if x is not None:
                _x_at_top(ax, x, name, label=None if named[ax] else "training diverged (no ATE)", row=at)
                named[ax] = True
    ceilings = sorted({c for c in (num(r.get("eps_lb_step_max")) for r in table) if c is not None})
    for j, c in enumerate(ceilings):
        right.axvline(c, color="grey", ls=":", lw=0.8, label="the step audit's ceiling" if j == 0 else None)
    for ax in (left, right):
        for row in table:
            if row.get("eps_target") is None and num(row.get("ate")) is not None:
                ax.axhline(float(row["ate"]), color="k", ls=":", label=f"{row['defense']} (no privacy)")
        naive = [num(r.get("ate_naive")) for r in table if num(r.get("ate_naive")) is not None]
        if naive:
            ax.axhline(sum(naive) / len(naive), color="grey", ls="-.", label="constant-speed baseline")
    left.set(xscale="log", xlabel="claimed eps (whole run)", ylabel="ATE, bank mean (m)",
             title="utility at the claimed eps")
    _eps_ticks(left, series_eps=[float(r["eps_target"]) for rows in [*series.values(), lost] for r in rows])
    if any(num(r.get(c)) for r in table for c in ("ate", "ate_naive")):  # a log axis needs an ATE to scale
        left.set_yscale("log")
        for set_formatter in (left.yaxis.set_major_formatter, left.yaxis.set_minor_formatter):
            set_formatter(LogFormatter())
    right.set(xlabel="audited per-step eps: step audit's lower bound (hollow: the per-step claim)",
              title="utility at the audited eps")
    handles, _ = right.get_legend_handles_labels()
    (right if handles else left).legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    save(fig, path)
    return True
