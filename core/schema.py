"""The one schema of result keys, imported by the producers and by reports/.

A result is a `core.results.Row`: one number, named by a *component* (what produced it) and a
*metric*. The components below are the only spellings, and the (component, metric) pairs read
outside their producer are named here once. The table's columns are pivots of such pairs: each is
one record of the column catalogue, `reports/columns.py`, which producers never import
(docs/architecture.md section 4 says how to add a column).
"""
from __future__ import annotations

# -- components: who produced a row ----------------------------------------------------------------
UTILITY = "utility"  # the target's utility on held-out recordings
UTILITY_NAIVE = "utility.naive"  # the constant-speed baseline on the same recordings
UTILITY_BANK = "utility.bank"  # mean and sd of the utility over every model of the bank
CLIPPING = "clipping"  # how much per-row clipping shortened the bank's steps (mean and sd over the bank)
GUARANTEE = "guarantee"  # the defense's claim, as data
RUN = "run"  # bookkeeping of one job: model size, steps, wall time, cache use
MIA_BEST = "mia.best"  # the headline membership attack of a row
MIA_SEEDS = "mia.seeds"  # the headline attack's recording scores pooled over a row's seeds
MEMORISATION = "memorisation"  # the target's loss on its training recordings against others' (attacks/mia)
GIA = "gia"  # family-level gradient-inversion numbers (chance level)
GIA_BEST = "gia.best"  # the headline gradient-inversion attack of a row
TRA = "tra"  # trajectory recovery headline numbers
TRA_DETAIL = "tra.detail"  # every trajectory-recovery scalar
TRA_SEEDS = "tra.seeds"  # the calibrated trajectory scores pooled over a row's seeds
AUDIT_STEP = "audit.step"  # the step-level audit
AUDIT_ONERUN = "audit.onerun"  # the one-run audit
TUNING = "tuning"  # public-data tuning of the job's defense (pipeline/tune.py)
TUNING_TRIAL = "tuning.trial"  # one search trial: metrics "<i>.setting" (text), "<i>.val_ate", "<i>.failed"


def mia_component(attack: str, scope: str, level: str) -> str:
    """One membership attack's numbers: scope "target" or "pooled", level "window" or "recording"."""
    return f"mia.{attack}.{scope}.{level}"


def gia_component(attack: str, checkpoint: str, batch_size: int = 1) -> str:
    """One gradient-inversion attack's scores at a checkpoint ("early" or "final") and batch size."""
    return f"gia.{attack}.{checkpoint}" + ("" if batch_size == 1 else f".b{batch_size}")


def phase_metric(phase: str) -> str:
    """The RUN metric holding one phase's wall seconds: bank, utility, each family, target_training
    (when the target was trained, possibly in an earlier run), audit.step / audit.onerun."""
    return f"time_{phase}_s"


# -- (component, metric) pairs read outside their producer --------------------------------------------
JOB_FROM_CACHE = (RUN, "job_from_cache")
WALL_S = (RUN, "wall_s")
DIVERGED = (RUN, "diverged")  # text: which model's training diverged, and where (the job still reports)
STEP_CLAIM = (AUDIT_STEP, "eps_claimed")
STEP_BOUND = (AUDIT_STEP, "eps_lb")
ONERUN_CLAIM = (AUDIT_ONERUN, "eps_claimed")
ONERUN_BOUND = (AUDIT_ONERUN, "eps_lb")
ONERUN_DIVERGED = (AUDIT_ONERUN, "diverged")  # text: where the one-run audit's own model diverged
ATE = (UTILITY_BANK, "ate")
ATE_SD = (UTILITY_BANK, "ate_sd")
ATE_NAIVE = (UTILITY_NAIVE, "ate")  # the constant-speed baseline
MIA_AUC = (MIA_BEST, "auc")
MIA_AUC_LO = (MIA_BEST, "auc_lo")
MIA_AUC_HI = (MIA_BEST, "auc_hi")
PRIVACY_UNIT = (GUARANTEE, "privacy_unit")
TUNED = (TUNING, "tuned")  # text: the chosen setting ("C=4, lr=0.01"), or "untuned"


def trial_metric(i: int, what: str) -> str:
    """A search trial's row metric: what is "setting", "val_ate" or "failed"."""
    return f"{i}.{what}"

# -- plot arrays of one row (arrays.pt) ----------------------------------------------------------------
ARRAY_ROC = "roc"  # {(attack, level): (fpr, tpr)}
ARRAY_GIA = "gia_example"  # {"x_hat": (6, T), "x": (6, T)}
ARRAY_TRAJECTORY = "trajectory"  # a held-out recording: truth, prediction, naive
ARRAY_TRA = "tra_example"  # a recovered segment with its gaps
ARRAY_TRA_SCORES = "tra_scores"  # per segment: calibrated score, member flag, subject, target game
ARRAY_MIA_SCORES = "mia_scores"  # per (target, recording): member flag, subject, every attack's score

# the guarantee kinds a defense reports (defenses/base.py, Guarantee.kind)
PROVEN = "(eps,delta)-DP"  # a proven claim
CLAIMED = "claimed (unproven)"  # a claim without a proof that holds for this training
NO_GUARANTEE = "none"  # no claim at all
