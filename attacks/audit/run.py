"""The two audits (docs/audits.md sections 3 and 4), run on a trained target and its recipe;
`run_family` is the family's entry point.

- Step level (attacks/audit/step.py): a fresh defense object of the recipe (the target's plan and
  settings; warmed up on canary-free batches by the game, not loaded from the target's state) plays
  the canary game on per-sample gradients of real training windows, taken at the target's final
  weights. eps_LB is compared with `per_step_claim()`.
- One run (Steinke, Nasr, Jagielski 2023; attacks/audit/one_run.py): m canaries, each inserted with
  probability 1/2 into the training of one extra model trained by the one training function under
  the defense -- Dirac gradient canaries (`whitebox`, attacks/audit/whitebox.py, the default) or
  input-space windows scored by minus their loss (`blackbox`, attacks/audit/blackbox.py); the guess
  counts are chosen on a held-out half (attacks.audit.one_run.best_one_run_guesses). eps_LB is
  compared with that model's claimed whole-run epsilon (its dataset includes the inserted canaries).
  `ONE_RUN` is the registry of the two kinds, each a file named after its key.
Departure: the one-run audit trains its own model (the canaries would otherwise change the target
that the other attacks see); it shares the target's recipe but is not the target.
"""
from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from attacks.audit.blackbox import black_box_one_run
from attacks.audit.bounds import verdict
from attacks.audit.fdp import fdp_eps_lb, max_certifiable_fdp
from attacks.audit.llr import simulate_scores
from attacks.audit.one_run import (
    OneRunAudit,
    best_one_run_guesses,
    best_score_and_guesses,
    one_run_p_value,
    plan_fractions,
    planned_one_run,
)
from attacks.audit.power import one_run_power
from attacks.audit.step import StepAuditConfig, audit_step
from attacks.audit.whitebox import white_box_one_run
from attacks.bank import Bank, FamilyResult, Recipe
from core import schema
from core.cache import Cache
from core.config import Config, require
from core.device import model_device
from core.errors import TrainingDiverged
from core.results import Measure
from core.seeds import np_rng, torch_gen
from targets.data.windows import WindowSet
from targets.grads import group_means, per_sample_gradients
from targets.train import TrainedModel, make_plan
from targets.units import draw_unit_windows, unit_ids, unit_members

log = logging.getLogger(__name__)

ONE_RUN_KINDS = ("whitebox", "blackbox")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AuditRunConfig(Config):
    """step: the step-level game; pool: training windows whose per-sample gradients feed it;
    onerun_canaries: m of the one-run audit (0 disables it); onerun_canaries_low_rank: m where the
    release is low-rank (its canaries need distinct rows and columns, so fewer fit); onerun:
    "whitebox" (Dirac gradient canaries, the default) or "blackbox" (input-space canaries scored by
    loss); whitebox_norm: the gradient canaries' norm (None: chosen per defense,
    attacks/audit/whitebox.py); plan_sims: runs of the claimed mechanism simulated to plan the
    one-run guess counts (attacks/audit/one_run.py)."""

    step: StepAuditConfig = dataclasses.field(default_factory=StepAuditConfig)
    pool: int = 256
    onerun_canaries: int = 5000
    onerun_canaries_low_rank: int = 500
    onerun: str = "whitebox"
    whitebox_norm: float | None = None
    beta: float = 0.05
    power_sims: int = 40  # simulations behind the one-run verdict's power (attacks/audit/power.py)
    plan_sims: int = 4

    def validate(self) -> None:
        require(self.pool >= 2, self, "pool", self.pool, "must be >= 2")
        require(self.onerun in ONE_RUN_KINDS, self, "onerun", self.onerun, f"one of {ONE_RUN_KINDS}")
        ok = self.whitebox_norm is None or self.whitebox_norm > 0
        require(ok, self, "whitebox_norm", self.whitebox_norm, "must be > 0 or null")
        require(self.onerun_canaries == 0 or self.onerun_canaries >= 10, self, "onerun_canaries",
                self.onerun_canaries, "0 (off) or >= 10")
        require(self.onerun_canaries_low_rank >= 10, self, "onerun_canaries_low_rank",
                self.onerun_canaries_low_rank, "must be >= 10")
        require(self.plan_sims >= 1, self, "plan_sims", self.plan_sims, "must be >= 1")
        require(0 < self.beta < 1, self, "beta", self.beta, "must be in (0, 1)")
        require(self.power_sims >= 1, self, "power_sims", self.power_sims, "must be >= 1")


