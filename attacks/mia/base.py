"""The membership-inference interface: cached per-example signals in, one score per example out.

Signals hold, for M models and N examples (windows), the loss `loss[m, n]`, optionally the residual
`resid[m, n, :] = prediction - target`, the losses of A yaw-rotated queries `aug_loss[m, n, a]`, the
recording of each example `groups[n]`, the losses on a held-out population `pop_loss[m, z]` (windows
in no model's training set) and, with A queries, at the same rotations `pop_aug_loss[m, z, a]`, and
the training mask `keep[m, n]`. An attack scores the examples for
one target model t from the target's own signals (a `Query`) and the *other* M - 1 models as its
reference models (trained under the same defense, docs/methods.md section 1.1).

The base class enforces the threat model structurally, before any attack sees the data:
1. `score` hands a subclass the target's `Query` (no keep row) and a `Signals` of the references,
   so `keep[t]` is never reachable from an attack.
2. The references are balanced (`balance`): per example, equally many IN and OUT references stay
   valid, the extra ones of the larger side are dropped at random, and dropped entries carry NaN
   signals and keep = False. Why: with a balanced keep matrix (every recording in half of the
   models) and leave-one-out targets, a member of the target has M/2 - 1 IN references and M/2 OUT
   ones, a non-member the reverse, so the references' keep matrix alone reveals membership (the
   spurious recording-level LiRA AUC of 0.29 measured on `default` dpsgd before balancing was this
   leak). After balancing, the keep matrix an attack sees has the same distribution for members and
   non-members; `tests/test_mia.py` checks that an attack reading only it scores AUC 0.5. Random
   (not lowest-index) dropping matters: the identity of the dropped model would otherwise leak.
   Draws are per (model, recording) when `groups` is given, so a recording's windows keep the same
   references. They come from the run's seed, M and the target (`balance_rng`), the same stream for
   every attack, so attacks are compared on the same references, and a run with another seed draws
   other ones.
3. An attack with randomness of its own draws it from `rng`, a generator derived from the run's seed,
   the attack's name, M and the target.
Higher score = more likely member.
"""
from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import numpy as np

from core.config import Config
from core.errors import ConfigError
from core.seeds import np_rng

OPTIONAL = ("resid", "aug_loss", "groups", "pop_loss", "pop_aug_loss")  # signals an attack may require


@dataclasses.dataclass(frozen=True, kw_only=True)
class MiaConfig(Config):
    """Base of every MIA attack's config."""


def _finite_where(x: np.ndarray, valid: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(x[valid])):
        raise ValueError(f"{name} must be finite (NaN is allowed only at entries marked invalid)")


