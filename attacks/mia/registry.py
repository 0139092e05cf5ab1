"""The membership-inference attack registry (docs/methods.md section 2): name -> attack class.

Code looks MIA attacks up here and never branches on their names.
"""
from __future__ import annotations

from attacks.mia.base import MiaAttack
from attacks.mia.lira import Lira
from attacks.mia.lira_rec import LiraRec
from attacks.mia.loss import Loss
from attacks.mia.rmia import Rmia
from attacks.mia.shadow import Shadow

MIA_ATTACKS: dict[str, type[MiaAttack]] = {cls.name: cls for cls in (Loss, Shadow, Lira, LiraRec, Rmia)}

__all__ = ["MIA_ATTACKS"]
