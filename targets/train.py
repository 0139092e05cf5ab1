"""One training function for the target and every shadow model (docs/architecture.md section 6).

Paper, Section V-C: SGD with momentum 0.9, lr 1e-3, ReduceLROnPlateau (factor 0.1, patience 10) on
the validation loss, loss MSE + L1, DropPath 0.1, the paper's augmentation and random horizontal
rotation. Profiles shorten epochs (and may set lr/batch size, recorded in config.json); the
algorithm is the same for every defense. The defense is passed in: training only asks it which
sampler and which gradients it needs, and applies the gradient it releases.

Trained models are cached under a key of everything that determines them (model, training and
defense configs, the plan, the data digest, the member windows, the seed), so re-runs reuse them.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from core.cache import Cache, content_key
from core.config import Config, require
from core.device import device_kind
from core.errors import TrainingDiverged
from core.progress import Progress
from core.seeds import torch_gen
from defenses import plugin_digest
from defenses.base import Defense, TrainingPlan
from targets.augment import AugmentConfig, augment
from targets.data.windows import WindowSet
from targets.grads import batch_gradient, group_means, per_sample_gradients
from targets.model import ConvXformer, ModelConfig, build_model
from targets.predict import mean_loss
from targets.units import draw_unit_windows, make_unit_plan, unit_ids, unit_members

log = logging.getLogger(__name__)
DefenseFactory = Callable[[TrainingPlan], Defense]
Grads = dict[str, torch.Tensor]


class StepProbe(Protocol):
    """Extra examples that join the training set as gradients, and a record of every release: the
    white-box one-run audit's canaries (attacks/audit/whitebox.py; docs/audits.md section 4).

    The probe holds `n_examples` slots, which the plan counts in the dataset size whether they are
    filled or not (so the plan, and the steps it takes, never depend on which are filled). The
    training loop samples the slots together with the real windows (Poisson or shuffled, as the
    defense asks), keeps the picked slots that `present` returns (the filled ones), and `gradients`
    returns their per-sample rows {name: (k, *shape)} (ids 0..n_examples-1); `record` sees each
    step's released gradient.
    """

    n_examples: int

    def key(self) -> str: ...

    def present(self, picked: np.ndarray) -> np.ndarray: ...

    def gradients(self, picked: np.ndarray, like: Grads, defense: Defense) -> Grads: ...

    def record(self, released: Grads) -> None: ...


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig(Config):
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    momentum: float = 0.9
    plateau_factor: float = 0.1
    plateau_patience: int = 10
    early_checkpoint_epoch: int = 1  # model state kept for attacks "at an early checkpoint"
    eval_batch: int = 1024
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)

    def validate(self) -> None:
        require(self.epochs >= 1, self, "epochs", self.epochs, "must be >= 1")
        require(type(self.batch_size) is int and self.batch_size >= 1, self, "batch_size", self.batch_size,
                "must be an integer >= 1")
        require(self.lr > 0, self, "lr", self.lr, "must be > 0")
        require(0 <= self.momentum < 1, self, "momentum", self.momentum, "must be in [0, 1)")
        require(0 < self.plateau_factor < 1, self, "plateau_factor", self.plateau_factor, "must be in (0, 1)")
        require(self.plateau_patience >= 0, self, "plateau_patience", self.plateau_patience, "must be >= 0")
        require(1 <= self.early_checkpoint_epoch <= self.epochs, self, "early_checkpoint_epoch",
                self.early_checkpoint_epoch, f"must be in [1, epochs={self.epochs}]")
        require(self.eval_batch >= 1, self, "eval_batch", self.eval_batch, "must be >= 1")


@dataclasses.dataclass
class TrainedModel:
    model: ConvXformer
    defense: Defense
    plan: TrainingPlan
    history: list[dict[str, float]]  # per epoch: train_loss, val_loss, lr, steps, sampled, sampled_sq (sum of
    # squared batch sizes) (+ clip_summary's keys)
    early_state: dict[str, torch.Tensor]  # model weights after `early_checkpoint_epoch`
    early_defense_state: dict
    from_cache: bool
    train_s: float = float("nan")  # wall time its training took, when it was trained (NaN: not recorded)


def make_plan(cfg: TrainConfig, *, n_train: int, eps: float | None, delta: float) -> TrainingPlan:
    """Steps and batch size of a run; Poisson and shuffle samplers take the same number of steps."""
    batch = min(cfg.batch_size, n_train)
    return TrainingPlan(dataset_size=n_train, batch_size=batch, steps=cfg.epochs * math.ceil(n_train / batch),
                        eps=eps, delta=delta)


def train_step(model: ConvXformer, defense: Defense, opt: torch.optim.Optimizer, x: torch.Tensor,
               y: torch.Tensor, drop_u: torch.Tensor, *, generator: torch.Generator,
               probe: StepProbe | None = None, picked_extra: np.ndarray | None = None,
               groups: np.ndarray | None = None) -> torch.Tensor:
    """One optimizer step on the gradient the defense releases; returns the batch's mean loss.

    groups: for a unit-level defense, each window's sampled unit (0..U_b-1); the per-sample rows
    are averaged per unit, so the defense receives one row per unit.
    With a probe, the picked extra examples' gradients join the batch: as more per-sample rows, or
    with their share of the batch mean (B real and k extra examples: (B mean + sum extra) / (B + k)).
    A non-finite loss is returned without stepping, so the caller can stop with a clear message; so is
    a finite loss whose gradient is not finite (returned as NaN): the defense never sees such a
    gradient, since an SVD or a norm of it would fail or spread the NaN instead of saying where.
    """
    if defense.per_sample:
        losses, grads = per_sample_gradients(model, x, y, drop_u)
        loss = losses.mean() if len(losses) else x.new_zeros(())
        if groups is not None and len(groups):
            unit_of = torch.from_numpy(groups).to(x.device)
            grads = group_means(grads, unit_of, int(groups.max()) + 1)  # (B, *s) -> (U_b, *s)
    else:
        loss, grads = batch_gradient(model, x, y, drop_u)
    if not torch.isfinite(loss):
        return loss
    if not all(bool(torch.isfinite(g).all()) for g in grads.values()):
        return torch.full_like(loss, float("nan"))
    if probe is not None and picked_extra is not None and len(picked_extra):  # the picked extra examples
        like = grads if defense.per_sample else {k: g.unsqueeze(0) for k, g in grads.items()}  # shape -> (1, *shape)
        extra = probe.gradients(picked_extra, like, defense)
        if defense.per_sample:
            grads = {k: torch.cat([g, extra[k].to(g)]) for k, g in grads.items()}  # (B + k, *shape)
        else:
            b, k_extra = len(x), len(picked_extra)
            grads = {k: (b * g + extra[k].sum(0).to(g)) / (b + k_extra) for k, g in grads.items()}
    released = defense.release(grads, generator=generator)
    if probe is not None:
        probe.record(released)
    for name, p in model.named_parameters():
        p.grad = released[name].to(p.dtype)
    opt.step()
    return loss


def clip_summary(rows: list[torch.Tensor]) -> dict[str, float]:
    """One epoch's clipping, from each step's `Defense.clip_ratios` (norm / C per row): how many rows
    it saw, the fraction above 1 (scaled down) and the median ratio; {} when the defense clips no
    rows. A median of 20 means the typical example's gradient entered the sum 20 times shorter."""
    if not rows:
        return {}
    r = torch.cat(rows).float().cpu().numpy()  # steps x (B,) -> (rows,); one copy per epoch, not per step
    if not len(r):
        return {"clip_rows": 0.0, "clipped_frac": float("nan"), "clip_ratio_median": float("nan")}
    return {"clip_rows": float(len(r)), "clipped_frac": float(np.mean(r > 1.0)),
            "clip_ratio_median": float(np.median(r))}


