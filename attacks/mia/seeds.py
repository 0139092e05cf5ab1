"""The headline membership attack pooled over a row's seeds (docs/methods.md section 2.7).

Each seed's `recording_scores` (attacks/mia/run.py) become one part of `attacks.seeds.pool_parts`:
one attack's recording scores, grouped by recording, each scored by a (seed, target) model.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from attacks.seeds import part, pool_parts


def pool_seeds(runs: Sequence[Mapping[str, Any]], *, rng: np.random.Generator, n_boot: int = 1000,
               alpha: float = 0.05) -> dict[str, float | str]:
    """`pool_parts` of every seed's recording scores of one attack: the first seed's headline, so that
    scores of one scale are pooled even where another seed's own choice differed (the choice reads
    no scored label: docs/methods.md section 2.6). runs: one `recording_scores` dict per seed.
    ValueError when a seed has no scores of that attack."""
    attack = str(runs[0]["headline"])
    missing = [i for i, r in enumerate(runs) if attack not in r["scores"]]
    if missing:
        raise ValueError(f"seeds {missing} kept no scores of {attack!r}")
    parts = [part(r["scores"][attack], r["member"], r["recording"], r["target"], i) for i, r in enumerate(runs)]
    out: dict[str, float | str] = dict(pool_parts(parts, rng=rng, n_boot=n_boot, alpha=alpha))
    out["attack"] = attack
    return out
