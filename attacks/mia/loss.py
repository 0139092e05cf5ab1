"""`loss`: the LOSS / global-threshold attack (Yeom, Giacomelli, Fredrikson, Jha, CSF 2018).

Yeom et al. predict "member" when the loss is below a threshold (their Algorithm/Adversary 2 uses
the expected training loss as the threshold). Here the score is s(x) = -loss_target(x); the
threshold is chosen later, on shadow models, by the evaluation (attacks/mia/evaluate.py) instead of
from the training loss, and the ROC sweeps every threshold. Uses no reference model.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from attacks.mia.base import MiaAttack, MiaConfig, Query, Signals


@dataclasses.dataclass(frozen=True, kw_only=True)
class LossConfig(MiaConfig):
    """No settings."""


class Loss(MiaAttack):
    name = "loss"
    config_cls = LossConfig
    min_references = 0

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        return -query.loss
