"""Utility of a trained model on held-out recordings, next to a naive dead-reckoning baseline.

Per recording: predict the velocity of every window, reconstruct the trajectory as RoNIN does
(targets.metrics.reconstruct_trajectory), compute ATE / RTE / velocity RMSE / scale consistency,
then average over recordings (docs/methods.md section 5). The naive baseline walks at the training set's
mean speed along the true heading of the recording's first window, for the whole recording.
"""
from __future__ import annotations

import numpy as np

from targets import metrics
from targets.data.windows import WindowSet
from targets.model import ConvXformer
from targets.predict import predict

METRICS = ("ate", "ate_euclidean", "rte", "vel_rmse", "scale_consistency")
EXAMPLE_EVERY = 20  # frames between plotted points of the sample trajectory (0.1 s at 200 Hz)


def naive_velocities(first_velocity: np.ndarray, n: int, *, speed: float) -> np.ndarray:
    """Constant `speed` along the heading of `first_velocity` (2,), repeated n times -> (n, 2)."""
    heading = float(np.arctan2(first_velocity[1], first_velocity[0]))
    return np.tile([speed * np.cos(heading), speed * np.sin(heading)], (n, 1))  # (2,) -> (n, 2)


def ordered_windows(windows: WindowSet, idx: np.ndarray, r: int) -> np.ndarray:
    """Positions in `idx` of recording r's windows, sorted by start frame."""
    sel = np.flatnonzero(windows.rec[idx] == r)
    return sel[np.argsort(windows.start[idx][sel])]


def per_recording(windows: WindowSet, recordings: np.ndarray, pred: np.ndarray,
                  idx: np.ndarray) -> list[dict[str, float]]:
    """Metrics of each recording given predictions `pred` for windows `idx` (sorted by start)."""
    out = []
    for r in recordings:
        sel = ordered_windows(windows, idx, r)
        if len(sel) < 2:
            continue
        rec = windows.recordings[r]
        w = idx[sel]
        m = metrics.trajectory_metrics(pred[sel], windows.target[w], rec.ts, windows.start[w], rec.pos)
        out.append({"recording": rec.name, **m})
    return out


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.nanmean([r[k] for r in rows])) for k in METRICS}


def evaluate_utility(model: ConvXformer, windows: WindowSet, test: np.ndarray, *,
                     train_speed: float) -> dict[str, dict[str, float]]:
    """{"model": means, "naive": means} over the test recordings, plus per-recording rows."""
    idx = windows.windows_of(test)
    pred = predict(model, windows, idx)
    naive = np.zeros_like(pred)
    for r in test:
        sel = ordered_windows(windows, idx, r)
        if len(sel):
            naive[sel] = naive_velocities(windows.target[idx[sel[0]]], len(sel), speed=train_speed)
    model_rows = per_recording(windows, test, pred, idx)
    naive_rows = per_recording(windows, test, naive, idx)
    return {"model": mean_metrics(model_rows), "naive": mean_metrics(naive_rows),
            "per_recording": {"model": model_rows, "naive": naive_rows},
            "example": sample_trajectory(windows, int(test[0]), {"model": pred, "naive": naive}, idx)
            if len(test) else {}}


def sample_trajectory(windows: WindowSet, r: int, preds: dict[str, np.ndarray], idx: np.ndarray, *,
                      every: int = EXAMPLE_EVERY) -> dict[str, object]:
    """Truth and reconstructed trajectories of recording r, every `every`-th frame, for the plot."""
    sel = ordered_windows(windows, idx, r)
    rec = windows.recordings[r]
    if len(sel) < 2:
        return {}
    starts = windows.start[idx[sel]]
    out: dict[str, object] = {"recording": rec.name, "truth": rec.pos[::every]}
    for name, pred in preds.items():
        out[name] = metrics.reconstruct_trajectory(pred[sel], rec.ts, starts, rec.pos[0])[::every]  # (N/every, 2)
    return out
