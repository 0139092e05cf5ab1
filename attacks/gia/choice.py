"""Which gradient-inversion attacks run against a defense, chosen from what the defense declares
about its release, never from its name (docs/methods.md section 3.7).

A release is `low_rank` when the defense declares a rank-k subspace (`Defense.subspace_rank()`; the
truncated-SVD family of GANI, Tariq et al., arXiv 2510.19352, eqs. 1-7) and `default` otherwise. The
headline attack and the further attacks are configured per kind (`gia.headline`, `gia.extra`), so a
user's low-rank plug-in gets the adaptive attack like the built-in low-rank defenses do.
"""
from __future__ import annotations

import dataclasses

from attacks.gia.registry import GIA_ATTACKS
from core.config import Config, require
from defenses import Defense

LOW_RANK, DEFAULT = "low_rank", "default"
RELEASE_KINDS = (LOW_RANK, DEFAULT)  # what a defense's declared capabilities make of its release


def release_kind(defense: Defense) -> str:
    """`low_rank` when the defense declares that its release lies in a rank-k subspace
    (`subspace_rank()` not None), else `default`: what the attack choice reads, never a name."""
    return LOW_RANK if defense.subspace_rank() is not None else DEFAULT


def known_attacks(cfg: Config, field: str, names: tuple[str, ...]) -> None:
    for a in names:
        require(a in GIA_ATTACKS, cfg, field, a, f"unknown GIA attack; choose from {sorted(GIA_ATTACKS)}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class HeadlineConfig(Config):
    """The headline attack per kind of release (`release_kind`)."""

    RENAMED = {"*": DEFAULT}  # the catch-all of the name-keyed form

    low_rank: str = "adaptive"
    default: str = "invertgrad"

    def validate(self) -> None:
        for kind in RELEASE_KINDS:
            known_attacks(self, kind, (getattr(self, kind),))


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExtraConfig(Config):
    """Further attacks per kind of release, run on the n_detail windows like `attacks`."""

    low_rank: tuple[str, ...] = ("adaptive",)
    default: tuple[str, ...] = ()

    def validate(self) -> None:
        for kind in RELEASE_KINDS:
            known_attacks(self, kind, getattr(self, kind))
