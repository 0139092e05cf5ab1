"""The work of one table row: one (defense, eps, seed) job (docs/architecture.md section 3).

`run_job` returns the job's result rows and plot arrays, from the finished-job cache when this
exact job (`pipeline.config.job_key`) has run before; otherwise `run_defense` trains (or loads) the
bank under the defense, measures utility, states the guarantee and runs each configured attack
family through its entry point (pipeline/families.py). A training that diverges gives a row that
says so (`diverged_bank`; column `diverged` in docs/columns.md), cached like any other.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any

import numpy as np
from scipy import stats

from attacks.bank import Bank, Recipe, initial_target, train_bank
from core import schema
from core.arrays import pack, unpack
from core.backends import LOCAL, STATUS_LOGGER, Backend
from core.cache import Cache
from core.errors import TrainingDiverged
from core.results import Measure, Row
from core.seeds import np_rng
from defenses import Defense
from pipeline.config import ATTACK_FAMILIES, AuditConfig, job_key
from pipeline.families import FAMILIES
from pipeline.tune import (
    Tuned,
    TuningProblem,
    declared_defaults,
    draw_trials,
    public_split,
    search_space,
    tune,
    tuning_seed,
    with_setting,
)
from targets.data.sources import mean_speed
from targets.data.splits import Splits, make_splits
from targets.data.windows import WindowSet
from targets.evaluate import METRICS, evaluate_utility, mean_metrics, per_recording
from targets.model import count_parameters
from targets.predict import predict
from targets.train import TrainedModel

status = logging.getLogger(STATUS_LOGGER)  # one line per phase (the CLI shows it)
GUARANTEE_FIELDS = ("kind", "epsilon", "epsilon_pld", "delta", "privacy_unit", "accountant", "sampler")


def recipe_of(cfg: AuditConfig, name: str, eps: float | None, seed: int) -> Recipe:
    return Recipe(model_cfg=cfg.model, train_cfg=cfg.train, defense=cfg.defense_spec(name), eps=eps,
                  delta=cfg.run.delta, seed=seed, device=cfg.run.device)


def job_splits(cfg: AuditConfig, windows: WindowSet, seed: int) -> Splits:
    """The recording splits of run seed `seed` (the same for every defense and eps of that seed);
    InputError when the data is too small for them."""
    return make_splits(windows.recordings, n_models=cfg.bank.n_models, cfg=cfg.split, rng=np_rng(seed, "splits"))


def run_job(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
            cache: Cache, backend: Backend = LOCAL) -> tuple[list[Row], dict[str, Any]]:
    """One row's rows and plot arrays, from the cache when this exact job has finished before.
    With `tune.mode` public the defense is tuned on public recordings first (`tune_job`), and the
    job runs with the chosen setting (part of its key)."""
    tuned = tune_job(cfg, name, eps, seed, windows, cache=cache, backend=backend) if cfg.tune.mode == "public" else None
    job_cfg = tuned_config(cfg, name, tuned)
    key = job_key(job_cfg, name, eps, seed)
    done = cache.load_state("job", key)
    if done is not None:
        rows, arrays = [Row(**r) for r in done["rows"]], unpack(done["arrays"])
    else:
        rows, arrays = run_defense(job_cfg, name, eps, seed, windows, cache=cache, backend=backend)
        cache.save_state("job", key, {"rows": [r.to_dict() for r in rows], "arrays": pack(arrays)})
    defaults = {} if tuned is None else declared_defaults(tuned.space, cfg.defense_spec(name), cfg.train,
                                                          cfg.run.catalog.defense_cls(name))
    extra = [Measure(*schema.JOB_FROM_CACHE, float(done is not None)), *tuning_measures(tuned, defaults)]
    return rows + [m.row(defense=name, eps_target=eps, seed=seed) for m in extra], arrays


def tune_job(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
             cache: Cache, backend: Backend = LOCAL) -> Tuned:
    """The public-data search of one job's defense (pipeline/tune.py), cached with the job's identity."""
    key = job_key(cfg, name, eps, seed)
    done = cache.load_state("tune", key)
    if done is not None:
        return Tuned.from_dict(done)
    cls = cfg.run.catalog.defense_cls(name)
    space = search_space(cls, name, cfg.tune, cfg.train)
    rng = tuning_seed(seed, name, eps)
    tune_train, tune_val = public_split(job_splits(cfg, windows, seed), cfg.tune.val_frac, rng)
    problem = TuningProblem(model_cfg=cfg.model, train_cfg=cfg.train, spec=cfg.defense_spec(name), eps=eps,
                            delta=cfg.run.delta, seed=seed, device=cfg.run.device, tune_train=tune_train,
                            tune_val=tune_val, settings=tuple(draw_trials(space, cfg.tune.trials, rng)),
                            repeats=cfg.tune.repeats)
    label = f"{name} eps={eps} seed {seed}" if eps is not None else f"{name} seed {seed}"
    status.info("[%s] tuning: %d trials on %d public recordings", label, len(problem.settings), len(tune_train))
    tuned = tune(problem, windows, space=space, cache=cache, backend=backend, workers=cfg.bank.workers)
    status.info("[%s] tuned in %.0f s: %s", label, tuned.wall_s, tuned.label())
    cache.save_state("tune", key, tuned.to_dict())
    return tuned


def tuned_config(cfg: AuditConfig, name: str, tuned: Tuned | None) -> AuditConfig:
    """The run's config with the chosen setting of `name` in its defense settings and training config."""
    if tuned is None or not tuned.setting:
        return cfg
    spec, train = with_setting(cfg.defense_spec(name), cfg.train, tuned.setting, cfg.run.catalog.defense_cls(name))
    return dataclasses.replace(cfg, train=train, defense_settings={**cfg.defense_settings, name: spec.settings})


