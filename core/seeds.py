"""Per-purpose seed derivation: `derive(seed, "shadow", 3)` gives an independent, stable seed.

Library code never seeds global RNGs; it builds generators from derived seeds instead.
"""
from __future__ import annotations

import hashlib

import numpy as np
import torch


def derive(seed: int, *purpose: object) -> int:
    """A 63-bit seed determined by `seed` and the purpose path, stable across runs and platforms."""
    text = "/".join([str(int(seed))] + [str(p) for p in purpose])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def np_rng(seed: int, *purpose: object) -> np.random.Generator:
    """A numpy Generator for one purpose."""
    return np.random.default_rng(derive(seed, *purpose))


def torch_gen(seed: int, *purpose: object, device: str | torch.device = "cpu") -> torch.Generator:
    """A torch Generator for one purpose, on `device` (a GPU's draws are reproducible per device kind)."""
    g = torch.Generator(device=torch.device(device))
    g.manual_seed(derive(seed, *purpose))
    return g
