"""Membership inference on a model bank: every registered attack, window and recording level.

docs/methods.md section 2. `run_family` is the family's entry point. The bank's signals
(attacks/bank.py: losses, residuals, yaw-query losses, held-out population losses) become
`attacks.mia.base.Signals`; each attack in `MiaRunConfig.attacks` is evaluated against the target
(model 0) and, leave-one-out, against the first `loo_targets` models with the scores pooled
("pooled" rows), every rate with a bootstrap interval over targets and recordings, each target's
own AUC (mean, min, max) beside the pooled one, and the recording aggregation each target's
pseudo-targets chose (attacks/mia/evaluate.py).

The headline attack of the table is never chosen on the scored targets' labels. With
`headline = "auto"` it is the attack with the highest AUC at `headline_level` when the models that
are *not* leave-one-out targets play target in turn (the real target removed from the signals,
the other models as references): the same kind of shadow evaluation that picks thresholds, on
models whose scores are not in the headline (the `default` and `paper` profiles fix the attack
instead, so that every row of a grid is read with the same one). Without such models (a bank no larger than
`loo_targets`) the threshold pseudo-targets of model 0 are used and the rule says so. A fixed
registry key in `headline` skips the choice. Every attack's numbers stay in results.jsonl.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from attacks.bank import Bank, BankSignals, FamilyResult, compute_signals
from attacks.mia.base import MiaAttack, Signals
from attacks.mia.evaluate import pool, score_levels, selection_auc
from attacks.mia.memorisation import memorisation
from attacks.mia.registry import MIA_ATTACKS
from core import schema
from core.config import Config, require
from core.errors import ConfigError
from core.results import Measure
from core.seeds import np_rng

LEVELS = ("window", "recording")


@dataclasses.dataclass(frozen=True, kw_only=True)
class MiaRunConfig(Config):
    """attacks: registry keys to run; loo_targets: models that play target in turn (pooled);
    n_pseudo: shadow models playing target to choose thresholds; headline: "auto" (chosen on shadow
    models) or a registry key fixed in advance; queries: yaw queries per window (1: none);
    population: compute held-out population signals; n_boot: bootstrap resamples per rate;
    attack_settings: key -> config dict."""

    attacks: tuple[str, ...] = ("loss", "shadow", "lira", "lira_rec", "rmia")
    loo_targets: int = 4
    n_pseudo: int = 4
    headline: str = "auto"
    headline_level: str = "recording"
    use_resid: bool = True
    queries: int = 4
    population: bool = True
    n_boot: int = 1000
    attack_settings: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        for a in self.attacks:
            require(a in MIA_ATTACKS, self, "attacks", a, f"unknown MIA attack; choose from {sorted(MIA_ATTACKS)}")
        require(self.loo_targets >= 1, self, "loo_targets", self.loo_targets, "must be >= 1")
        require(self.n_pseudo >= 1, self, "n_pseudo", self.n_pseudo, "must be >= 1")
        require(self.headline_level in LEVELS, self, "headline_level", self.headline_level, f"one of {LEVELS}")
        require(self.headline == "auto" or self.headline in self.attacks, self, "headline", self.headline,
                f"'auto' or one of the configured attacks {list(self.attacks)}")
        require(1 <= self.queries <= 64, self, "queries", self.queries, "must be in 1..64")
        require(self.n_boot >= 100, self, "n_boot", self.n_boot, "must be >= 100 for a 95% interval")
        for name, settings in self.attack_settings.items():
            require(name in MIA_ATTACKS, self, "attack_settings", name, f"unknown attack; known {sorted(MIA_ATTACKS)}")
            MIA_ATTACKS[name].config_cls.from_dict(settings)

    def attack(self, name: str) -> MiaAttack:
        """The configured instance of attack `name`."""
        cls = MIA_ATTACKS[name]
        return cls(cls.config_cls.from_dict(self.attack_settings.get(name, {})))

    def models_needed(self) -> dict[str, int]:
        """The fewest bank models (the target included) each configured attack runs on
        (`MiaAttack.bank_needed`). The run checks it before training (pipeline/config.py), so a bank
        too small for an attack is refused at the start, not found out after the bank has trained."""
        return {name: self.attack(name).bank_needed() for name in self.attacks}


def _summary(m: dict[str, Any]) -> dict[str, float]:
    keys = ("auc", "auc_lo", "auc_hi", "success", "success_lo", "success_hi", "advantage", "n_members",
            "n_nonmembers", "n_member_recordings", "n_nonmember_recordings", "fpr_min", "shadow_success",
            "shadow_auc", "auc_target_mean", "auc_target_min", "auc_target_max")
    out = {k: float(m[k]) for k in keys}
    for key, label in (("tpr_at_0.01_fpr", "tpr_1pct"), ("tpr_at_0.001_fpr", "tpr_01pct"),
                       ("tpr_at_fpr_min", "tpr_at_fpr_min")):
        t = m[key]
        out.update({label: float(t["tpr"]), f"{label}_lo": float(t["lo"]), f"{label}_hi": float(t["hi"])})
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class MiaResult:
    """numbers[(attack, scope, level)] = summary dict; scope "target" or "pooled". roc[(attack, level)]
    = (fpr, tpr) pooled arrays. best = headline attack name, chosen by `rule`; selection[attack] = the
    AUC it was chosen on (empty when fixed in advance). aggregation[attack] = the recording
    aggregation each pooled target's pseudo-targets chose, as "how x count" text."""

    numbers: dict[tuple[str, str, str], dict[str, float]]
    roc: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]
    best: str
    level: str
    rule: str
    selection: dict[str, float]
    aggregation: dict[str, str] = dataclasses.field(default_factory=dict)
    # attack -> per scored target: (target, recordings (U,), member labels (U,), recording scores (U,))
    per_recording: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = dataclasses.field(
        default_factory=dict)

    def headline(self) -> dict[str, float]:
        return self.numbers[(self.best, "pooled", self.level)]


