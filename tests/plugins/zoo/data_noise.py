"""Zoo bug: noise tied to the data. The noise is drawn from a generator seeded by a hash of the
batch's clipped sum, so the same batch always gets the same noise and the release is a deterministic
function of the data: no noise at all, as far as privacy goes. The twin draws from the generator
it is handed, as DP-SGD does."""
from __future__ import annotations

import hashlib

import torch

from defenses.dpsgd import DpSgd
from defenses.gaussian import add_noise, clip_factors, per_sample_batch, per_sample_norms, weighted_sum


class DataNoise(DpSgd):
    name = "zoo-data-noise"
    bug = True

    def release(self, grads, *, generator):
        clip = self.config.max_grad_norm
        factors = clip_factors(per_sample_norms(grads, per_sample_batch(grads, self.name)), clip)
        sums = weighted_sum(grads, factors)
        if self.bug:  # the bug: a generator seeded from the data
            digest = hashlib.sha256(b"".join(s.detach().cpu().numpy().tobytes() for s in sums.values())).digest()
            generator = torch.Generator(device=generator.device).manual_seed(int.from_bytes(digest[:7], "big"))
        noised = add_noise(sums, self.sigma * clip, generator)
        return {name: s / self.plan.batch_size for name, s in noised.items()}


class DataNoiseTwin(DataNoise):
    name = "zoo-data-noise-twin"
    bug = False


DEFENSES = {DataNoise.name: DataNoise, DataNoiseTwin.name: DataNoiseTwin}
