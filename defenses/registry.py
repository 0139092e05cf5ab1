"""The built-in defenses, by registry key: an explicit, read-only registry (docs/defenses.md).

A key's file is the key with "-" written "_" (`gani-dp` in gani_dp.py). `BUILTIN` keeps the names
that `--defense all` means, in the order of the table's rows. Plug-ins from files never enter this
registry: they live in the run's `defenses.catalog.Catalog`.
"""
from __future__ import annotations

import types
from collections.abc import Mapping

from defenses.adaclip import AdaClip
from defenses.base import Defense
from defenses.directional import Directional
from defenses.dpsgd import DpSgd
from defenses.dpsgd_user import DpSgdUser
from defenses.gani import Gani
from defenses.gani_dp import GaniDp
from defenses.none import NoDefense

DEFENSES: Mapping[str, type[Defense]] = types.MappingProxyType(
    {cls.name: cls for cls in (NoDefense, DpSgd, AdaClip, Gani, Directional, DpSgdUser, GaniDp)})
BUILTIN: tuple[str, ...] = tuple(DEFENSES)