@dataclasses.dataclass(frozen=True, eq=False)
class Signals:
    """Per-model, per-example attack signals.

    loss: (M, N) float, >= 0. keep: (M, N) bool, example n in model m's training set.
    resid: optional (M, N, D) residuals. aug_loss: optional (M, N, A) losses of A yaw-rotated queries
    (query 0 is the unrotated window). groups: optional (N,) recording of each example.
    pop_loss: optional (M, Z) losses on Z population windows that are in no model's training set.
    pop_aug_loss: optional (M, Z, A) their yaw-query losses (query 0 unrotated), given with pop_loss.
    valid: optional (M, N) bool, the entries an attack may use (None: all); set by `balance`.
    """

    loss: np.ndarray
    keep: np.ndarray
    resid: np.ndarray | None = None
    aug_loss: np.ndarray | None = None
    groups: np.ndarray | None = None
    pop_loss: np.ndarray | None = None
    pop_aug_loss: np.ndarray | None = None
    valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        loss = np.asarray(self.loss, dtype=np.float64)
        keep = np.asarray(self.keep)
        if loss.ndim != 2 or keep.shape != loss.shape:
            raise ValueError(f"loss {loss.shape} and keep {keep.shape} must both be (M, N)")
        if keep.dtype != bool:
            if not np.all((keep == 0) | (keep == 1)):
                raise ValueError("keep must be boolean or 0/1")
            keep = keep.astype(bool)
        valid = np.ones(loss.shape, bool) if self.valid is None else np.asarray(self.valid, dtype=bool)
        if valid.shape != loss.shape:
            raise ValueError(f"valid {valid.shape} must be (M, N) = {loss.shape}")
        _finite_where(loss, valid, "loss")
        if np.any(loss[valid] < 0):
            raise ValueError("loss must be >= 0")
        set_ = object.__setattr__
        set_(self, "loss", loss)
        set_(self, "keep", keep)
        set_(self, "valid", None if self.valid is None else valid)
        m, n = loss.shape
        for name in ("resid", "aug_loss"):
            x = getattr(self, name)
            if x is None:
                continue
            x = np.asarray(x, dtype=np.float64)
            if x.ndim != 3 or x.shape[:2] != (m, n) or x.shape[2] < 1:
                raise ValueError(f"{name} {x.shape} must be (M, N, D) with (M, N) = {(m, n)}")
            _finite_where(x, valid, name)
            set_(self, name, x)
        if self.groups is not None:
            g = np.asarray(self.groups)
            if g.shape != (n,):
                raise ValueError(f"groups {g.shape} must be ({n},)")
            set_(self, "groups", g)
        if self.pop_loss is not None:
            z = np.asarray(self.pop_loss, dtype=np.float64)
            if z.ndim != 2 or z.shape[0] != m or z.shape[1] < 1:
                raise ValueError(f"pop_loss {z.shape} must be (M, Z) with M = {m}, Z >= 1")
            if not np.all(np.isfinite(z)) or np.any(z < 0):
                raise ValueError("pop_loss must be finite and >= 0")
            set_(self, "pop_loss", z)
        if self.pop_aug_loss is not None:
            za = np.asarray(self.pop_aug_loss, dtype=np.float64)
            if self.pop_loss is None or za.ndim != 3 or za.shape[:2] != self.pop_loss.shape or za.shape[2] < 1:
                raise ValueError(f"pop_aug_loss {za.shape} must be (M, Z, A) with (M, Z) that of pop_loss")
            if not np.all(np.isfinite(za)) or np.any(za < 0):
                raise ValueError("pop_aug_loss must be finite and >= 0")
            set_(self, "pop_aug_loss", za)

    @property
    def n_models(self) -> int:
        return int(self.loss.shape[0])

    @property
    def n_examples(self) -> int:
        return int(self.loss.shape[1])

    @property
    def usable(self) -> np.ndarray:
        """(M, N) bool: the entries an attack may read."""
        return np.ones(self.loss.shape, bool) if self.valid is None else self.valid

    def sides(self) -> tuple[np.ndarray, np.ndarray]:
        """(IN, OUT) masks (M, N) of the usable entries."""
        return self.keep & self.usable, ~self.keep & self.usable

    def select(self, models: np.ndarray | list[int]) -> Signals:
        """The signals of a subset of models (rows), same examples."""
        idx = np.asarray(models, dtype=np.int64)

        def rows(x: np.ndarray | None) -> np.ndarray | None:
            return None if x is None else x[idx]

        return Signals(loss=self.loss[idx], keep=self.keep[idx], resid=rows(self.resid),
                       aug_loss=rows(self.aug_loss), groups=self.groups, pop_loss=rows(self.pop_loss),
                       pop_aug_loss=rows(self.pop_aug_loss), valid=rows(self.valid))

    def without(self, model: int) -> Signals:
        """All models except `model`."""
        return self.select([m for m in range(self.n_models) if m != model])


@dataclasses.dataclass(frozen=True, eq=False)
class Query:
    """What the attacker gets from the target model: its signals, never its keep row."""

    loss: np.ndarray  # (N,)
    resid: np.ndarray | None  # (N, D)
    aug_loss: np.ndarray | None  # (N, A)
    pop_loss: np.ndarray | None  # (Z,)
    pop_aug_loss: np.ndarray | None = None  # (Z, A)

    @classmethod
    def of(cls, signals: Signals, target: int) -> Query:
        def row(x: np.ndarray | None) -> np.ndarray | None:
            return None if x is None else x[target]

        return cls(loss=signals.loss[target], resid=row(signals.resid), aug_loss=row(signals.aug_loss),
                   pop_loss=row(signals.pop_loss), pop_aug_loss=row(signals.pop_aug_loss))


def _rank_within(mask: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """(K, N) rank (0-based) of each masked entry by priority within its column; unmasked get K."""
    order = np.argsort(np.where(mask, priority, np.inf), axis=0, kind="stable")  # (K, N)
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(mask.shape[0])[:, None], axis=0)  # (K,) -> (K, 1)
    return np.where(mask, rank, mask.shape[0])


