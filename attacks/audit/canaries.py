"""Canary shapes and statistics beyond one coordinate, for releases the step audit replays
(docs/audits.md section 3; attacks/audit/step.py plays the game).

A Dirac canary in one tensor, read at its coordinate, is the worst case of a mechanism that clips
the whole per-example gradient and adds isotropic noise, and for such a mechanism every canary
shape gives the same game. A release that breaks those assumptions can leak where one coordinate
does not look (Nasr, Hayes, Steinke et al. 2023 search canaries for this reason):
- **spread**: one Dirac in *every* tensor (each at its coordinate of least gradient energy), each
  of the full canary norm, read as the release's projection onto the canary's unit direction.
  Whole-example clipping scales this canary back to norm C, so the projection's shift over the noise
  is the Dirac game's; a release that clips each tensor to C on its own passes sqrt(P) times more.
- **norm**: the Dirac canary, read as the release's squared norm over every coordinate. Isotropic
  noise of known scale gives it a spread of about sqrt(2 d) noise variances, while a release whose
  *scale* depends on the input (dividing by the realised batch size: B against B + 1) moves it by
  about 2 / B of its size, which d in the tens of thousands resolves.
Only a replayed release is searched: a closed form (`Defense.release_samples` overridden) is
checked against its release by tests/test_step_audit.py and is the whole-clipping Gaussian, whose
one-coordinate game is exact. Departure from a full canary search: two fixed shapes, chosen between
on the pilot draws with the statistic, not optimised.
"""
from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch
from scipy import stats

from defenses.base import Defense, Grads

SHAPES = ("dirac", "spread")


@dataclasses.dataclass(frozen=True)
class Game:
    """One canary game: the coordinates its canary occupies and the two worlds (D, D')."""

    shape: str
    coords: tuple[tuple[str, int], ...]  # (parameter, flat index) of each Dirac of the canary
    worlds: tuple[Grads, Grads]


def least_energy_index(g: torch.Tensor) -> int:
    """The flat coordinate of least gradient energy over the batch: (B, *shape) -> index into shape."""
    energy = g.reshape(g.shape[0], -1).double().square().sum(0)  # (B, *shape) -> (B, d_p) -> (d_p,)
    return int(energy.argmin())


def spread_coords(base: Grads) -> tuple[tuple[str, int], ...]:
    """One coordinate per tensor, each of least energy in the batch."""
    return tuple((name, least_energy_index(g)) for name, g in base.items())


def spread_canary(defense: Defense, coords: tuple[tuple[str, int], ...], norm: float, like: Grads) -> Grads:
    """The sum of the defense's own Dirac canaries (`Defense.canary_gradient`), one per coordinate,
    each of `norm`: {name: (1, *shape)}."""
    parts = [defense.canary_gradient(p, i, norm, like) for p, i in coords]
    return {k: sum(part[k] for part in parts) for k in like}


def replay_reads(defense: Defense, grads: Grads, coords: tuple[tuple[str, int], ...], n: int, *,
                 generator: torch.Generator) -> dict[str, np.ndarray]:
    """n replays of `release` on `grads`, each from the current state (left as found): per replay
    "coord" (the first coordinate), "proj" (the projection onto the canary's unit direction, the sum
    of the coordinates over sqrt(len)) and "norm" (the squared norm of the whole release)."""
    snapshot = copy.deepcopy(defense.state_dict())
    out = {k: np.empty(n) for k in ("coord", "proj", "norm")}
    try:
        for t in range(n):
            if snapshot:
                defense.load_state_dict(copy.deepcopy(snapshot))
            rel = defense.release(grads, generator=generator)
            vals = [float(rel[p].reshape(-1)[i]) for p, i in coords]  # shape -> (d_p,) per tensor
            out["coord"][t] = vals[0]
            out["proj"][t] = sum(vals) / math.sqrt(len(vals))
            out["norm"][t] = float(sum(r.double().square().sum() for r in rel.values()))
    finally:
        if snapshot:
            defense.load_state_dict(snapshot)
    return out


# which reads of a game's replays are candidate statistics
READS = {"dirac": ("coord", "norm"), "spread": ("proj",)}


def form_check_p(closed: list[np.ndarray], replayed: list[np.ndarray]) -> float:
    """Whether a closed form's draws follow the law of the replayed release, per world: the two-sample
    Kolmogorov-Smirnov p-value, Bonferroni over the worlds (a deterministic release: 1 when the values
    agree to float precision, else 0)."""
    ps = []
    for a, b in zip(closed, replayed, strict=True):
        scale = max(float(np.abs(b).max()), 1e-12)
        if b.std() <= 1e-9 * scale and a.std() <= 1e-9 * scale:  # no randomness in either
            ps.append(1.0 if np.allclose(a, b, rtol=1e-5, atol=1e-9 * scale) else 0.0)
        else:
            ps.append(float(stats.ks_2samp(a, b).pvalue))
    return min(1.0, len(ps) * min(ps))