def tuning_measures(tuned: Tuned | None, defaults: dict | None = None) -> list[Measure]:
    """The search's outcome in the row: the chosen setting's text, its validation ATE, the trials, and
    its gain over the declared `defaults` (`--tune off`'s values) when one trial ran them."""
    if tuned is None:
        return []
    gain = tuned.gain(defaults) if defaults else None
    gain_rows = [] if gain is None else [
        Measure(schema.TUNING, "gain", gain.mean, "m"), Measure(schema.TUNING, "gain_lo", gain.lo, "m"),
        Measure(schema.TUNING, "gain_hi", gain.hi, "m"), Measure(schema.TUNING, "ratio", gain.ratio),
        *([Measure(schema.TUNING, "ratio_lo", gain.ratio_lo), Measure(schema.TUNING, "ratio_hi", gain.ratio_hi)]
          if math.isfinite(gain.ratio_lo) else [])]  # unbounded: no ends
    default_rows = [Measure(schema.TUNING, "defaults", tuned.setting_label(defaults))] if defaults else []
    finite = [t.ate for t in tuned.trials if np.isfinite(t.ate)]
    lead = tuned.lead()
    lead_rows = [] if lead is None else [Measure(schema.TUNING, "lead", lead.mean, "m"),
                                         Measure(schema.TUNING, "lead_lo", lead.lo, "m"),
                                         Measure(schema.TUNING, "lead_hi", lead.hi, "m")]
    trial_rows = []
    for i, t in enumerate(tuned.trials):
        trial_rows += [Measure(schema.TUNING_TRIAL, schema.trial_metric(i, "setting"), tuned.setting_label(t.setting)),
                       Measure(schema.TUNING_TRIAL, schema.trial_metric(i, "val_ate"), t.ate, "m")]
        if t.failed:
            trial_rows.append(Measure(schema.TUNING_TRIAL, schema.trial_metric(i, "failed"), t.failed))
    return [*lead_rows, *gain_rows, *default_rows, *trial_rows, Measure(*schema.TUNED, tuned.label()),
            Measure(schema.TUNING, "trials", float(len(tuned.trials))),
            Measure(schema.TUNING, "failed_trials", float(sum(1 for t in tuned.trials if t.failed))),
            Measure(schema.TUNING, "val_ate", float(min(finite)) if finite else float("nan"), "m"),
            Measure(schema.TUNING, "n_public_train", float(tuned.n_train)),
            Measure(schema.TUNING, "n_public_val", float(tuned.n_val)),
            Measure(schema.RUN, schema.phase_metric("tune"), tuned.wall_s, "s")]


