"""A DP-SGD plug-in whose training diverges on purpose: from its second release on it releases NaN,
so the second update makes every weight NaN and the loss is NaN at epoch 1, step 3. Its first
release from any loaded state is DP-SGD's, so the step audit (which replays one release from the
loaded state) still measures DP-SGD (tests/test_diverged.py)."""
import torch

from defenses.dpsgd import DpSgd


class DivergingDpSgd(DpSgd):
    name = "diverging-dpsgd"

    def __init__(self, config, plan):
        super().__init__(config, plan)
        self.releases = 0

    def release(self, grads, *, generator):
        out = super().release(grads, generator=generator)
        self.releases += 1
        if self.releases > 1:
            return {name: torch.full_like(g, float("nan")) for name, g in out.items()}
        return out

    def state_dict(self):
        return {**super().state_dict(), "releases": self.releases}

    def load_state_dict(self, state):
        state = dict(state)
        self.releases = int(state.pop("releases", 0))
        super().load_state_dict(state)


DEFENSES = {"diverging-dpsgd": DivergingDpSgd}
