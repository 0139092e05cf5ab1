"""`none`: the non-private baseline -- the released gradient is the plain mean batch gradient.

No paper: this is ordinary minibatch SGD (the paper's "No Privacy" row, ConvXformer Section V-C,
which trains with SGD and momentum), and nothing departs from it. It makes no privacy claim, so its
audits have no claim to test and report `n/a`.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from core.config import Config
from core.schema import NO_GUARANTEE
from defenses.base import Defense, Grads, Guarantee
from defenses.tunable import LEARNING_RATE


@dataclasses.dataclass(frozen=True, kw_only=True)
class NoneConfig(Config):
    """No settings."""


class NoDefense(Defense):
    name = "none"
    config_cls = NoneConfig
    tunables = (LEARNING_RATE,)
    per_sample = False
    sampler = "shuffle"
    takes_eps = False

    def release(self, grads: Grads, *, generator: torch.Generator) -> Grads:
        return {k: g.clone() for k, g in grads.items()}

    def release_samples(self, grads: Grads, param: str, index: int, n: int, *,
                        generator: torch.Generator) -> np.ndarray:
        """Deterministic: the mean gradient's coordinate, n times."""
        return np.full(n, float(grads[param].reshape(-1)[index]))  # shape -> (d_p,)

    def guarantee(self) -> Guarantee:
        return Guarantee(
            kind=NO_GUARANTEE, epsilon=None, delta=None, privacy_unit="none", accountant=None,
            sampler=self.sampler,
        )
