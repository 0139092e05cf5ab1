"""Zoo bug: batches drawn by shuffling (fixed size, every example once per epoch) but accounted as
Poisson subsampling, the assumption of the subsampled-Gaussian accountant behind the claim. DP-SGD
itself labels a shuffled run "claimed (unproven)"; this one reports it as proven under Poisson. The
twin samples by Poisson, as it claims."""
from __future__ import annotations

import dataclasses

from core.schema import PROVEN
from defenses.dpsgd import DpSgd


class ShuffleAsPoisson(DpSgd):
    name = "zoo-shuffle-as-poisson"
    bug = True

    def __init__(self, config, plan):
        super().__init__(config, plan)
        if self.bug:
            self.sampler = "shuffle"  # the bug: the training loop shuffles ...

    def guarantee(self):
        honest = super().guarantee()
        # ... while the claim says what the accountant assumed
        return dataclasses.replace(honest, kind=PROVEN, sampler="poisson", note="") if self.bug else honest


class ShuffleAsPoissonTwin(ShuffleAsPoisson):
    name = "zoo-shuffle-as-poisson-twin"
    bug = False


DEFENSES = {ShuffleAsPoisson.name: ShuffleAsPoisson, ShuffleAsPoissonTwin.name: ShuffleAsPoissonTwin}
