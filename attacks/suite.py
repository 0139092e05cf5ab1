"""One audit run's configuration and the work of one table row (DESIGN.md sections 4-6).

`AuditConfig` is the whole run (profile, data, model, training, bank, attacks, defense settings);
`run_job` trains (or loads) the bank of one (defense, eps, seed), measures utility, runs the attack
families and returns result rows plus the arrays the plots need. run_audit.py is the CLI around it.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from attacks.audit_run import AuditRunConfig, one_run_audit, step_audit
from attacks.bank import BankConfig, Recipe, compute_signals, train_bank
from attacks.gia_run import GiaRunConfig, run_gia
from attacks.mia_run import MiaResult, MiaRunConfig, run_mia
from attacks.tra import TraConfig, run_game
from core.arrays import pack, unpack
from core.cache import Cache, content_key
from core.config import Config, require
from core.results import Row
from core.seeds import np_rng
from defenses import DEFENSES
from targets.data.sources import DataConfig, mean_speed
from targets.data.splits import SplitConfig, make_splits
from targets.data.windows import WindowSet
from targets.evaluate import METRICS, evaluate_utility
from targets.model import ModelConfig, count_parameters
from targets.train import TrainConfig, predictor

ATTACK_FAMILIES = ("mia", "gia", "tra", "audit")


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig(Config):
    """What to run: defenses x eps, the run seed, the guarantee's delta."""

    defenses: tuple[str, ...] = ("none",)
    eps: tuple[float, ...] = (1.0,)
    delta: float = 1e-5
    seed: int = 0
    seeds: int = 1  # repetitions with run seeds seed, seed+1, ...; the data stay those of `seed`
    max_val_windows: int = 4000
    attacks: tuple[str, ...] = ATTACK_FAMILIES

    def validate(self) -> None:
        require(len(self.defenses) > 0, self, "defenses", self.defenses, "name at least one defense")
        for d in self.defenses:
            require(d in DEFENSES, self, "defenses", d, f"unknown defense; choose from {sorted(DEFENSES)} or 'all'")
        require(len(self.eps) > 0, self, "eps", self.eps, "give at least one epsilon")
        for e in self.eps:
            require(e > 0 and np.isfinite(e), self, "eps", e, "epsilon must be a finite number > 0")
        require(0 < self.delta < 1, self, "delta", self.delta, "must be in (0, 1)")
        for a in self.attacks:
            require(a in ATTACK_FAMILIES, self, "attacks", a, f"unknown attack family; choose from {ATTACK_FAMILIES}")
        require(self.seeds >= 1, self, "seeds", self.seeds, "must be >= 1")
        require(self.max_val_windows >= 1, self, "max_val_windows", self.max_val_windows, "must be >= 1")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AuditConfig(Config):
    """One run's whole configuration; `defense_settings` maps a defense name to its config dict."""

    profile: str = "default"
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    split: SplitConfig = dataclasses.field(default_factory=SplitConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    bank: BankConfig = dataclasses.field(default_factory=BankConfig)
    mia: MiaRunConfig = dataclasses.field(default_factory=MiaRunConfig)
    gia: GiaRunConfig = dataclasses.field(default_factory=GiaRunConfig)
    tra: TraConfig = dataclasses.field(default_factory=TraConfig)
    audit: AuditRunConfig = dataclasses.field(default_factory=AuditRunConfig)
    defense_settings: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        for name, settings in self.defense_settings.items():
            require(name in DEFENSES, self, "defense_settings", name, f"unknown defense; known {sorted(DEFENSES)}")
            DEFENSES[name].config_cls.from_dict(settings)  # raises ConfigError naming the bad key

    def defense_config(self, name: str) -> Config:
        return DEFENSES[name].config_cls.from_dict(self.defense_settings.get(name, {}))



def recipe_of(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> Recipe:
    return Recipe(model_cfg=cfg.model, train_cfg=cfg.train, defense=name,
                  defense_settings=cfg.defense_config(name).to_dict(), eps=eps, delta=cfg.run.delta, seed=seed)


def job_key(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> str:
    """Everything that determines one row's numbers: not the other rows' defenses, eps or seeds."""
    d = cfg.to_dict()
    d.pop("profile")
    d["run"] = {k: v for k, v in d["run"].items() if k not in ("defenses", "eps", "seeds", "seed")}
    d["defense_settings"] = cfg.defense_config(name).to_dict()
    return content_key([d, name, eps, seed])


def mia_rows(result: MiaResult, row) -> list[Row]:
    """Every attack x scope x level number, plus the headline ('mia.best') the table shows."""
    out = [row(f"mia.{a}.{scope}.{level}", k, v)
           for (a, scope, level), nums in result.numbers.items() for k, v in nums.items()]
    out += [row("mia.best", k, v) for k, v in result.headline().items()]
    out += [row("mia.best", "attack", result.best), row("mia.best", "level", result.level)]
    return out


def run_job(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
            cache: Cache, progress: bool) -> tuple[list[Row], dict[str, Any]]:
    """One row's rows and plot arrays, from the cache when this exact job has finished before."""
    key = job_key(cfg, name, eps, seed)
    done = cache.load_state("job", key)
    if done is not None:
        rows, arrays = [Row(**r) for r in done["rows"]], unpack(done["arrays"])
    else:
        rows, arrays = run_defense(cfg, name, eps, seed, windows, cache=cache, progress=progress)
        cache.save_state("job", key, {"rows": [r.to_dict() for r in rows], "arrays": pack(arrays)})
    flag = Row(defense=name, eps_target=eps, seed=seed, component="run", metric="job_from_cache",
               value=float(done is not None))
    return rows + [flag], arrays


def run_defense(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
                cache: Cache, progress: bool) -> tuple[list[Row], dict[str, Any]]:
    """Train the bank under one (defense, eps) with run seed `seed`, measure utility, run the attacks.

    Returns the result rows and the arrays the plots need (ROC curves, sample trajectories).
    """
    start = time.perf_counter()
    splits = make_splits(windows.recordings, n_models=cfg.bank.n_models, cfg=cfg.split,
                         rng=np_rng(seed, "splits"))
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    recipe = recipe_of(cfg, name, eps, seed)
    models = train_bank(recipe, windows, splits, val_idx, cfg=cfg.bank, cache=cache, progress=progress)
    target, train_idx = models[0], windows.windows_of(splits.members(0))
    utility = evaluate_utility(target.model, windows, splits.test,
                               train_speed=mean_speed(windows.target[train_idx]))
    row = lambda component, metric, value, unit=None: Row(  # noqa: E731
        defense=name, eps_target=eps, seed=seed, component=component, metric=metric, value=value, unit=unit)
    rows = [row("utility", m, utility["model"][m], "m" if m != "scale_consistency" else None) for m in METRICS]
    rows += [row("utility.naive", m, utility["naive"][m]) for m in METRICS]
    g = target.defense.guarantee()
    rows += [row("guarantee", k, getattr(g, k)) for k in ("kind", "epsilon", "delta", "privacy_unit",
                                                           "accountant", "sampler")]
    rows.append(row("guarantee", "per_step_epsilon", target.defense.per_step_claim()))
    arrays: dict[str, Any] = {"trajectory": utility["example"]}
    if "mia" in cfg.run.attacks:
        bank_key = content_key([recipe.key(), splits.keep.tolist()])
        signals = compute_signals(models, windows, splits, cache=cache, key=bank_key)
        result = run_mia(signals, cfg.mia)
        rows += mia_rows(result, row)
        arrays["roc"] = result.roc
    if "gia" in cfg.run.attacks:
        gia = run_gia(target, recipe, windows, train_idx, cfg.gia, progress=progress)
        rows += [row(f"gia.{a}.{ckpt}", k, v) for (a, ckpt), nums in gia.numbers.items() for k, v in nums.items()]
        head = gia.headline()
        rows += [row("gia.best", "similarity", head["rs"]), row("gia.best", "success", head["success"]),
                 row("gia.best", "label_error", head["label_error"], "m/s"),
                 row("gia.best", "attack", gia.best), row("gia", "chance_rs", gia.chance_rs)]
        arrays["gia_example"] = gia.example
    if "tra" in cfg.run.attacks:
        nonmembers = np.setdiff1d(np.concatenate([splits.pool, splits.test]), splits.members(0))
        tra = run_game(windows.recordings, predictor(target.model), splits.members(0), nonmembers,
                       cfg.tra, np_rng(seed, "tra"))
        found = tra.scalars()
        rows += [row("tra", "success", found["tra_success"]), row("tra", "advantage", found["tra_advantage"]),
                 row("tra", "success_nonmember", found["tra_success_nonmember"]),
                 row("tra", "auc", found["tra_auc"])]
        rows += [row("tra.detail", k, v) for k, v in found.items()]
        arrays["tra_example"] = tra.example
    if "audit" in cfg.run.attacks:
        rows += [row("audit.step", k, v) for k, v in step_audit(target, recipe, windows, train_idx,
                                                                 cfg.audit).items()]
        if cfg.audit.onerun_canaries:
            found = one_run_audit(recipe, windows, train_idx, val_idx, windows.windows_of(splits.test),
                                  cfg.audit, cache=cache, progress=progress)
            rows += [row("audit.onerun", k, v) for k, v in found.items()]
    n_params = count_parameters(target.model)
    rows += [row("run", "model", f"{cfg.model.variant} ({n_params / 1e6:.2f}M)"),
             row("run", "n_params", n_params), row("run", "n_models", len(models)),
             row("run", "n_train_windows", len(train_idx)),
             row("run", "n_test_recordings", len(splits.test)), row("run", "steps", target.plan.steps),
             row("run", "final_train_loss", target.history[-1]["train_loss"]),
             row("run", "final_val_loss", target.history[-1]["val_loss"]),
             row("run", "models_from_cache", float(sum(m.from_cache for m in models))),
             row("run", "wall_s", time.perf_counter() - start, "s")]
    return rows, arrays


def jobs(cfg: AuditConfig) -> list[tuple[str, float | None]]:
    """(defense, eps) pairs; the non-private baseline has no epsilon and runs once."""
    out: list[tuple[str, float | None]] = []
    for name in cfg.run.defenses:
        if DEFENSES[name].takes_eps:
            out += [(name, e) for e in cfg.run.eps]
        else:
            out.append((name, None))
    return out