def _on_cpu(state: dict) -> dict:
    """A defense state with its tensors on the CPU (the cache's device; dicts nest)."""
    return {k: _on_cpu(v) if isinstance(v, dict) else v.cpu() if isinstance(v, torch.Tensor) else v
            for k, v in state.items()}


def _planned(train_cfg: TrainConfig, windows: WindowSet, train_idx: np.ndarray, defense_factory: DefenseFactory,
             eps: float | None, delta: float, n_extra: int, planned_size: int | None = None
             ) -> tuple[TrainingPlan, Defense, np.ndarray | None]:
    """The plan, its defense, and each window's unit (None unless the defense samples units): a
    defense that samples units is re-planned in them, each extra example a unit of its own.
    planned_size: the dataset size to plan for instead of the real one (at least as large), under
    Poisson sampling; a shuffle's steps follow the real count (its epochs visit every example once)."""
    n_train = len(train_idx) + n_extra
    if planned_size is not None and planned_size < n_train:
        raise ValueError(f"planned_size={planned_size} is below the {n_train} examples trained on")
    plan = make_plan(train_cfg, n_train=planned_size or n_train, eps=eps, delta=delta)
    defense = defense_factory(plan)
    if planned_size is not None and defense.sampler != "poisson":  # a shuffle visits each example once an epoch
        plan = make_plan(train_cfg, n_train=n_train, eps=eps, delta=delta)
        defense = defense_factory(plan)
    sampling = defense.unit_sampling()
    if sampling is None:
        return plan, defense, None
    units = unit_ids(windows, train_idx, sampling.unit)  # (n,) in 0..U-1
    n_units = (int(units.max()) + 1 if len(units) else 0) + n_extra
    plan = make_unit_plan(sampling, steps=plan.steps, n_units=n_units, eps=eps, delta=delta)
    return plan, defense_factory(plan), units