def bank_utility(models: list, windows: WindowSet, test: np.ndarray, target: dict[str, float]) -> list[Measure]:
    """Mean and sd of the utility over every model of the bank (same recipe, other training sets): the
    spread a single target's number hides. Model 0's values are the target's, already measured."""
    idx = windows.windows_of(test)
    per_model = [target] + [mean_metrics(per_recording(windows, test, predict(m.model, windows, idx), idx))
                            for m in models[1:]]  # the model metrics only: no naive baseline per model
    out = [Measure(schema.UTILITY_BANK, "n_models", float(len(per_model)))]
    for m in ("ate", "ate_euclidean", "rte", "vel_rmse"):
        vals = np.array([u[m] for u in per_model], dtype=np.float64)
        out += [Measure(schema.UTILITY_BANK, m, float(vals.mean()), "m" if m != "vel_rmse" else "m/s"),
                Measure(schema.UTILITY_BANK, f"{m}_sd", float(vals.std(ddof=1)) if len(vals) > 1 else float("nan"))]
    return out


def clipping_measures(models: list[TrainedModel]) -> list[Measure]:
    """How much per-row clipping shortened the bank's training steps (targets.train.clip_summary per
    epoch): per model the fraction of all rows clipped over the run and the median norm / C in the
    first and last epoch, then their mean and sd over the bank. Nothing for a defense that clips no
    rows (no model's history has the keys)."""
    if not models or any("clipped_frac" not in m.history[0] for m in models):
        return []
    rows = np.array([[e["clip_rows"] for e in m.history] for m in models])  # (K, epochs)
    frac = np.array([[e["clipped_frac"] for e in m.history] for m in models])  # (K, epochs)
    per_model = {"clipped_frac": np.nansum(rows * frac, axis=1) / rows.sum(axis=1),  # (K,)
                 "ratio_first": np.array([m.history[0]["clip_ratio_median"] for m in models]),
                 "ratio_last": np.array([m.history[-1]["clip_ratio_median"] for m in models])}
    out = [Measure(schema.CLIPPING, "n_models", float(len(models))),
           Measure(schema.CLIPPING, "rows", float(rows.sum(axis=1).mean()))]
    for key, vals in per_model.items():
        vals = vals[np.isfinite(vals)]  # a model whose epoch sampled no row has no median there
        out += [Measure(schema.CLIPPING, key, float(vals.mean()) if len(vals) else float("nan")),
                Measure(schema.CLIPPING, f"{key}_sd", float(vals.std(ddof=1)) if len(vals) > 1 else float("nan"))]
    return out


def claim_measures(defense: Defense) -> list[Measure]:
    """The defense's claim as data: its guarantee's fields and its per-step epsilon."""
    g = defense.guarantee()
    return ([Measure(schema.GUARANTEE, k, getattr(g, k)) for k in GUARANTEE_FIELDS]
            + [Measure(schema.GUARANTEE, "per_step_epsilon", defense.per_step_claim())]
            + [Measure(schema.GUARANTEE, f"epsilon_{name}", v) for name, v in g.readings]
            + [Measure(schema.GUARANTEE, f"step_epsilon_{name}", v) for name, v in g.step_readings])


def plan_measures(cfg: AuditConfig, target: TrainedModel, train_idx: np.ndarray, n_test: int) -> list[Measure]:
    """What the target is and how it is (or was to be) trained: model size, windows, steps, units."""
    n_params = count_parameters(target.model)
    return [Measure(schema.RUN, "model", f"{cfg.model.variant} ({n_params / 1e6:.2f}M)"),
            Measure(schema.RUN, "n_params", n_params), Measure(schema.RUN, "n_models", cfg.bank.n_models),
            Measure(schema.RUN, "n_train_windows", len(train_idx)),
            Measure(schema.RUN, "n_test_recordings", n_test),
            Measure(schema.RUN, "steps", target.plan.steps),
            Measure(schema.RUN, "plan_unit", target.plan.unit),  # what the next two count
            Measure(schema.RUN, "plan_units", target.plan.dataset_size),
            Measure(schema.RUN, "plan_units_per_step", target.plan.batch_size)]


