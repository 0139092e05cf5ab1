"""The model bank: the target and the attacker's shadow models, trained under the same defense.

Shared by every attack family (docs/methods.md section 1.1): K models share one recording-level keep
matrix (`Splits.keep`, LiRA-balanced: each pool recording is in about half of the models); model 0
is the target, models 1..K-1 are the shadow / reference models of the attacker, who knows the
training recipe (same defense, settings, epochs, data distribution). Every model is trained by the
one training function (`targets.train.train_model`) and cached by content, so a re-run or an added
attack retrains nothing.

Speed (docs/architecture.md section 5): a ConvXformer small enough for a CPU uses one core poorly,
so the bank trains models in parallel worker processes, one thread each (`BankConfig.workers`).
Workers write their models to the cache and the parent then loads them from it. Every model trains
on one thread: one missing model, or one worker, trains in a single spawned process unless the
parent itself runs on one thread, so a model is the same cold or on resume, in a pool or alone
(the thread count sets the order of float reductions). `bench/shadows.py` measures the gain.

Signals (docs/methods.md section 2.1): the loss and the 2-D residual of every model on every window
of the pool recordings, computed once in eval mode (no augmentation, no DropPath) and cached as
arrays `loss[M, N]`, `resid[M, N, 2]`; with `n_queries` = A > 1 also the losses on A yaw rotations
of each window (angles 2 pi a / A, the target velocity rotated alike) `aug_loss[M, N, A]`; and the
losses on the windows of the held-out test recordings, which no model trained on, `pop_loss[M, Z]`
(with A > 1 also at the A rotations, `pop_aug_loss[M, Z, A]`).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import tempfile
from typing import Any

import numpy as np
import torch

from core.backends import LOCAL, Backend
from core.cache import Cache, content_key
from core.config import Config, require
from core.device import device_kind
from core.errors import TrainingDiverged
from core.results import Measure
from core.seeds import derive
from defenses import Defense, DefenseSpec, TrainingPlan
from targets.data.splits import Splits
from targets.data.windows import WindowSet
from targets.grads import per_example_loss
from targets.model import ModelConfig
from targets.predict import rotated_predict
from targets.train import TrainConfig, TrainedModel, initial_model, train_model

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class BankConfig(Config):
    """n_models: K, the target included (model 0); workers: parallel training processes."""

    n_models: int = 8
    workers: int = 2

    def validate(self) -> None:
        require(self.n_models >= 2, self, "n_models", self.n_models, "need the target and at least one shadow")
        require(1 <= self.workers <= 64, self, "workers", self.workers, "must be in 1..64")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Recipe:
    """Everything a worker needs to train model i (picklable: no lambdas; the defense is a spec that
    a fresh worker rebuilds, importing a plug-in's file itself)."""

    model_cfg: ModelConfig
    train_cfg: TrainConfig
    defense: DefenseSpec
    eps: float | None
    delta: float
    seed: int
    device: str = "cpu"  # where the models train and predict (core/device.py)

    def __post_init__(self) -> None:  # not a Config (nothing reads it from JSON), but as strict
        require(isinstance(self.defense, DefenseSpec), self, "defense", self.defense, "must be a DefenseSpec")
        require(self.eps is None or (math.isfinite(self.eps) and self.eps > 0), self, "eps", self.eps,
                "must be a positive number, or None for no privacy claim")
        require(0 < self.delta < 1, self, "delta", self.delta, "must be in (0, 1)")
        require(isinstance(self.seed, numbers.Integral) and self.seed >= 0, self, "seed", self.seed,
                "must be an integer >= 0")

    def key(self) -> str:
        return content_key({"model": self.model_cfg.to_dict(), "train": self.train_cfg.to_dict(),
                            "defense": self.defense.key(), "eps": self.eps, "delta": self.delta, "seed": self.seed,
                            "device": device_kind(self.device)})

    def build_defense(self, plan: TrainingPlan) -> Defense:
        """A fresh defense object of this recipe, calibrated to `plan` (the one way attacks make one)."""
        return self.defense.build(plan)


def model_seed(seed: int, i: int) -> int:
    return derive(seed, "model", i)


def _train_one(recipe: Recipe, windows: WindowSet, splits: Splits, val_idx: np.ndarray, i: int,
               cache: Cache, cached_only: bool = False) -> TrainedModel | None:
    train_idx = windows.windows_of(splits.members(i))
    return train_model(model_cfg=recipe.model_cfg, train_cfg=recipe.train_cfg, windows=windows,
                       train_idx=train_idx, val_idx=val_idx, defense_factory=recipe.build_defense,
                       eps=recipe.eps, delta=recipe.delta, seed=model_seed(recipe.seed, i), cache=cache,
                       label="target" if i == 0 else f"shadow {i}", cached_only=cached_only,
                       device=recipe.device)


def initial_target(recipe: Recipe, windows: WindowSet, splits: Splits) -> TrainedModel:
    """The target as its training starts (initial weights, planned defense, no history): what a job
    whose bank diverged can still audit."""
    return initial_model(model_cfg=recipe.model_cfg, train_cfg=recipe.train_cfg, windows=windows,
                         train_idx=windows.windows_of(splits.members(0)), defense_factory=recipe.build_defense,
                         eps=recipe.eps, delta=recipe.delta, seed=model_seed(recipe.seed, 0), device=recipe.device)


def _train_task(context: tuple, i: int) -> TrainingDiverged | None:
    """A backend task: train (and cache) model i; the parent loads it from the cache. A divergence is
    returned, not raised, so that the other models still finish and the bank reports them all."""
    recipe, windows, splits, val_idx, root = context
    try:
        _train_one(recipe, windows, splits, val_idx, i, Cache(root))
    except TrainingDiverged as exc:
        return exc
    return None


def bank_diverged(failed: list[TrainingDiverged], k: int) -> TrainingDiverged:
    """One error for a bank with diverged models, led by the lowest-numbered one (the same whatever
    order the tasks finished in): 'shadow 4 (first of 2 diverged models of 8)'."""
    first = failed[0]
    model = first.model if len(failed) == 1 else f"{first.model} (first of {len(failed)} diverged models of {k})"
    listed = "; ".join(str(e) for e in failed)
    return TrainingDiverged(f"{len(failed)} of {k} models diverged: {listed}", model, first.epoch, first.step,
                            first.loss)


def train_bank(recipe: Recipe, windows: WindowSet, splits: Splits, val_idx: np.ndarray, *,
               cfg: BankConfig, cache: Cache, backend: Backend = LOCAL) -> list[TrainedModel]:
    """Train (or load) models 0..K-1; model i trains on the windows of `splits.members(i)`.

    Missing models train as backend tasks (local: `cfg.workers` processes, one thread each; Ray:
    one task per model) and are then loaded from the cache; here only if this process runs on one thread."""
    k = splits.keep.shape[0]
    if k != cfg.n_models:
        raise ValueError(f"splits hold {k} models, BankConfig.n_models={cfg.n_models}")
    with tempfile.TemporaryDirectory(prefix="bank-") as tmp:
        work_cache = cache if cache.root is not None else Cache(tmp)
        have = [_train_one(recipe, windows, splits, val_idx, i, work_cache, cached_only=True)
                for i in range(k)]
        missing = [i for i in range(k) if have[i] is None]
        if missing:  # on one thread each, in this process only if it runs on one (runs_inline)
            done = backend.map(_train_task, (recipe, windows, splits, val_idx, str(work_cache.root)), missing,
                               workers=cfg.workers, desc=f"models [{recipe.defense.name}]")
            failed = [e for e in done if e is not None]  # in model order
            if failed:
                raise bank_diverged(failed, k)
        # Loading what the tasks cached: the same function, the same keys.
        models = [have[i] or _train_one(recipe, windows, splits, val_idx, i, work_cache)
                  for i in range(k)]
    # `from_cache` says whether the model existed before this call, not how the parent got it
    return [dataclasses.replace(m, from_cache=have[i] is not None) for i, m in enumerate(models)]


@dataclasses.dataclass(frozen=True, eq=False)
class BankSignals:
    """Per-example signals of every model on windows `idx`: loss (M, N), resid (M, N, 2), keep (M, N),
    optional yaw-query losses aug_loss (M, N, A), held-out population losses pop_loss (M, Z) and,
    with both, the population's yaw-query losses pop_aug_loss (M, Z, A)."""

    idx: np.ndarray  # (N,) window indices
    groups: np.ndarray  # (N,) recording index of each window
    loss: np.ndarray
    resid: np.ndarray
    keep: np.ndarray
    aug_loss: np.ndarray | None = None
    pop_loss: np.ndarray | None = None
    pop_aug_loss: np.ndarray | None = None


def _losses(models: list[TrainedModel], windows: WindowSet, idx: np.ndarray, yaw: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """(loss (M, N), resid (M, N, 2)) of every model on windows `idx` rotated by `yaw`."""
    preds, target = [], None
    for m in models:
        pred, target = rotated_predict(m.model, windows, idx, yaw)
        preds.append(pred)
    t = torch.from_numpy(target)
    resid = np.stack(preds) - target[None]  # (M, N, 2)
    pred = torch.from_numpy(resid) + t  # (M, N, 2)
    return per_example_loss(pred, t.expand_as(pred)).numpy(), resid  # (M, N, 2) -> (M, N)


def compute_signals(models: list[TrainedModel], windows: WindowSet, splits: Splits, *,
                    cache: Cache, key: str, n_queries: int = 1, population: bool = False) -> BankSignals:
    """Signals on every window of the pool recordings (the only ones with a membership label), with
    `n_queries` yaw queries per window and, if `population`, the losses on the test recordings."""
    if n_queries < 1:
        raise ValueError(f"n_queries must be >= 1, got {n_queries}")
    idx = windows.windows_of(splits.pool)
    groups = windows.rec[idx]
    keep = splits.keep[:, groups]  # (M, R) -> (M, N)
    pop_idx = windows.windows_of(splits.test) if population else np.zeros(0, np.int64)
    ck = content_key({"models": key, "data": windows.digest, "idx": content_key(idx.tolist()),
                      "queries": n_queries, "pop": content_key(pop_idx.tolist())})
    hit = cache.load_arrays("signals", ck)
    if hit is None or hit["loss"].shape != keep.shape:
        loss, resid = _losses(models, windows, idx, 0.0)
        hit = {"loss": loss, "resid": resid}
        if n_queries > 1:  # query 0 is the unrotated window itself
            rotated = [_losses(models, windows, idx, 2 * math.pi * a / n_queries)[0] for a in range(1, n_queries)]
            hit["aug_loss"] = np.stack([loss, *rotated], axis=-1)  # A x (M, N) -> (M, N, A)
        if population:
            hit["pop_loss"] = _losses(models, windows, pop_idx, 0.0)[0]
            if n_queries > 1:  # the population gets the same queries, so x and z are scored alike
                rotated = [_losses(models, windows, pop_idx, 2 * math.pi * a / n_queries)[0]
                           for a in range(1, n_queries)]
                hit["pop_aug_loss"] = np.stack([hit["pop_loss"], *rotated], axis=-1)  # A x (M, Z) -> (M, Z, A)
        cache.save_arrays("signals", ck, hit)
    return BankSignals(idx, groups, hit["loss"], hit["resid"], keep, aug_loss=hit.get("aug_loss"),
                       pop_loss=hit.get("pop_loss"), pop_aug_loss=hit.get("pop_aug_loss"))


@dataclasses.dataclass(frozen=True, eq=False)
class Bank:
    """A trained bank and its run: the one argument of every attack family's entry point."""

    recipe: Recipe
    windows: WindowSet
    splits: Splits
    val_idx: np.ndarray  # validation windows the models were trained with
    models: list[TrainedModel]  # model 0 is the target
    cache: Cache
    backend: Backend = LOCAL  # where the attack families send their independent jobs

    @property
    def target(self) -> TrainedModel:
        return self.models[0]

    @property
    def train_idx(self) -> np.ndarray:
        """The target's training windows."""
        return self.windows.windows_of(self.splits.members(0))

    @property
    def key(self) -> str:
        """Content key of the bank: the recipe and the keep matrix."""
        return content_key([self.recipe.key(), self.splits.keep.tolist()])


@dataclasses.dataclass(frozen=True, eq=False)
class FamilyResult:
    """What an attack family returns: its numbers and the arrays its plots need."""

    measures: list[Measure]
    arrays: dict[str, Any] = dataclasses.field(default_factory=dict)