def _initial_weights(model_cfg: ModelConfig, defense: Defense, seed: int, device: str) -> ConvXformer:
    model = build_model(model_cfg, generator=torch_gen(seed, "init")).to(device)  # the same init on every device
    defense.check_model(model)
    return model


def initial_model(*, model_cfg: ModelConfig, train_cfg: TrainConfig, windows: WindowSet, train_idx: np.ndarray,
                  defense_factory: DefenseFactory, eps: float | None, delta: float, seed: int,
                  n_extra: int = 0, device: str = "cpu") -> TrainedModel:
    """What `train_model` starts from: the initial weights, the planned defense in its initial state,
    the plan; no history. What can still be audited when a training diverges (pipeline/job.py).
    n_extra: a probe's slots, as `train_model` plans them (the white-box audit reads the claim first)."""
    plan, defense, _ = _planned(train_cfg, windows, train_idx, defense_factory, eps, delta, n_extra)
    return TrainedModel(_initial_weights(model_cfg, defense, seed, device), defense, plan, [], {}, {},
                        from_cache=False)


def train_model(*, model_cfg: ModelConfig, train_cfg: TrainConfig, windows: WindowSet,
                train_idx: np.ndarray, val_idx: np.ndarray, defense_factory: DefenseFactory,
                eps: float | None, delta: float, seed: int, cache: Cache, label: str = "model",
                cached_only: bool = False, probe: StepProbe | None = None, planned_size: int | None = None,
                device: str = "cpu") -> TrainedModel | None:
    """Train one ConvXformer on windows `train_idx` under the defense built by `defense_factory`.

    cached_only: return the cached model, or None when it is not cached (nothing is trained).
    probe: extra gradient examples in the training set, and a record of every release (StepProbe).
    planned_size: plan (sample rate, steps, calibration) for this many examples rather than the real
    count, so that a run whose training set is drawn at random (an audit's included canaries) takes a
    plan fixed before the draw; Poisson sampling then includes each real example with the plan's rate.
    device: where the model, its gradients and the defense's noise live. Batches, augmentation and
    DropPath draws stay on the CPU generator, so every device sees the same data; the noise comes
    from a generator on the device. The device kind is part of the cache key.
    """
    n_extra = probe.n_examples if probe is not None else 0
    plan, defense, units = _planned(train_cfg, windows, train_idx, defense_factory, eps, delta, n_extra,
                                    planned_size)
    model = _initial_weights(model_cfg, defense, seed, device)
    sampling = defense.unit_sampling()
    if units is not None:
        n_real_units = int(units.max()) + 1 if len(units) else 0
        members = unit_members(units)
    key = content_key({
        "model": model_cfg.to_dict(), "train": train_cfg.to_dict(), "defense": defense.name,
        "defense_cfg": defense.config.to_dict(), "plan": plan.to_dict(), "data": windows.digest,
        "members": content_key(np.sort(train_idx).tolist()), "seed": seed,
        "plugin": plugin_digest(type(defense)), "probe": probe.key() if probe is not None else None,
        "device": device_kind(device),
    })
    cached = cache.load_state("model", key)
    if cached is not None:
        model.load_state_dict(cached["model"])
        defense.load_state_dict(cached["defense"])
        return TrainedModel(model, defense, plan, cached["history"], cached["early"],
                            cached["early_defense"], from_cache=True, train_s=float(cached.get("train_s", "nan")))
    if cached_only:
        return None

    started = time.perf_counter()
    gen = torch_gen(seed, "train")  # batches, augmentation, DropPath
    noise_gen = torch_gen(seed, "defense", device=device)  # the defense's noise, independent of data order
    opt = torch.optim.SGD(model.parameters(), lr=train_cfg.lr, momentum=train_cfg.momentum)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, factor=train_cfg.plateau_factor, patience=train_cfg.plateau_patience)
    history: list[dict[str, float]] = []
    early: dict[str, torch.Tensor] = {}
    early_defense: dict = {}
    n, steps_per_epoch = len(train_idx), plan.steps // train_cfg.epochs
    total_n = n + n_extra  # the extra examples take the ids n .. n + n_extra - 1
    with Progress(f"train {label} [{defense.name}]", train_cfg.epochs) as progress:  # the CLI draws it
        for epoch in range(train_cfg.epochs):
            model.train()
            perm = torch.randperm(total_n, generator=gen).numpy()
            total, count, steps_run, sampled, sampled_sq = 0.0, 0, 0, 0, 0
            clip_rows: list[torch.Tensor] = []
            for step in range(steps_per_epoch):
                groups = None
                if sampling is not None:  # Poisson over units, then at most m windows of each
                    chosen = np.flatnonzero((torch.rand(plan.dataset_size, generator=gen) < plan.sample_rate).numpy())
                    pos, groups = draw_unit_windows(members, chosen[chosen < n_real_units], sampling.windows_per_unit,
                                                    gen)
                    picked, extra = train_idx[pos], chosen[chosen >= n_real_units] - n_real_units
                else:
                    if defense.sampler == "poisson":
                        chosen = np.flatnonzero((torch.rand(total_n, generator=gen) < plan.sample_rate).numpy())
                    else:
                        chosen = perm[step * plan.batch_size:(step + 1) * plan.batch_size]
                    picked, extra = train_idx[chosen[chosen < n]], chosen[chosen >= n] - n
                if n_extra:
                    extra = probe.present(extra)  # an empty slot's pick is a pick of nothing
                steps_run, sampled = steps_run + 1, sampled + len(chosen)  # what the sampler drew (units or rows)
                sampled_sq += len(chosen) ** 2  # the batch sizes' spread: Poisson's varies, a shuffle's does not
                x, y = windows.batch(picked)
                x, y = augment(x, y, train_cfg.augment, generator=gen)
                drop_u = torch.rand(len(picked), model.n_drop, generator=gen)
                x, y, drop_u = x.to(device), y.to(device), drop_u.to(device)
                loss = train_step(model, defense, opt, x, y, drop_u, generator=noise_gen, probe=probe,
                                  picked_extra=extra if n_extra else None, groups=groups)
                if not torch.isfinite(loss):
                    raise TrainingDiverged(
                        f"training loss or its gradient became {float(loss)} at epoch {epoch + 1}, step {step + 1} "
                        f"({label}, defense {defense.name}); lower train.lr or check the data",
                        label, epoch + 1, step + 1, float(loss))
                if (ratios := defense.clip_ratios()) is not None:  # the real rows; a probe's come last
                    clip_rows.append(ratios[:len(ratios) - (len(extra) if n_extra else 0)].detach())  # on its device
                total += float(loss) * len(picked)
                count += len(picked)
            train_loss = total / max(count, 1)
            val = mean_loss(model, windows, val_idx, batch=train_cfg.eval_batch) if len(val_idx) else train_loss
            sched.step(val)
            history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val,
                            "lr": opt.param_groups[0]["lr"], "steps": steps_run, "sampled": sampled,
                            "sampled_sq": sampled_sq,
                            **clip_summary(clip_rows)})
            progress.advance(note=f"train {train_loss:.3f} val {val:.3f}")
            log.info("%s epoch %d: train %.4f val %.4f", label, epoch + 1, train_loss, val)
            if epoch + 1 == train_cfg.early_checkpoint_epoch:
                early = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                early_defense = _on_cpu(defense.state_dict())
    train_s = time.perf_counter() - started
    defense.load_state_dict(_on_cpu(defense.state_dict()))  # as a cached model's: attacks read it on the CPU
    cache.save_state("model", key, {"model": {k: v.cpu() for k, v in model.state_dict().items()},
                                    "defense": _on_cpu(defense.state_dict()),
                                    "history": history, "early": early, "early_defense": early_defense,
                                    "train_s": train_s})
    return TrainedModel(model, defense, plan, history, early, early_defense, from_cache=False, train_s=train_s)
