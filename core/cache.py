"""Atomic, content-addressed cache for checkpoints and arrays.

A cache key is the SHA-256 of a JSON description of everything that determines the object (config
sections, seeds, data digest), so a changed setting never reuses a stale model, and an interrupted
run resumes from what was already finished. Checkpoints load with `torch.load(weights_only=True)`.

The code is part of every entry's identity too: the file name is the key together with a digest of
the source files that compute that kind of entry (`CODE_OF_KIND`), so a harness that was edited or
upgraded recomputes instead of returning numbers its old code computed. A trained model depends on
the training code only, so editing an attack keeps the banks; editing the training loop, a defense
or `core` retrains them. Plug-in files are in the keys already (`defenses.DefenseSpec.key`).

The layout of the keys is versioned: `CACHE_FORMAT` leads every file name (`v<format>-<digest>`) and
is hashed into the digest. A change to what a key contains raises it, so the entries of an older
layout are simply misses; no key builder keeps a branch to reproduce an older key.
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.io import atomic_write

log = logging.getLogger(__name__)

SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the folder holding this repository's packages
COMPUTING = ("core", "targets", "defenses", "attacks", "pipeline")  # reports/ and the CLI compute nothing cached
CODE_OF_KIND = {"model": ("core", "targets", "defenses")}  # every other kind: COMPUTING
# the layout of cache keys; 2: device kind, plug-in digests and every TrainingPlan field always in the key
CACHE_FORMAT = 2


def content_key(payload: Any) -> str:
    """Stable digest of a JSON-serialisable description."""
    text = json.dumps(payload, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def code_digest(root: Path, packages: Sequence[str]) -> str:
    """Digest of every `.py` file under `root/<package>` for the given packages: paths and bytes."""
    h = hashlib.sha256()
    for package in sorted(packages):
        for f in sorted((root / package).rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:20]


class Cache:
    """Files under `root/<kind>/v<CACHE_FORMAT>-<digest>.<ext>`, the digest being that of the format,
    the key and the code that computes that kind (`code_root`'s packages, this repository's by
    default); a `None` root disables caching (always a miss)."""

    def __init__(self, root: str | Path | None, *, code_root: Path = SOURCE_ROOT) -> None:
        self.root = Path(root).expanduser().absolute() if root is not None else None  # the same for every worker
        self.code_root = code_root
        self._code: dict[str, str] = {}  # kind -> code digest, read once per cache object

    def __getstate__(self) -> dict[str, Any]:
        # a copy sent to a worker digests the code that worker runs, not the sender's
        return {"root": self.root, "code_root": self.code_root, "_code": {}}

    def _path(self, kind: str, key: str, ext: str) -> Path | None:
        if self.root is None:
            return None
        if kind not in self._code:
            self._code[kind] = code_digest(self.code_root, CODE_OF_KIND.get(kind, COMPUTING))
        return self.root / kind / f"v{CACHE_FORMAT}-{content_key([CACHE_FORMAT, key, self._code[kind]])}.{ext}"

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
