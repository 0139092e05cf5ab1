"""`dpsgd`: DP-SGD, Abadi et al. 2016 ("Deep Learning with Differential Privacy", CCS), Algorithm 1.

Per step, with per-sample gradients g_i of the per-example loss (all parameter tensors jointly):
    g_i <- g_i / max(1, ||g_i||_2 / C)                      (clip the whole per-sample gradient)
    released = (sum_i g_i + N(0, sigma^2 C^2 I)) / B_exp      (B_exp = plan.batch_size = q N)
Batches are drawn by Poisson sampling with rate q = plan.sample_rate (so the realised B varies and
may be 0); sigma is calibrated at construction so that `steps` Poisson-subsampled Gaussian steps
reach the requested (eps, delta) under the configured Opacus accountant (defenses/accounting.py).

Departures / choices:
- Normalisation by the *expected* batch size, as Opacus does under Poisson sampling: dividing by
  the realised B would make the scale data-dependent and un-noised.
- The clipping factor is C / (||g_i|| + 1e-6) capped at 1 (Opacus's form), so a clipped example
  has norm strictly below C even for huge gradients.
- `sampler="shuffle"` (fixed-size shuffled batches) is offered for comparison only: the accountant
  assumes Poisson subsampling, which shuffling does not satisfy, so the guarantee then becomes
  "claimed (unproven)" with a note saying so -- it is never reported as proven.
- Noise is one draw of all coordinates from the passed generator, split over the tensors in dict order.
"""
from __future__ import annotations

import dataclasses

from core.config import Config, require
from defenses.accounting import require_accounting
from defenses.gaussian import SAMPLERS, ClippedGaussianDefense
from defenses.tunable import CLIP_NORM, LEARNING_RATE


@dataclasses.dataclass(frozen=True, kw_only=True)
class DpSgdConfig(Config):
    """max_grad_norm: clipping norm C of the whole per-sample gradient.
    accountant: "rdp" or "prv" (Opacus). noise_multiplier: if set, used as sigma and eps is computed
    from it instead of calibrating sigma to plan.eps. sampler: "poisson" (proven) or "shuffle".
    """

    max_grad_norm: float = 1.0
    accountant: str = "rdp"
    noise_multiplier: float | None = None
    sampler: str = "poisson"

    def validate(self) -> None:
        require(self.max_grad_norm > 0, self, "max_grad_norm", self.max_grad_norm, "must be > 0")
        require_accounting(self)
        require(self.sampler in SAMPLERS, self, "sampler", self.sampler, f"one of {SAMPLERS}")


class DpSgd(ClippedGaussianDefense):
    """Release and closed form: `defenses.gaussian.ClippedGaussianDefense` on per-example rows."""

    name = "dpsgd"
    config_cls = DpSgdConfig
    tunables = (LEARNING_RATE, CLIP_NORM)
