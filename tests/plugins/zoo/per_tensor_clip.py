"""Zoo bug: each parameter tensor clipped to C on its own, while the claim (inherited from DP-SGD)
assumes the whole per-example gradient is clipped to C. With P tensors one example can move the
sum by sqrt(P) C, so the noise sigma C covers only 1/sqrt(P) of the sensitivity. The twin clips the
whole gradient (DP-SGD)."""
from __future__ import annotations

import torch

from defenses.dpsgd import DpSgd
from defenses.gaussian import add_noise, clip_factors, flat_per_sample, per_sample_batch, per_sample_norms, weighted_sum


class PerTensorClip(DpSgd):
    name = "zoo-per-tensor-clip"
    bug = True

    def release(self, grads, *, generator):
        clip = self.config.max_grad_norm
        batch = per_sample_batch(grads, self.name)
        if self.bug:  # the bug: every tensor gets the whole budget C
            sums = {}
            for name, g in grads.items():
                factors = clip_factors(torch.linalg.vector_norm(flat_per_sample(g, batch), dim=1), clip)  # (B,)
                sums.update(weighted_sum({name: g}, factors))
        else:
            sums = weighted_sum(grads, clip_factors(per_sample_norms(grads, batch), clip))
        noised = add_noise(sums, self.sigma * clip, generator)
        return {name: s / self.plan.batch_size for name, s in noised.items()}


class PerTensorClipTwin(PerTensorClip):
    name = "zoo-per-tensor-clip-twin"
    bug = False


DEFENSES = {PerTensorClip.name: PerTensorClip, PerTensorClipTwin.name: PerTensorClipTwin}
