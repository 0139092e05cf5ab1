"""The one schema of result keys and table columns, imported by the producers and by reports/.

A result is a `core.results.Row`: one number, named by a *component* (what produced it) and a
*metric*. The components below are the only spellings; the table's columns are pivots of
(component, metric) pairs listed in `SOURCES`, and the plots and the CI gate read the same names.
docs/architecture.md section 4 says how to add a column.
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
GIA = "gia"  # family-level gradient-inversion numbers (chance level)
GIA_BEST = "gia.best"  # the headline gradient-inversion attack of a row
TRA = "tra"  # trajectory recovery headline numbers
TRA_DETAIL = "tra.detail"  # every trajectory-recovery scalar
AUDIT_STEP = "audit.step"  # the step-level audit
AUDIT_ONERUN = "audit.onerun"  # the one-run audit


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
ATE = (UTILITY_BANK, "ate")
ATE_SD = (UTILITY_BANK, "ate_sd")
ATE_NAIVE = (UTILITY_NAIVE, "ate")  # the constant-speed baseline
MIA_AUC = (MIA_BEST, "auc")
MIA_AUC_LO = (MIA_BEST, "auc_lo")
MIA_AUC_HI = (MIA_BEST, "auc_hi")
PRIVACY_UNIT = (GUARANTEE, "privacy_unit")

# -- plot arrays of one row (arrays.pt) ----------------------------------------------------------------
ARRAY_ROC = "roc"  # {(attack, level): (fpr, tpr)}
ARRAY_GIA = "gia_example"  # {"x_hat": (6, T), "x": (6, T)}
ARRAY_TRAJECTORY = "trajectory"  # a held-out recording: truth, prediction, naive
ARRAY_TRA = "tra_example"  # a recovered segment with its gaps

# -- the table -----------------------------------------------------------------------------------------
KEYS = ("defense", "eps_target")
SOURCES: dict[str, tuple[str, str]] = {
    "delta": (GUARANTEE, "delta"),
    "guarantee": (GUARANTEE, "kind"),
    "privacy_unit": PRIVACY_UNIT,
    "eps_claimed": (GUARANTEE, "epsilon"),
    "eps_step_claimed": STEP_CLAIM,
    "eps_lb_onerun": ONERUN_BOUND,
    "eps_lb_onerun_max": (AUDIT_ONERUN, "max_certifiable"),
    "eps_lb_step": STEP_BOUND,
    "eps_lb_step_max": (AUDIT_STEP, "max_certifiable"),
    "eps_lb_step_gdp": (AUDIT_STEP, "eps_lb_gdp"),
    "verdict_onerun": (AUDIT_ONERUN, "verdict"),
    "verdict_step": (AUDIT_STEP, "verdict"),
    "mia_attack": (MIA_BEST, "attack"),
    "mia_success": (MIA_BEST, "success"),
    "mia_success_lo": (MIA_BEST, "success_lo"),
    "mia_success_hi": (MIA_BEST, "success_hi"),
    "mia_auc": MIA_AUC,
    "mia_auc_lo": MIA_AUC_LO,
    "mia_auc_hi": MIA_AUC_HI,
    "mia_tpr_1pct": (MIA_BEST, "tpr_1pct"),
    "mia_tpr_1pct_lo": (MIA_BEST, "tpr_1pct_lo"),
    "mia_tpr_1pct_hi": (MIA_BEST, "tpr_1pct_hi"),
    "mia_tpr_01pct": (MIA_BEST, "tpr_01pct"),
    "mia_fpr_min": (MIA_BEST, "fpr_min"),
    "mia_nonmembers": (MIA_BEST, "n_nonmembers"),
    "mia_nonmember_recordings": (MIA_BEST, "n_nonmember_recordings"),
    "gia_attack": (GIA_BEST, "attack"),
    "gia_similarity": (GIA_BEST, "similarity"),
    "gia_success": (GIA_BEST, "success"),
    "gia_success_lo": (GIA_BEST, "success_lo"),
    "gia_success_hi": (GIA_BEST, "success_hi"),
    "gia_n": (GIA_BEST, "n"),
    "tra_success": (TRA, "success"),
    "tra_success_lo": (TRA, "success_lo"),
    "tra_success_hi": (TRA, "success_hi"),
    "tra_advantage": (TRA, "advantage"),
    "tra_advantage_lo": (TRA, "advantage_lo"),
    "tra_advantage_hi": (TRA, "advantage_hi"),
    "tra_n": (TRA, "n_pairs"),
    "tra_p": (TRA, "p"),
    "ate": ATE,
    "ate_sd": ATE_SD,
    "ate_euclid": (UTILITY_BANK, "ate_euclidean"),
    "rte": (UTILITY, "rte"),
    "vel_rmse": (UTILITY, "vel_rmse"),
    "ate_naive": ATE_NAIVE,
    "clipped_frac": (CLIPPING, "clipped_frac"),
    "clipped_frac_sd": (CLIPPING, "clipped_frac_sd"),
    "clip_ratio_first": (CLIPPING, "ratio_first"),
    "clip_ratio": (CLIPPING, "ratio_last"),
    "clip_ratio_sd": (CLIPPING, "ratio_last_sd"),
    "clip_rows": (CLIPPING, "rows"),
    "model": (RUN, "model"),
    "wall_s": WALL_S,
    "diverged": DIVERGED,
}
COLUMNS = ["defense", "eps_target", "delta", "guarantee", "privacy_unit", "eps_claimed", "eps_step_claimed",
           "eps_lb_onerun", "eps_lb_onerun_max", "eps_lb_step", "eps_lb_step_max", "eps_lb_step_gdp",
           "verdict_onerun", "verdict_step", "mia_attack", "mia_success", "mia_success_lo", "mia_success_hi",
           "mia_auc", "mia_auc_lo", "mia_auc_hi", "mia_tpr_1pct", "mia_tpr_1pct_lo", "mia_tpr_1pct_hi",
           "mia_tpr_01pct", "mia_fpr_min", "mia_nonmembers", "mia_nonmember_recordings", "gia_attack",
           "gia_similarity", "gia_success", "gia_success_lo", "gia_success_hi", "gia_n", "tra_success",
           "tra_success_lo", "tra_success_hi", "tra_advantage", "tra_advantage_lo", "tra_advantage_hi", "tra_n",
           "tra_p", "ate", "ate_sd", "ate_euclid", "rte", "vel_rmse", "seeds", "wall_s", "ate_naive", "clipped_frac",
           "clipped_frac_sd", "clip_ratio_first", "clip_ratio", "clip_ratio_sd", "clip_rows", "model", "diverged"]
FRACTIONS = {"mia_success", "mia_success_lo", "mia_success_hi", "mia_tpr_1pct", "mia_tpr_1pct_lo",
             "mia_tpr_1pct_hi", "mia_tpr_01pct", "mia_fpr_min", "gia_success", "gia_success_lo", "gia_success_hi",
             "tra_success", "tra_success_lo", "tra_success_hi", "tra_advantage", "tra_advantage_lo",
             "tra_advantage_hi", "clipped_frac", "clipped_frac_sd"}
# the Markdown and LaTeX summary tables' columns, in order (table.csv has every column of COLUMNS)
SUMMARY = ["defense", "eps_target", "guarantee", "eps_claimed", "eps_step_claimed", "eps_lb_step",
           "eps_lb_step_max", "eps_lb_step_gdp", "verdict_step", "eps_lb_onerun", "eps_lb_onerun_max",
           "verdict_onerun", "mia_attack", "mia_success", "mia_auc", "mia_tpr_1pct", "mia_fpr_min",
           "mia_nonmembers", "mia_nonmember_recordings", "gia_attack", "gia_similarity", "gia_success", "gia_n",
           "tra_success", "tra_advantage", "tra_p", "tra_n", "ate", "ate_sd", "ate_euclid", "ate_naive", "rte",
           "vel_rmse", "clipped_frac", "clip_ratio", "model", "diverged"]
# settings and ceilings, not measurements: no spread shown
NO_STD = {"eps_target", "eps_claimed", "eps_step_claimed", "eps_lb_step_max", "eps_lb_onerun_max", "wall_s",
          "mia_fpr_min", "mia_nonmembers", "mia_nonmember_recordings", "gia_n", "tra_n", "clip_rows"}
# the columns of the one-line status the CLI prints as each job finishes; a bound comes with its
# ceiling and a rate with its sample size, as in the tables
STATUS = ["privacy_unit", "eps_lb_step", "verdict_step", "eps_lb_onerun", "verdict_onerun", "mia_auc",
          "gia_success", "tra_advantage", "tra_p", "ate", "clipped_frac", "wall_s", "diverged"]
CEILINGS = {"eps_lb_step": "eps_lb_step_max", "eps_lb_onerun": "eps_lb_onerun_max"}
SAMPLE_SIZES = {"mia_auc": ("mia_nonmembers", "non-member scores"), "gia_success": ("gia_n", "windows"),
                "tra_advantage": ("tra_n", "pairs"), "clipped_frac": ("clip_rows", "rows per model")}
# 95% intervals shown next to a column in the Markdown and LaTeX tables
INTERVALS = {"mia_success": ("mia_success_lo", "mia_success_hi"), "mia_auc": ("mia_auc_lo", "mia_auc_hi"),
             "mia_tpr_1pct": ("mia_tpr_1pct_lo", "mia_tpr_1pct_hi"),
             "gia_success": ("gia_success_lo", "gia_success_hi"),
             "tra_success": ("tra_success_lo", "tra_success_hi"),
             "tra_advantage": ("tra_advantage_lo", "tra_advantage_hi")}
# columns that are n/a (not "not run") when the sample cannot resolve them: they need this column set
RESOLVED_BY = {"mia_tpr_1pct": "mia_fpr_min", "mia_tpr_01pct": "mia_fpr_min"}
# the columns the CI gate tracks: each fails when it rises, except those in GATED_FALLING, which fail
# when they fall. For the attack columns a rise means a stronger attack; for mia_fpr_min a smaller
# non-member sample (coarser FPR resolution); gia_n and tra_n falling means fewer attempts. tra_p is
# not gated: a p-value at smoke size has no stable scale.
GATED = ("mia_success", "mia_auc", "mia_tpr_1pct", "mia_tpr_01pct", "gia_similarity", "gia_success",
         "tra_success", "tra_advantage", "eps_lb_step", "eps_lb_onerun", "mia_success_lo", "mia_success_hi",
         "mia_auc_lo", "mia_auc_hi", "mia_tpr_1pct_lo", "mia_tpr_1pct_hi", "mia_fpr_min", "gia_success_lo",
         "gia_success_hi", "tra_success_lo", "tra_success_hi", "tra_advantage_lo", "tra_advantage_hi", "gia_n",
         "tra_n")
GATED_FALLING = {"gia_n", "tra_n"}
NOT_ATTACK_STRENGTH = {"mia_fpr_min": "fewer non-member scores than the baseline: coarser FPR resolution",
                       "gia_n": "fewer attacked windows than the baseline",
                       "tra_n": "fewer segment pairs than the baseline"}
VERDICT_COLUMNS = ("verdict_step", "verdict_onerun")
# the guarantee kinds a defense reports (defenses/base.py, Guarantee.kind)
PROVEN = "(eps,delta)-DP"  # a proven claim
CLAIMED = "claimed (unproven)"  # a claim without a proof that holds for this training
NO_GUARANTEE = "none"  # no claim at all