def _signals(bank: BankSignals, cfg: MiaRunConfig) -> Signals:
    return Signals(loss=bank.loss, keep=bank.keep, resid=bank.resid if cfg.use_resid else None,
                   aug_loss=bank.aug_loss, groups=bank.groups, pop_loss=bank.pop_loss,
                   pop_aug_loss=bank.pop_aug_loss)


def run_mia(bank: BankSignals, cfg: MiaRunConfig, *, seed: int) -> MiaResult:
    """Evaluate every configured attack on the bank's signals and choose the headline attack.

    seed: the run's seed; the references' balancing, every attack's own draws (`MiaAttack.score`) and
    the recording bootstrap of every interval (`pool`) come from it.
    """
    signals = _signals(bank, cfg)
    m = signals.n_models
    targets = list(range(min(cfg.loo_targets, m)))
    numbers: dict[tuple[str, str, str], dict[str, float]] = {}
    roc: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    selection: dict[str, float] = {}
    aggregation: dict[str, str] = {}
    per_recording: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}
    spare = list(range(len(targets), m))  # models whose scores are not in the pooled numbers
    for name in cfg.attacks:
        attack = cfg.attack(name)
        n_pseudo = min(cfg.n_pseudo, m - 1 - attack.references_needed())
        if n_pseudo < 1:
            raise ConfigError(f"MIA attack {name!r} needs more shadow models; raise --shadows")
        pick = spare or list(range(1, 1 + n_pseudo))
        try:
            # each target is scored once: model 0's own numbers are the pool of its scores alone
            per_target = [score_levels(attack, signals, t, n_pseudo, seed=seed) for t in targets]
            one = pool(per_target[:1], n_boot=cfg.n_boot, seed=seed)
            pooled = pool(per_target, n_boot=cfg.n_boot, seed=seed)
            if cfg.headline == "auto":
                selection[name] = selection_auc(attack, signals, [0], pick, seed=seed)[cfg.headline_level]
        except ValueError as exc:  # too few shadow models on one side of some example
            raise ConfigError(f"MIA attack {name!r} cannot run on {m} models ({exc}); raise --shadows") from exc
        if "recording" in pooled:
            per_recording[name] = [(t, s["recording"].units, s["recording"].labels, s["recording"].scores)
                                   for t, s in zip(targets, per_target, strict=True)]
            chosen = pooled["recording"]["aggregations"]
            aggregation[name] = ", ".join(f"{h} x {chosen.count(h)}" for h in dict.fromkeys(chosen))
        for level in LEVELS:
            numbers[(name, "target", level)] = _summary(one[level])
            numbers[(name, "pooled", level)] = {**_summary(pooled[level]), "n_targets": float(len(targets))}
            roc[(name, level)] = (pooled[level]["fpr"], pooled[level]["tpr"])
    if cfg.headline != "auto":
        best, rule = cfg.headline, "fixed in the config"
    else:
        best = max(cfg.attacks, key=lambda a: selection[a])
        rule = (f"highest {cfg.headline_level} AUC on models {pick} playing target (not scored)" if spare else
                f"highest {cfg.headline_level} AUC on model 0's threshold pseudo-targets {pick}, which are "
                "also scored leave-one-out targets: the bank has no spare model")
    return MiaResult(numbers, roc, best, cfg.headline_level, rule, selection, aggregation, per_recording)


