"""PNG plots of a run (docs/usage.md section 2), drawn from numbers the attacks already computed.

`write_plots(rows, arrays, out_dir)`: ROC curves per defense (log-log), a sample held-out trajectory
(truth versus prediction), the headline attack's score histograms, a reconstructed window against its
truth, a recovered trajectory segment with its gaps, and the eps-grid plots of reports/eps_plots.py.
`arrays[(defense, eps)]` holds the curves and examples of one row; `rows` are the results rows.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import seaborn as sns

from core.io import atomic_write
from core.results import Row
from core.schema import ARRAY_GIA, ARRAY_MIA_SCORES, ARRAY_ROC, ARRAY_TRA, ARRAY_TRAJECTORY
from reports.eps_plots import eps_plots, frontier_plot
from reports.figures import key_label, plt, save
from reports.table import build_table, file_stem

CHANNELS = ("gyro x", "gyro y", "gyro z", "acc x", "acc y", "acc z")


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
    save(fig, path)


def save_roc(roc: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    """The pooled ROC arrays behind the plot: keys '<attack>.<level>.fpr' and '.tpr'."""
    arrays = {f"{a}.{lv}.{k}": v for (a, lv), (fpr, tpr) in roc.items() for k, v in (("fpr", fpr), ("tpr", tpr))}

    def write(p: Path) -> None:
        with open(p, "wb") as fh:
            np.savez(fh, **arrays)
    atomic_write(path, write)


def score_plot(label: str, s: dict[str, Any], path: Path) -> None:
    """Histograms of the headline attack's recording scores, members against non-members (pooled over
    the targets, as the headline AUC is)."""
    head = np.asarray(s["scores"][s["headline"]], dtype=float)
    member = np.asarray(s["member"], dtype=bool)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    finite = head[np.isfinite(head)]
    bins = np.histogram_bin_edges(finite, bins=30) if finite.size else 10
    for flag, name in ((False, "non-members"), (True, "members")):
        ax.hist(head[(member == flag) & np.isfinite(head)], bins=bins, alpha=0.55, density=True,
                label=f"{name} (n = {int((member == flag).sum())})")
    ax.set(xlabel=f"{s['headline']} score (higher: more member-like)", ylabel="density",
           title=f"{label}: recording scores")
    ax.legend(fontsize=8)
    save(fig, path)


def window_plot(label: str, example: dict[str, np.ndarray], path: Path) -> None:
    fig, axes = plt.subplots(6, 1, figsize=(8, 9), sharex=True)
    for c, ax in enumerate(axes):
        ax.plot(example["x"][c], label="truth", lw=1)
        ax.plot(example["x_hat"][c], label="reconstruction", lw=1)
        ax.set_ylabel(CHANNELS[c], fontsize=8)
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"{label}: gradient inversion, best attack")
    save(fig, path)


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
    save(fig, path)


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
    save(fig, path)


def write_plots(rows: list[Row], arrays: dict[tuple[str, Any], dict[str, Any]], out_dir: str | Path) -> list[Path]:
    """Every plot the run's numbers allow; returns the files written."""
    out_dir = Path(out_dir)
    sns.set_theme(style="whitegrid", context="paper")
    before = set(out_dir.glob("*.png"))
    for key, arr in arrays.items():
        stem = file_stem(*key)
        if ARRAY_ROC in arr:
            roc_plot(key_label(key), arr[ARRAY_ROC], out_dir / f"roc-{stem}.png")
            save_roc(arr[ARRAY_ROC], out_dir / f"roc-{stem}.npz")
        if ARRAY_MIA_SCORES in arr:
            score_plot(key_label(key), arr[ARRAY_MIA_SCORES], out_dir / f"scores-{stem}.png")
        if ARRAY_GIA in arr:
            window_plot(key_label(key), arr[ARRAY_GIA], out_dir / f"gia-{stem}.png")
        if arr.get(ARRAY_TRAJECTORY):
            trajectory_plot(key_label(key), arr[ARRAY_TRAJECTORY], out_dir / f"trajectory-{stem}.png")
        if arr.get(ARRAY_TRA):
            segment_plot(key_label(key), arr[ARRAY_TRA], out_dir / f"tra-{stem}.png")
    eps_plots(rows, out_dir)
    frontier_plot(build_table(rows), out_dir / "frontier.png")
    return sorted(set(out_dir.glob("*.png")) - before)
