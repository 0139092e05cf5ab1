"""Inference on windows: a model's velocities, its loss, and query access, all in eval mode
without gradients; what training's validation and every attack read from a model."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from core.device import model_device
from targets.augment import horizontal_transform, yaw_rotation
from targets.data.windows import WindowSet
from targets.grads import per_example_loss
from targets.model import ConvXformer


def predict(model: ConvXformer, windows: WindowSet, idx: np.ndarray, *, batch: int = 1024) -> np.ndarray:
    """Model velocities (len(idx), 2) in eval mode."""
    return rotated_predict(model, windows, idx, 0.0, batch=batch)[0]


def rotated_predict(model: ConvXformer, windows: WindowSet, idx: np.ndarray, yaw: float, *,
                    batch: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """(velocities, targets), each (len(idx), 2), for windows rotated by `yaw` about the vertical:
    gyro and accel xy and the velocity target rotated alike (the training augmentation's yaw)."""
    model.eval()
    out, tgt = [], []
    rot = yaw_rotation(yaw)
    device = model_device(model)
    with torch.no_grad():
        for lo in range(0, len(idx), batch):
            x, y = windows.batch(idx[lo:lo + batch])
            if yaw != 0.0:
                x, y = horizontal_transform(x, y, rot.expand(len(x), 2, 2))  # (2, 2) -> (B, 2, 2)
            out.append(model(x.to(device)).cpu().numpy())
            tgt.append(y.numpy())
    if not out:
        return np.zeros((0, 2), dtype=np.float32), np.zeros((0, 2), dtype=np.float32)
    return np.concatenate(out, axis=0), np.concatenate(tgt, axis=0)


def predictor(model: ConvXformer) -> Callable[[np.ndarray], np.ndarray]:
    """Query access to a model: IMU windows (B, 6, 200) -> velocities (B, 2), eval mode."""
    def predict_windows(x: np.ndarray) -> np.ndarray:
        model.eval()
        with torch.no_grad():
            x_t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(model_device(model))
            return model(x_t).cpu().numpy()
    return predict_windows


def mean_loss(model: ConvXformer, windows: WindowSet, idx: np.ndarray, *, batch: int = 1024) -> float:
    pred = torch.from_numpy(predict(model, windows, idx, batch=batch))
    return float(per_example_loss(pred, torch.from_numpy(windows.target[idx])).mean())