def recording_scores(result: MiaResult, subjects: list[str]) -> dict:
    """The per-(target, recording) scores of every attack, aligned on the headline attack's rows:
    what `mia_scores.csv` holds (reports/exposure.py). Empty without a recording level."""
    if result.best not in result.per_recording:
        return {}
    rows = [(t, int(r), bool(m)) for t, units, labels, _ in result.per_recording[result.best]
            for r, m in zip(units, labels, strict=True)]
    index = {(t, r): i for i, (t, r, _) in enumerate(rows)}
    scores = {}
    for name, per_target in result.per_recording.items():
        col = np.full(len(rows), np.nan)
        for t, units, _, s in per_target:
            for r, v in zip(units, s, strict=True):
                if (t, int(r)) in index:
                    col[index[(t, int(r))]] = v
        scores[name] = col
    return {"target": np.array([t for t, _, _ in rows]), "recording": np.array([r for _, r, _ in rows]),
            "member": np.array([m for _, _, m in rows]), "subject": [subjects[r] for _, r, _ in rows],
            "scores": scores, "headline": result.best}


def run_family(bank: Bank, cfg: MiaRunConfig) -> FamilyResult:
    """The family's entry point: every attack x scope x level, the headline ('mia.best'), ROC arrays,
    and the target's memorisation (attacks/mia/memorisation.py), which no attack choice touches."""
    signals = compute_signals(bank.models, bank.windows, bank.splits, cache=bank.cache, key=bank.key,
                              n_queries=cfg.queries, population=cfg.population)
    result = run_mia(signals, cfg, seed=bank.recipe.seed)
    out = [Measure(schema.mia_component(a, scope, level), k, v)
           for (a, scope, level), nums in result.numbers.items() for k, v in nums.items()]
    out += [Measure(schema.MIA_BEST, k, v) for k, v in result.headline().items()]
    out += [Measure(schema.MIA_BEST, "attack", result.best), Measure(schema.MIA_BEST, "level", result.level),
            Measure(schema.MIA_BEST, "rule", result.rule)]
    out += [Measure(schema.mia_component(a, "selection", result.level), "auc", v)
            for a, v in result.selection.items()]
    out += [Measure(schema.mia_component(a, "pooled", "recording"), "aggregation", v)
            for a, v in result.aggregation.items()]
    if result.best in result.aggregation and result.level == "recording":
        out.append(Measure(schema.MIA_BEST, "aggregation", result.aggregation[result.best]))
    mem = memorisation(signals.loss, signals.keep, signals.groups, target=0, n_boot=cfg.n_boot,
                       rng=np_rng(bank.recipe.seed, "mia", "memorisation"))
    out += [Measure(schema.MEMORISATION, k, v) for k, v in mem.items()]
    exposure = recording_scores(result, [rec.subject for rec in bank.windows.recordings])
    arrays = {schema.ARRAY_ROC: result.roc, **({schema.ARRAY_MIA_SCORES: exposure} if exposure else {})}
    return FamilyResult(out, arrays)
