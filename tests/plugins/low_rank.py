"""A low-rank plug-in that subclasses nothing but Defense: the mean batch gradient truncated to its
top-k singular subspace per tensor (the projection of GANI, Tariq et al., arXiv 2510.19352, eqs. 1-3,
without its clipping and noise), no noise and no claim. It declares `subspace_rank()`, so the
gradient inversion gives it the low-rank headline attack, whatever its name (tests/test_plugins.py)."""
from __future__ import annotations

import dataclasses

import torch

from core.config import Config, require
from core.schema import NO_GUARANTEE
from defenses.base import Defense, Guarantee, matrix_shape


@dataclasses.dataclass(frozen=True, kw_only=True)
class TruncateConfig(Config):
    rank: int = 2

    def validate(self) -> None:
        require(self.rank >= 1, self, "rank", self.rank, "must be >= 1")


class Truncate(Defense):
    name = "truncate"
    config_cls = TruncateConfig
    takes_eps = False

    def release(self, grads, *, generator):
        out = {}
        for name, g in grads.items():
            u, s, vh = torch.linalg.svd(g.reshape(matrix_shape(g.shape)), full_matrices=False)  # shape -> (o, r)
            k = self.config.rank
            out[name] = ((u[:, :k] * s[:k]) @ vh[:k]).reshape(g.shape)  # (o, r) -> shape
        return out

    def guarantee(self) -> Guarantee:
        return Guarantee(kind=NO_GUARANTEE, epsilon=None, delta=None, privacy_unit="none", accountant=None,
                         sampler=self.sampler)

    def subspace_rank(self) -> int | None:
        return int(self.config.rank)


DEFENSES = {"truncate": Truncate}
