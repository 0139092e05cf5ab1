"""Nested plot arrays (dicts, tuples and lists of numpy arrays, numbers and strings) on disk.

A run keeps the arrays its plots need (ROC curves, reconstructed windows, trajectories) in
`arrays.pt`, so `--report-only` can redraw every plot without training. numpy arrays are stored as
torch tensors so that the file loads with `torch.load(weights_only=True)`: no pickled code runs.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.io import atomic_write


def pack(obj: Any) -> Any:
    """numpy arrays -> tensors and numpy scalars -> Python numbers, recursively."""
    if isinstance(obj, np.ndarray):
        flat = np.ascontiguousarray(obj)
        return torch.from_numpy(flat if flat.flags.writeable else flat.copy())  # Ray hands out read-only arrays
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: pack(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(pack(v) for v in obj)
    return obj


def unpack(obj: Any) -> Any:
    """The inverse of `pack`: tensors -> numpy arrays, recursively."""
    if isinstance(obj, torch.Tensor):
        return obj.numpy()
    if isinstance(obj, dict):
        return {k: unpack(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(unpack(v) for v in obj)
    return obj


def save_arrays(path: str | Path, obj: Any) -> None:
    atomic_write(path, lambda p: torch.save(pack(obj), p))


def load_arrays(path: str | Path) -> Any:
    return unpack(torch.load(path, map_location="cpu", weights_only=True))
