"""PNG plots of a run (README, "Every run writes one folder"), drawn from numbers the attacks already computed.

`write_plots(rows, arrays, out_dir)`: ROC curves per defense (log-log), ATE and the headline MIA AUC
versus eps (window-level defenses solid, recording- or subject-level ones dashed; the defenses side
by side at each eps, one colour each in both plots; an x at the top where a training diverged), claimed versus
audited eps, a sample held-out trajectory (truth versus prediction), a reconstructed window against
its truth, a recovered trajectory segment with its gaps.
`arrays[(defense, eps)]` holds the curves and examples of one row; `rows` are the results rows.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import seaborn as sns  # noqa: E402
from matplotlib.ticker import LogFormatter  # noqa: E402

from core.io import atomic_write  # noqa: E402
from core.results import Row  # noqa: E402
from core.schema import (  # noqa: E402
    ARRAY_GIA,
    ARRAY_ROC,
    ARRAY_TRA,
    ARRAY_TRAJECTORY,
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
from reports.table import row_label  # noqa: E402

log = logging.getLogger(__name__)
CHANNELS = ("gyro x", "gyro y", "gyro z", "acc x", "acc y", "acc z")


def _save(fig: plt.Figure, path: Path) -> None:
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, bbox_inches="tight", format="png"))
    plt.close(fig)


def _label(key: tuple[str, Any]) -> str:
    return row_label(*key)


def roc_plot(label: str, roc: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for ax, level in zip(axes, ("window", "recording"), strict=True):
        for (attack, lv), (fpr, tpr) in sorted(roc.items()):
            if lv == level:
                ax.plot(np.maximum(fpr, 1e-5), np.maximum(tpr, 1e-5), label=attack)
        ax.plot([1e-5, 1], [1e-5, 1], "k:", lw=0.8)
        ax.set(xscale="log", yscale="log", xlim=(1e-4, 1), ylim=(1e-4, 1.05), xlabel="FPR", ylabel="TPR",
               title=f"{label}: {level} level")
        ax.legend(fontsize=8)
    _save(fig, path)


def save_roc(roc: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    """The pooled ROC arrays behind the plot: keys '<attack>.<level>.fpr' and '.tpr'."""
    arrays = {f"{a}.{lv}.{k}": v for (a, lv), (fpr, tpr) in roc.items() for k, v in (("fpr", fpr), ("tpr", tpr))}

    def write(p: Path) -> None:
        with open(p, "wb") as fh:
            np.savez(fh, **arrays)
    atomic_write(path, write)


def window_plot(label: str, example: dict[str, np.ndarray], path: Path) -> None:
    fig, axes = plt.subplots(6, 1, figsize=(8, 9), sharex=True)
    for c, ax in enumerate(axes):
        ax.plot(example["x"][c], label="truth", lw=1)
        ax.plot(example["x_hat"][c], label="reconstruction", lw=1)
        ax.set_ylabel(CHANNELS[c], fontsize=8)
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"{label}: gradient inversion, best attack")
    _save(fig, path)


def segment_plot(label: str, example: dict[str, Any], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 6))
    truth = np.asarray(example["truth"])
    ax.plot(truth[:, 0], truth[:, 1], "k-", label="truth")
    for prior, pos in example["recovered"].items():
        ax.plot(np.asarray(pos)[:, 0], np.asarray(pos)[:, 1], label=f"recovered ({prior})")
    hidden = ~np.asarray(example["observed"], dtype=bool)
    if hidden.any() and len(hidden) == len(truth):
        ax.scatter(truth[hidden, 0], truth[hidden, 1], s=4, c="grey", alpha=0.4, label="gap (hidden IMU)")
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title=f"{label}: trajectory recovery")
    ax.legend(fontsize=8)
    _save(fig, path)


def trajectory_plot(label: str, example: dict[str, Any], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 6))
    truth = np.asarray(example["truth"])
    ax.plot(truth[:, 0], truth[:, 1], "k-", label="ground truth")
    for name, style in (("model", "-"), ("naive", ":")):
        if name in example:
            pos = np.asarray(example[name])
            ax.plot(pos[:, 0], pos[:, 1], style, label="prediction" if name == "model" else "naive baseline")
    ax.scatter(truth[:1, 0], truth[:1, 1], c="k", s=20, zorder=3)
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)",
           title=f"{label}: held-out recording {example.get('recording', '')}")
    ax.legend(fontsize=8)
    _save(fig, path)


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
    _save(fig, path)


def _mark_diverged(ax: plt.Axes, rows: list[Row], source: tuple[str, str]) -> list[float]:
    """An x at the top of the plot where a (defense, eps) has no value for `source` because its
    training diverged; returns those eps (the ticks must show them)."""
    measured = _per_seed(rows, source)
    lost = sorted({(r.defense, float(r.eps_target)) for r in rows if (r.component, r.metric) == DIVERGED
                   and r.eps_target is not None and (r.defense, r.eps_target) not in measured})
    for i, (d, e) in enumerate(lost):
        ax.plot([e], [0.96], marker="x", color="k", ms=8, ls="none", transform=ax.get_xaxis_transform(),
                label="training diverged" if i == 0 else None)
        ax.annotate(d, (e, 0.96), xycoords=ax.get_xaxis_transform(), xytext=(4, -3), textcoords="offset points",
                    fontsize=7)
    return [e for _, e in lost]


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
    _save(fig, path)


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
                    ax.annotate(f"{_label(key)} ({name})", (cl[key], v), fontsize=7)
        hi = max([1.0] + list(claimed.values()) + list(audited.values()) + list(run_claim.values()))
        ax.plot([0, hi], [0, hi], "k:", lw=0.8, label="lower bound = claim")
        ax.set(xlabel="claimed eps", ylabel="audited lower bound", title="claimed versus audited eps")
        ax.legend(fontsize=8)
        _save(fig, out_dir / "audit_eps.png")


def write_plots(rows: list[Row], arrays: dict[tuple[str, Any], dict[str, Any]], out_dir: str | Path) -> list[Path]:
    """Every plot the run's numbers allow; returns the files written."""
    out_dir = Path(out_dir)
    sns.set_theme(style="whitegrid", context="paper")
    before = set(out_dir.glob("*.png"))
    for key, arr in arrays.items():
        stem = key[0] if key[1] is None else f"{key[0]}-eps{key[1]:g}"
        if ARRAY_ROC in arr:
            roc_plot(_label(key), arr[ARRAY_ROC], out_dir / f"roc-{stem}.png")
            save_roc(arr[ARRAY_ROC], out_dir / f"roc-{stem}.npz")
        if ARRAY_GIA in arr:
            window_plot(_label(key), arr[ARRAY_GIA], out_dir / f"gia-{stem}.png")
        if arr.get(ARRAY_TRAJECTORY):
            trajectory_plot(_label(key), arr[ARRAY_TRAJECTORY], out_dir / f"trajectory-{stem}.png")
        if arr.get(ARRAY_TRA):
            segment_plot(_label(key), arr[ARRAY_TRA], out_dir / f"tra-{stem}.png")
    eps_plots(rows, out_dir)
    return sorted(set(out_dir.glob("*.png")) - before)