def balance(refs: Signals, rng: np.random.Generator) -> Signals:
    """The references with min(n_in, n_out) usable IN and OUT entries per example, chosen at random.

    An example whose references are all on one side keeps none (attacks fall back to pooled fits).
    Dropped entries get keep = False and NaN signals, so an attack that ignores `valid` fails loudly.
    """
    ins, outs = refs.sides()
    h = np.minimum(ins.sum(axis=0), outs.sum(axis=0))[None]  # (K, N) -> (N,) -> (1, N)
    if refs.groups is None:
        priority = rng.random(refs.loss.shape)
    else:
        _, inverse = np.unique(refs.groups, return_inverse=True)
        priority = rng.random((refs.n_models, int(inverse.max()) + 1))[:, inverse]  # (K, G) -> (K, N)
    valid = (ins & (_rank_within(ins, priority) < h)) | (outs & (_rank_within(outs, priority) < h))

    def masked(x: np.ndarray | None) -> np.ndarray | None:
        if x is None:
            return None
        mask = valid if x.ndim == 2 else valid[..., None]  # (K, N) -> (K, N, 1)
        return np.where(mask, x, np.nan)

    return Signals(loss=masked(refs.loss), keep=refs.keep & valid, resid=masked(refs.resid),
                   aug_loss=masked(refs.aug_loss), groups=refs.groups, pop_loss=refs.pop_loss,
                   pop_aug_loss=refs.pop_aug_loss, valid=valid)


def balance_rng(seed: int, n_models: int, target: int) -> np.random.Generator:
    """The balancing stream of one (signals, target) pair under the run's seed, shared by every attack."""
    return np_rng(seed, "mia", "balance", n_models, target)


class MiaAttack(abc.ABC):
    """Base class of every MIA plug-in; one file per plug-in, named after `name`."""

    name: ClassVar[str]
    config_cls: ClassVar[type[MiaConfig]]
    min_references: ClassVar[int] = 1  # reference (shadow) models the attack needs
    # whether min_references counts IN and OUT references each: balancing (`balance`) keeps equally many
    per_side: ClassVar[bool] = True

    def __init__(self, config: MiaConfig | None = None) -> None:
        config = self.config_cls() if config is None else config
        if not isinstance(config, self.config_cls):
            raise ConfigError(f"{self.name}: expected {self.config_cls.__name__}, got {config!r}")
        self.config = config

    def references_needed(self) -> int:
        """How many reference models this configuration needs (may depend on the config)."""
        return self.min_references

    def bank_needed(self) -> int:
        """The fewest bank models (the target included) this configuration runs on. The tightest
        scoring is a threshold pseudo-target's while model 0 is the target: M - 2 references, of
        which a balanced bank (every recording in half of the models) leaves at most 2 floor((M - 2) / 2)
        after balancing, half on each side. Balancing keeps references in (IN, OUT) pairs, so r per side
        takes 2r of them, and r of either side takes r rounded up to even."""
        r = self.references_needed()
        return 2 + (2 * r if self.per_side else r + r % 2)

    def requires(self) -> tuple[str, ...]:
        """Optional signals (names in `OPTIONAL`) this configuration reads."""
        return ()

    def score(self, signals: Signals, target: int, *, seed: int) -> np.ndarray:
        """(N,) membership scores of every example for model `target`; never reads keep[target].
        seed: the run's seed, from which the balancing draws and the attack's own randomness come."""
        if not 0 <= target < signals.n_models:
            raise ValueError(f"target={target} out of range for {signals.n_models} models")
        refs = signals.without(target)
        if refs.n_models < self.references_needed():
            raise ValueError(
                f"{self.name} needs >= {self.references_needed()} reference models, got {refs.n_models}"
            )
        for name in self.requires():
            if getattr(signals, name) is None:
                raise ValueError(f"{self.name} with this config needs the {name!r} signals")
        # always balanced, whatever the attack declares: an attack that claims no references could
        # otherwise read the target's membership out of how many of the others hold an example
        refs = balance(refs, balance_rng(seed, signals.n_models, target))
        if self.references_needed() > 0 and not refs.usable.any():  # every score a fallback over nothing
            raise ValueError(f"{self.name}: balancing kept none of the {refs.n_models} reference models "
                             "(each is IN or OUT for every example, never both)")
        rng = np_rng(seed, "mia", self.name, signals.n_models, target)
        out = np.asarray(self._score(Query.of(signals, target), refs, rng), dtype=np.float64)
        if out.shape != (signals.n_examples,) or not np.all(np.isfinite(out)):
            raise RuntimeError(f"{self.name} returned bad scores: shape {out.shape}, finite check failed")
        return out

    @abc.abstractmethod
    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        """Scores from the target's query signals and the balanced reference signals; any random
        draw comes from `rng`."""
