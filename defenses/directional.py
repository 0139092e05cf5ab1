"""`directional`: the ConvXformer paper's "Directional Noise Only" ablation row (Tariq et al., arXiv
2510.19352, Table "Empirical Privacy Attack Success Rates"; docs/defenses.md section 3.6).

The GANI mechanism of Algorithm 1 / eqs. 1, 5 and 7 (defenses/lowrank.py) with its two adaptive
parts removed: the singular values are clipped at a fixed threshold C instead of the EMA lambda_t
(eq. 3 with lambda_t := C), the noise is xi ~ N(0, (sigma C)^2) in R^{k x k}, and the weights are
uniform, w_i = 1/k, instead of eq. 6:
    released = U_k (min(S_k, C) + xi (.) (1/k)) V_k^T      per parameter tensor of the batch gradient
Same `claimed (unproven)` guarantee as gani: sigma calibrated to the requested eps by the
subsampled-Gaussian accountant, which no proof connects to this mechanism.

Departures: the paper gives no value of C or details of this row; C defaults to 1.0 (the bound
||grad||_2 <= 1 its privacy analysis assumes). With k_eff = min(k, m, n) < k the weights are 1/k_eff.
The ambiguity switches (noise_shape, xi_scale, svd) are those of lowrank.py.
"""
from __future__ import annotations

import dataclasses

import torch

from core.config import require
from defenses.base import Grads
from defenses.lowrank import RANK, LowRankConfig, LowRankDefense, uniform_weights
from defenses.tunable import LEARNING_RATE


@dataclasses.dataclass(frozen=True, kw_only=True)
class DirectionalConfig(LowRankConfig):
    """clip: the fixed threshold C on the singular values (also the scale of the noise)."""

    clip: float = 1.0

    def validate(self) -> None:
        super().validate()
        require(self.clip > 0, self, "clip", self.clip, "must be > 0")


class Directional(LowRankDefense):
    name = "directional"
    config_cls = DirectionalConfig
    tunables = (LEARNING_RATE, RANK)

    def thresholds(self, grads: Grads) -> list[float]:
        return [self.config.clip] * len(grads)

    def clip_norm(self) -> float | None:
        """The fixed singular-value threshold C (of the batch gradient, not of an example)."""
        return float(self.config.clip)

    def weights(self, s_raw: torch.Tensor, s_clipped: torch.Tensor) -> torch.Tensor:
        return uniform_weights(s_raw)
