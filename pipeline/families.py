"""The attack-family registry: name -> (entry point, the family's section of the run config).

Every family is a package under attacks/ whose `run_family(bank, cfg)` returns an `attacks.bank.
FamilyResult`; the pipeline looks families up here and never branches on their names
(docs/architecture.md section 4 shows how to add one). A family that can measure something without
a trained bank (the step audit) declares it as `untrained`; a job whose training diverged runs those.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from attacks import audit, gia, mia, tra
from attacks.bank import Bank, FamilyResult, Recipe
from targets.data.windows import WindowSet
from targets.train import TrainedModel

# (target, recipe, windows, target's training windows, family config) -> result
Untrained = Callable[[TrainedModel, Recipe, WindowSet, np.ndarray, Any], FamilyResult]


@dataclasses.dataclass(frozen=True)
class Family:
    run: Callable[[Bank, Any], FamilyResult]
    section: str  # the AuditConfig field holding this family's config
    # what the family can still measure on the untrained target when the bank's training diverged
    untrained: Untrained | None = None


FAMILIES: dict[str, Family] = {
    "mia": Family(mia.run_family, "mia"),
    "gia": Family(gia.run_family, "gia"),
    "tra": Family(tra.run_family, "tra"),
    "audit": Family(audit.run_family, "audit", untrained=audit.step_family),
}
