"""Zoo bug: noise scaled to the *mean's* sensitivity (sigma C / B) but added to the clipped *sum*,
then divided by B, so the release carries B times too little noise for the DP-SGD claim it inherits.
The twin adds sigma C to the sum, as DP-SGD does (Abadi et al. 2016, Algorithm 1)."""
from __future__ import annotations

from defenses.dpsgd import DpSgd
from defenses.gaussian import add_noise, clip_factors, per_sample_batch, per_sample_norms, weighted_sum


class NoiseOnSum(DpSgd):
    name = "zoo-noise-on-sum"
    bug = True

    def release(self, grads, *, generator):
        clip, b_exp = self.config.max_grad_norm, self.plan.batch_size
        factors = clip_factors(per_sample_norms(grads, per_sample_batch(grads, self.name)), clip)
        std = self.sigma * clip / b_exp if self.bug else self.sigma * clip  # the bug: the mean's scale on the sum
        noised = add_noise(weighted_sum(grads, factors), std, generator)
        return {name: s / b_exp for name, s in noised.items()}


class NoiseOnSumTwin(NoiseOnSum):
    name = "zoo-noise-on-sum-twin"
    bug = False


DEFENSES = {NoiseOnSum.name: NoiseOnSum, NoiseOnSumTwin.name: NoiseOnSumTwin}
