"""Zoo bug: noise from a generator reseeded at every step, so every step adds the same noise vector
(a common slip when a seed is set inside the step function). Averaged over steps, or differenced
between neighbouring runs, the noise cancels. The twin draws from the generator it is handed."""
from __future__ import annotations

import torch

from defenses.dpsgd import DpSgd
from defenses.gaussian import add_noise, clip_factors, per_sample_batch, per_sample_norms, weighted_sum

SEED = 1234


class ReseededNoise(DpSgd):
    name = "zoo-reseeded-noise"
    bug = True

    def release(self, grads, *, generator):
        clip = self.config.max_grad_norm
        factors = clip_factors(per_sample_norms(grads, per_sample_batch(grads, self.name)), clip)
        if self.bug:  # the bug: the same seed at every step
            generator = torch.Generator(device=generator.device).manual_seed(SEED)
        noised = add_noise(weighted_sum(grads, factors), self.sigma * clip, generator)
        return {name: s / self.plan.batch_size for name, s in noised.items()}


class ReseededNoiseTwin(ReseededNoise):
    name = "zoo-reseeded-noise-twin"
    bug = False


DEFENSES = {ReseededNoise.name: ReseededNoise, ReseededNoiseTwin.name: ReseededNoiseTwin}
