"""Zoo bug: the noised sum divided by the *realised* batch size instead of the expected one (the
pattern of Opacus issues 571 and 819). Under Poisson sampling the realised size is data: the scale of
the release then reveals whether an example was sampled, beyond what the noise covers. The twin
divides by the expected size, as DP-SGD does."""
from __future__ import annotations

from defenses.dpsgd import DpSgd
from defenses.gaussian import add_noise, clip_factors, per_sample_batch, per_sample_norms, weighted_sum


class RealisedBatch(DpSgd):
    name = "zoo-realised-batch"
    bug = True

    def release(self, grads, *, generator):
        clip = self.config.max_grad_norm
        batch = per_sample_batch(grads, self.name)
        noised = add_noise(weighted_sum(grads, clip_factors(per_sample_norms(grads, batch), clip)),
                           self.sigma * clip, generator)
        divisor = max(batch, 1) if self.bug else self.plan.batch_size  # the bug: the realised size
        return {name: s / divisor for name, s in noised.items()}


class RealisedBatchTwin(RealisedBatch):
    name = "zoo-realised-batch-twin"
    bug = False


DEFENSES = {RealisedBatch.name: RealisedBatch, RealisedBatchTwin.name: RealisedBatchTwin}