def step_audit(target: TrainedModel, recipe: Recipe, windows: WindowSet, train_idx: np.ndarray,
               cfg: AuditRunConfig) -> dict[str, float | str | None]:
    """Step-level eps_LB of the recipe's defense in the trained target's final state, at its final
    weights, on per-sample gradients of its own training windows."""
    target.model.eval()
    pool = gradient_pool(target, windows, train_idx, cfg.pool, seed=recipe.seed)
    defense = recipe.build_defense(target.plan)
    defense.load_state_dict(target.defense.state_dict())  # the target's own thresholds / estimates
    n_pool = next(iter(pool.values())).shape[0]
    step = dataclasses.replace(cfg.step, batch_size=min(cfg.step.batch_size or target.plan.batch_size,
                                                        n_pool // 2))
    res = audit_step(defense, pool, config=step, generator=torch_gen(recipe.seed, "audit", "step"))
    # the verdict against each other reading of the per-step claim (a paper's literal accounting):
    # `violated` needs no power; short of it, no power was simulated for that reading, so `inconclusive`
    readings = {f"verdict_{name}": verdict(res.eps_lb, eps, res.max_certifiable, power=None)
                for name, eps in defense.guarantee().step_readings}
    return {"eps_lb": res.eps_lb, "eps_lb_gdp": res.eps_lb_gdp, "mu_lb": res.mu_lb,
            "gdp_normal_p": res.gdp_normal_p, "gdp_equal_var_p": res.gdp_equal_var_p,
            "eps_claimed": res.eps_claimed, "verdict": res.verdict, "max_certifiable": res.max_certifiable,
            "p_claim": res.p_claim, "power": res.power,
            "fp": res.fp, "n_neg": res.n_neg, "fn": res.fn, "n_pos": res.n_pos, "n_trials": res.n_trials,
            "n_pilot": res.n_pilot, "fast": float(res.fast), "canary_norm": res.canary_norm,
            "statistic": res.statistic, "canary_shape": res.canary_shape, "form_p": res.form_p, **readings}


def gradient_pool(target: TrainedModel, windows: WindowSet, train_idx: np.ndarray, size: int, *,
                  seed: int) -> dict[str, torch.Tensor]:
    """Per-sample gradients {name: (P, *shape)} of up to `size` training windows at the target's
    weights; for a defense planned in units, one row per unit instead (the mean over at most
    windows_per_unit of its windows, as in training), so the canary is a whole unit's contribution."""
    rng = np_rng(seed, "audit", "step", "pool")
    sampling = target.defense.unit_sampling()
    if sampling is None or target.plan.unit == "window":
        idx = np.sort(rng.choice(train_idx, size=min(size, len(train_idx)), replace=False))
        groups = None
    else:
        units = unit_ids(windows, train_idx, sampling.unit)  # (n,) in 0..U-1
        n_units = int(units.max()) + 1
        chosen = np.sort(rng.choice(n_units, size=min(size, n_units), replace=False))
        members = unit_members(units)
        pos, groups = draw_unit_windows(members, chosen, sampling.windows_per_unit,
                                        torch_gen(seed, "audit", "step", "units"))
        idx = train_idx[pos]
    x, y = windows.batch(idx)
    device = model_device(target.model)
    _, pool = per_sample_gradients(target.model, x.to(device), y.to(device), None)
    pool = {k: g.cpu() for k, g in pool.items()}  # the audit's draws run on the CPU (docs/architecture.md section 8)
    if groups is None:
        return pool
    return group_means(pool, torch.from_numpy(groups), int(groups.max()) + 1)  # (W, *s) -> (P, *s)


def one_run_audit(recipe: Recipe, windows: WindowSet, train_idx: np.ndarray, val_idx: np.ndarray,
                  heldout_idx: np.ndarray, cfg: AuditRunConfig, *, cache: Cache) -> dict[str, float | str | None]:
    """Train one model with m randomly included input-space canaries and bound eps from their losses."""
    out = black_box_one_run(recipe, windows, train_idx, val_idx, heldout_idx, m=cfg.onerun_canaries,
                            cache=cache)
    res = best_one_run_guesses(out.scores, out.included, delta=recipe.delta, beta=cfg.beta)
    summary = _summary(res, len(out.scores), out.included, out.claim, out.val_loss, recipe.delta, cfg)
    return {**summary, "kind": "blackbox"}


def _summary(res: OneRunAudit, m: int, included: np.ndarray, proven: float | None, val_loss: float, delta: float,
             cfg: AuditRunConfig) -> dict:
    h = res.primary
    planned = res.planned.fractions if res.planned is not None else None
    p_claim = None if proven is None else one_run_p_value(m=h.m, r=h.r, v=h.v, eps=proven, delta=delta)
    power = None if proven is None else one_run_power(claim=proven, delta=delta, m=m, beta=cfg.beta,
                                                      sims=cfg.power_sims, seed=0, fractions=planned)
    mu_fdp, eps_fdp = fdp_eps_lb(m=h.m, r=h.r, v=h.v, delta=delta, beta=h.beta) if h.r else (0.0, 0.0)
    return {"eps_lb": res.eps_lb, "eps_claimed": proven, "p_claim": p_claim, "power": power,
            "verdict": verdict(res.eps_lb, proven, h.max_certifiable, power=power),
            "eps_lb_fdp": eps_fdp, "mu_lb_fdp": mu_fdp,
            "max_certifiable_fdp": max_certifiable_fdp(m=h.m, delta=delta, beta=h.beta),
            "eps_lb_bonferroni": res.bonferroni.eps_lb, "max_certifiable": h.max_certifiable,
            "m": m, "r": h.r, "v": h.v, "k_plus": h.k_plus, "k_minus": h.k_minus, "guesses": h.method,
            "canaries_included": int(included.sum()), "audit_model_val_loss": val_loss}


def white_box_audit(recipe: Recipe, windows: WindowSet, train_idx: np.ndarray, val_idx: np.ndarray,
                    heldout_idx: np.ndarray, cfg: AuditRunConfig, *, cache: Cache) -> dict[str, float | str | None]:
    """Train one model with m Dirac gradient canaries and bound eps from their recorded releases: by
    the likelihood ratio of the claimed mechanism at planned guess counts where the defense declares
    one, else by the summed release with guesses chosen on a held-out half."""
    plan = make_plan(recipe.train_cfg, n_train=len(train_idx), eps=recipe.eps, delta=recipe.delta)
    low_rank = recipe.build_defense(plan).subspace_rank() is not None
    m = cfg.onerun_canaries_low_rank if low_rank else cfg.onerun_canaries
    out = white_box_one_run(recipe, windows, train_idx, val_idx, m=m, norm=cfg.whitebox_norm,
                            train_cfg=recipe.train_cfg, cache=cache)
    if out.llr is not None:
        rng = np_rng(recipe.seed, "audit", "onerun", "plan")  # the claim's simulations, blind to the run
        simulated = [simulate_scores(out.mechanism, out.mu, m, rng) for _ in range(cfg.plan_sims)]
        fractions = plan_fractions(simulated, delta=recipe.delta, beta=cfg.beta)
        score, res = "llr", planned_one_run(out.llr, out.included, fractions, delta=recipe.delta, beta=cfg.beta)
    else:
        score, res = best_score_and_guesses({"signed": out.scores, "abs": np.abs(out.scores)}, out.included,
                                            delta=recipe.delta, beta=cfg.beta)
    # the verdict against each other reading of the whole-run claim: `violated` needs no power; short
    # of it, no power was simulated for that reading, so `inconclusive`
    readings = {f"verdict_{name}": verdict(res.eps_lb, eps, res.primary.max_certifiable, power=None)
                for name, eps in out.readings}
    return {**_summary(res, m, out.included, out.claim, out.val_loss, recipe.delta, cfg), "canary_norm": out.norm,
            "kind": "whitebox", "score": score, **readings}


ONE_RUN = {"whitebox": white_box_audit, "blackbox": one_run_audit}


def step_family(target: TrainedModel, recipe: Recipe, windows: WindowSet, train_idx: np.ndarray,
                cfg: AuditRunConfig) -> FamilyResult:
    """The step audit alone ('audit.step'), on any state of the target: all that runs when the bank
    diverged, on the target's initial weights (a DP claim holds at every weights)."""
    began = time.perf_counter()
    out = [Measure(schema.AUDIT_STEP, k, v) for k, v in step_audit(target, recipe, windows, train_idx, cfg).items()]
    out.append(Measure(schema.AUDIT_STEP, "wall_s", time.perf_counter() - began, "s"))
    return FamilyResult(out)


def run_family(bank: Bank, cfg: AuditRunConfig) -> FamilyResult:
    """The step audit ('audit.step') and, unless disabled, the one-run audit ('audit.onerun'). The
    one-run audit trains a model of its own; when that training diverges, the step audit still
    stands and the one-run audit reports where it diverged (`audit.onerun/diverged`)."""
    out = step_family(bank.target, bank.recipe, bank.windows, bank.train_idx, cfg).measures
    if cfg.onerun_canaries:
        began = time.perf_counter()
        heldout = bank.windows.windows_of(bank.splits.test)
        try:
            found = ONE_RUN[cfg.onerun](bank.recipe, bank.windows, bank.train_idx, bank.val_idx, heldout, cfg,
                                        cache=bank.cache)
        except TrainingDiverged as exc:
            log.info("one-run audit: its model diverged: %s", exc.where)
            found = {schema.ONERUN_DIVERGED[1]: exc.where}
        out += [Measure(schema.AUDIT_ONERUN, k, v) for k, v in found.items()]
        out.append(Measure(schema.AUDIT_ONERUN, "wall_s", time.perf_counter() - began, "s"))
    return FamilyResult(out)
