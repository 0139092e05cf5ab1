"""The headline membership attack pooled over a row's seeds (docs/methods.md section 2.7).

Each seed's `recording_scores` (attacks/mia/run.py) become one part of `attacks.seeds.pool_parts`:
its headline attack's recording scores, grouped by recording, each scored by a (seed, target) model.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from attacks.seeds import part, pool_parts


def pool_seeds(runs: Sequence[Mapping[str, Any]], *, rng: np.random.Generator, n_boot: int = 1000,
               alpha: float = 0.05) -> dict[str, float | str]:
    """`pool_parts` of every seed's headline recording scores, with the attack's name ("a/b" when the
    seeds chose different headlines). runs: one `recording_scores` dict per seed."""
    parts = [part(r["scores"][r["headline"]], r["member"], r["recording"], r["target"], i)
             for i, r in enumerate(runs)]
    out: dict[str, float | str] = dict(pool_parts(parts, rng=rng, n_boot=n_boot, alpha=alpha))
    out["attack"] = "/".join(sorted({str(r["headline"]) for r in runs}))
    return out
