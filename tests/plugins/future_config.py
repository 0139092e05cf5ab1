"""A full-rank plug-in written with `from __future__ import annotations` and its own dataclass config:
the loader must register the module before running it (dataclasses look the module up while it
executes). DP-SGD with a renamed knob; no `subspace_rank()`, so the gradient inversion gives it the
default headline attack (tests/test_plugins.py)."""
from __future__ import annotations

import dataclasses

from core.config import Config, require
from defenses.dpsgd import DpSgd


@dataclasses.dataclass(frozen=True, kw_only=True)
class FutureConfig(Config):
    max_grad_norm: float = 1.0
    accountant: str = "rdp"
    noise_multiplier: float | None = None
    sampler: str = "poisson"

    def validate(self) -> None:
        require(self.max_grad_norm > 0, self, "max_grad_norm", self.max_grad_norm, "must be > 0")


class FutureDpSgd(DpSgd):
    name = "future-dpsgd"
    config_cls = FutureConfig


DEFENSES = {"future-dpsgd": FutureDpSgd}
