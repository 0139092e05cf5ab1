"""Atomic, content-addressed cache for checkpoints and arrays.

A cache key is the SHA-256 of a JSON description of everything that determines the object (config
sections, seeds, data digest), so a changed setting never reuses a stale model, and an interrupted
run resumes from what was already finished. Checkpoints load with `torch.load(weights_only=True)`.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.io import atomic_write

log = logging.getLogger(__name__)


def content_key(payload: Any) -> str:
    """Stable digest of a JSON-serialisable description."""
    text = json.dumps(payload, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class Cache:
    """Files under `root/<kind>/<key>.<ext>`; a `None` root disables caching (always a miss)."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = Path(root).expanduser().absolute() if root is not None else None  # the same for every worker

    def _path(self, kind: str, key: str, ext: str) -> Path | None:
        return None if self.root is None else self.root / kind / f"{key}.{ext}"

    def load_state(self, kind: str, key: str) -> dict[str, torch.Tensor] | None:
        path = self._path(kind, key, "pt")
        if path is None or not path.exists():
            return None
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a corrupt entry is a miss, not a crash
            log.warning("ignoring unreadable cache entry %s: %s", path, exc)
            return None

    def save_state(self, kind: str, key: str, state: dict[str, Any]) -> None:
        path = self._path(kind, key, "pt")
        if path is not None:
            atomic_write(path, lambda p: torch.save(state, p))

    def load_arrays(self, kind: str, key: str) -> dict[str, np.ndarray] | None:
        path = self._path(kind, key, "npz")
        if path is None or not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except Exception as exc:
            log.warning("ignoring unreadable cache entry %s: %s", path, exc)
            return None

    def save_arrays(self, kind: str, key: str, arrays: dict[str, np.ndarray]) -> None:
        path = self._path(kind, key, "npz")
        if path is not None:
            # np.savez appends .npz to names without it, so write through an open file handle.
            def write(p: Path) -> None:
                with open(p, "wb") as fh:
                    np.savez(fh, **arrays)

            atomic_write(path, write)