def sampling_measures(target: TrainedModel) -> list[Measure]:
    """Whether the target trained as planned: the steps it ran against `plan.steps`, the rate at
    which its sampler drew each unit against `plan.sample_rate`, with the two-sided exact binomial
    test of that rate, and the spread of its batch sizes against Poisson's. Both tests run where the
    draws should be independent coins: where the sampler is Poisson (windows or units) *or the claim
    says it is* (`Guarantee.sampler`), so that shuffled batches accounted as Poisson are tested as
    Poisson, and fail the spread test: a shuffle's batch sizes are fixed, Poisson's vary with variance
    N q (1 - q). The spread test is Pearson's: X = sum_t (b_t - N q)^2 / (N q (1 - q)) is chi-square
    with T degrees of freedom under the claim, and `inclusion_dispersion_p` is its two-sided p-value
    (too little spread, or too much). Nothing for a model trained before the history recorded them."""
    h = target.history
    if not h or any("steps" not in e for e in h):
        return []
    steps, drawn = sum(int(e["steps"]) for e in h), sum(int(e["sampled"]) for e in h)
    n, q = target.plan.dataset_size, target.plan.sample_rate
    trials = n * steps
    d = target.defense
    poisson = d.unit_sampling() is not None or d.sampler == "poisson" or d.guarantee().sampler == "poisson"
    p = float(stats.binomtest(drawn, trials, q).pvalue) if poisson and trials else None
    spread = None
    if poisson and steps and 0 < q < 1 and all("sampled_sq" in e for e in h):
        sq = sum(int(e["sampled_sq"]) for e in h)
        x = (sq - 2 * n * q * drawn + steps * (n * q) ** 2) / (n * q * (1 - q))  # sum_t (b_t - Nq)^2 / var
        # two-sided: a shuffle's fixed batches give too little spread, and its short or empty batches at the
        # end of an epoch (the plan's steps do not divide the data) too much; Poisson at q gives neither
        spread = float(min(1.0, 2 * min(stats.chi2.cdf(x, steps), stats.chi2.sf(x, steps))))
    return [Measure(schema.RUN, "steps_run", float(steps)),
            Measure(schema.RUN, "inclusion_rate", drawn / trials if trials else float("nan")),
            Measure(schema.RUN, "inclusion_p", p),
            Measure(schema.RUN, "inclusion_dispersion_p", spread)]


