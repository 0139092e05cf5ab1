"""`dpsgd-user`: DP-SGD with a recording (or a subject) as the privacy unit.

User-level DP-SGD in the form of H. B. McMahan, D. Ramage, K. Talwar, L. Zhang, "Learning
Differentially Private Recurrent Language Models", ICLR 2018 (Algorithm 1, DP-FedSGD: Poisson
sampling of users, one clipped update per user, Gaussian noise on the sum), with the per-user
update of "Deep Learning with Differential Privacy" (Abadi et al., CCS 2016) computed from a few of
the user's windows. Per step, with U units in training and expected units per step L = q U:

    units ~ Poisson(q)                                      each unit in with probability q
    a_u  = mean of g_i over <= m windows of unit u drawn in this step (m = windows_per_unit)
    a_u <- a_u * min(1, C / ||a_u||)                        one clipped vector per unit
    released = (sum_u a_u + N(0, sigma^2 C^2 I)) / L        L = plan.batch_size (expected units)

Adding or removing a whole unit changes the clipped sum by at most C, so sigma from the same
Opacus accountant at rate q over the same steps is an (eps, delta) guarantee for units rather than
windows (docs/defenses.md section 3.7).

The training loop does the unit part (targets/train.py): it samples units, draws the windows and
averages each unit's per-sample gradients, so `release` receives one row per sampled unit and is
DP-SGD's release on those rows. A plan counted in windows (`plan.unit == "window"`, what the GIA
and unit tests build) makes every window its own unit, and the guarantee then says "window".

Departures / choices:
- The loop takes as many optimizer steps as the window-level defenses (epochs x ceil(N / B)), so
  every defense gets the same number of updates; with L x m = B the same number of windows per step.
- A unit with fewer than m windows contributes the mean of all of them.
- Poisson sampling only: the accountant's assumption, so the claim is proven.
"""
from __future__ import annotations

import dataclasses

from core.config import Config, require
from defenses.accounting import require_accounting
from defenses.base import UnitSampling
from defenses.gaussian import ClippedGaussianDefense
from defenses.tunable import CLIP_NORM, LEARNING_RATE

UNIT_KINDS = ("recording", "subject")


@dataclasses.dataclass(frozen=True, kw_only=True)
class DpSgdUserConfig(Config):
    """privacy_unit: "recording" or "subject". units_per_step: expected sampled units per step (L,
    capped at the number of units). windows_per_unit: m, windows per sampled unit and step.
    max_grad_norm: C on each unit's mean gradient. accountant / noise_multiplier: as in `dpsgd`."""

    privacy_unit: str = "recording"
    units_per_step: int = 16
    windows_per_unit: int = 4
    max_grad_norm: float = 1.0
    accountant: str = "rdp"
    noise_multiplier: float | None = None

    def validate(self) -> None:
        require(self.privacy_unit in UNIT_KINDS, self, "privacy_unit", self.privacy_unit, f"one of {UNIT_KINDS}")
        require(self.units_per_step >= 1, self, "units_per_step", self.units_per_step, "must be >= 1")
        require(self.windows_per_unit >= 1, self, "windows_per_unit", self.windows_per_unit, "must be >= 1")
        require(self.max_grad_norm > 0, self, "max_grad_norm", self.max_grad_norm, "must be > 0")
        require_accounting(self)


class DpSgdUser(ClippedGaussianDefense):
    """Release and closed form: `defenses.gaussian.ClippedGaussianDefense` on the unit rows
    {name: (U_b, *shape)} the training loop forms (a window's row under a window plan)."""

    name = "dpsgd-user"
    config_cls = DpSgdUserConfig
    tunables = (LEARNING_RATE, CLIP_NORM)

    @staticmethod
    def sampler_of(cfg: Config) -> str:
        return "poisson"

    def unit_sampling(self) -> UnitSampling | None:
        cfg: DpSgdUserConfig = self.config
        return UnitSampling(unit=cfg.privacy_unit, units_per_step=cfg.units_per_step,
                            windows_per_unit=cfg.windows_per_unit)