def run_defense(cfg: AuditConfig, name: str, eps: float | None, seed: int, windows: WindowSet, *,
                cache: Cache, backend: Backend = LOCAL) -> tuple[list[Row], dict[str, Any]]:
    """Train the bank under one (defense, eps) with run seed `seed`, measure utility, run the attacks.

    Returns the result rows and the arrays the plots need (ROC curves, sample trajectories). A
    training that diverges is a result, not a crash: a bank that diverges gives the row of
    `diverged_bank`; an attack's own model that diverges leaves that family's columns empty and says so.
    """
    start = time.perf_counter()
    splits = job_splits(cfg, windows, seed)
    val_idx = windows.windows_of(splits.val)
    val_idx = val_idx[:: max(1, len(val_idx) // cfg.run.max_val_windows)]
    recipe = recipe_of(cfg, name, eps, seed)
    label = f"{name} eps={eps} seed {seed}" if eps is not None else f"{name} seed {seed}"
    status.info("[%s] bank: %d models", label, cfg.bank.n_models)
    try:
        models = train_bank(recipe, windows, splits, val_idx, cfg=cfg.bank, cache=cache, backend=backend)
    except TrainingDiverged as exc:
        status.info("[%s] training diverged: %s", label, exc.where)
        bank_s = time.perf_counter() - start  # the bank's time until it diverged
        out = diverged_bank(cfg, recipe, windows, splits, exc, label)
        out += [Measure(schema.RUN, schema.phase_metric("bank"), bank_s, "s"),
                Measure(*schema.WALL_S, time.perf_counter() - start, "s")]
        return [m.row(defense=name, eps_target=eps, seed=seed) for m in out], {}
    phases = {"bank": time.perf_counter() - start}  # phase -> wall seconds of this row (the breakdown)
    status.info("[%s] bank done in %.0f s (%d from cache)", label, phases["bank"], sum(m.from_cache for m in models))
    bank = Bank(recipe=recipe, windows=windows, splits=splits, val_idx=val_idx, models=models, cache=cache,
                backend=backend)
    target, train_idx = bank.target, bank.train_idx
    utility = evaluate_utility(target.model, windows, splits.test,
                               train_speed=mean_speed(windows.target[train_idx]))
    out = [Measure(schema.UTILITY, m, utility["model"][m], "m" if m != "scale_consistency" else None)
           for m in METRICS]
    out += [Measure(schema.UTILITY_NAIVE, m, utility["naive"][m]) for m in METRICS]
    out += bank_utility(models, windows, splits.test, utility["model"])
    out += clipping_measures(models)
    out += claim_measures(target.defense)
    arrays: dict[str, Any] = {schema.ARRAY_TRAJECTORY: utility["example"]}
    phases["utility"] = time.perf_counter() - start - sum(phases.values())
    diverged = []
    for family in (f for f in ATTACK_FAMILIES if f in cfg.run.attacks):  # the families' fixed order
        entry = FAMILIES[family]
        began = time.perf_counter()
        status.info("[%s] %s ...", label, family)
        try:
            found = entry.run(bank, getattr(cfg, entry.section))
        except TrainingDiverged as exc:  # an attack's own model (the one-run audit's): the rest still stands
            status.info("[%s] %s: training diverged: %s", label, family, exc.where)
            diverged.append(f"{family}: {exc.where}")
            continue
        phases[family] = time.perf_counter() - began
        status.info("[%s] %s done in %.0f s", label, family, phases[family])
        out += found.measures
        arrays.update(found.arrays)
    out += [Measure(schema.RUN, schema.phase_metric(p), v, "s") for p, v in phases.items()]
    out.append(Measure(schema.RUN, schema.phase_metric("target_training"), target.train_s, "s"))
    out += plan_measures(cfg, target, train_idx, len(splits.test))
    out += sampling_measures(target)
    out += [Measure(schema.RUN, "final_train_loss", target.history[-1]["train_loss"]),
            Measure(schema.RUN, "final_val_loss", target.history[-1]["val_loss"]),
            Measure(schema.RUN, "models_from_cache", float(sum(m.from_cache for m in models))),
            Measure(*schema.WALL_S, time.perf_counter() - start, "s")]
    out += [Measure(*schema.DIVERGED, "; ".join(diverged))] if diverged else []
    return [m.row(defense=name, eps_target=eps, seed=seed) for m in out], arrays


def diverged_bank(cfg: AuditConfig, recipe: Recipe, windows: WindowSet, splits: Splits, exc: TrainingDiverged,
                  label: str) -> list[Measure]:
    """The row of a job whose bank diverged: where it diverged, the claim, the plan, and what the
    families can measure on the untrained target (the step audit, at the initial weights). No
    utility and no attack: there is no trained model to measure."""
    target = initial_target(recipe, windows, splits)
    train_idx = windows.windows_of(splits.members(0))
    out = [*claim_measures(target.defense), *plan_measures(cfg, target, train_idx, len(splits.test))]
    ran = []
    for family in (f for f in ATTACK_FAMILIES if f in cfg.run.attacks):
        entry = FAMILIES[family]
        if entry.untrained is not None:
            status.info("[%s] %s on the initial weights ...", label, family)
            began = time.perf_counter()
            out += entry.untrained(target, recipe, windows, train_idx, getattr(cfg, entry.section)).measures
            out.append(Measure(schema.RUN, schema.phase_metric(family), time.perf_counter() - began, "s"))
            ran.append(family)
    note = f"; {', '.join(ran)} on the initial weights" if ran else ""
    return [Measure(*schema.DIVERGED, exc.where + note), *out]
