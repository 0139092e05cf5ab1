"""The column catalogue: one `Column` record per table column, and every column list derived from it.

A table column used to be spread over a dozen parallel lists (its source, its place in the summary
and the status line, its interval, ceiling and sample size, its gate direction and, in another
file, its gate tolerance by position). Here each column is one record, in table.csv order, and the
lists the tables, the status line and the CI gate read are views computed from `CATALOGUE` at call
time (`views()`), so adding a column is adding one record (plus the producer of its metric) and a
patched catalogue reaches every reader. reports/glossary.py writes the glossary docs/columns.md
from the records (`python -m reports.glossary`).

The (component, metric) names come from core/schema.py, which the producers import; they must not
import this module (docs/architecture.md section 1).
"""
from __future__ import annotations

import dataclasses
import functools
import re

from core.config import require
from core.schema import (
    ATE,
    ATE_NAIVE,
    ATE_SD,
    AUDIT_ONERUN,
    AUDIT_STEP,
    CLIPPING,
    DIVERGED,
    GIA_BEST,
    GUARANTEE,
    MEMORISATION,
    MIA_AUC,
    MIA_AUC_HI,
    MIA_AUC_LO,
    MIA_BEST,
    MIA_SEEDS,
    ONERUN_BOUND,
    ONERUN_CLAIM,
    ONERUN_DIVERGED,
    PRIVACY_UNIT,
    RUN,
    STEP_BOUND,
    STEP_CLAIM,
    TRA,
    TRA_SEEDS,
    TUNED,
    TUNING,
    UTILITY,
    UTILITY_BANK,
    WALL_S,
)

# what a column holds; "fraction" cells are shown in percent in table.md / table.tex
KINDS = {
    "key": "a row key, not a measurement: which (defense, eps) the row is",
    "text": "a string: a name, the kind of a claim, a note",
    "verdict": "an audit's verdict: violated, not refuted, inconclusive or n/a",
    "number": "a number: a measurement, a claim or a ceiling",
    "fraction": "a rate in [0, 1] (an advantage in [-1, 1]); in percent in table.md and table.tex",
    "count": "a sample size or a count; shown without a spread",
}
GATES = {"rising": "fails when it rises above the baseline + tolerance (a stronger attack)",
         "falling": "fails when it falls below the baseline - tolerance (a smaller sample)"}
NAME = re.compile(r"[a-z][a-z0-9_]*")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Column:
    """One table column. `summary_at` / `status_at` place it in table.md / table.tex and in the CLI's
    status line (sorted by them; None: not shown there; numbered in tens so a new column fits
    between two). Partners (`interval`, `ceiling`, `sample_size`, `resolved_by`) name other columns
    shown with this one. The gate: `gate` "rising" or "falling" with an absolute `tolerance` (the
    baseline's floor with one seed), and `gate_reason`, what a failing move means when it is not
    "attack stronger"."""

    name: str
    source: tuple[str, str] | None  # the (component, metric) it pivots; None: a key, or counted by the table
    kind: str  # a key of KINDS
    description: str  # one line, for docs/columns.md
    summary_at: int | None = None
    status_at: int | None = None
    spread: bool = True  # several seeds: "mean ± sd" in the summary and the status line
    interval: tuple[str, str] | None = None  # its 95 % interval's (lo, hi) columns
    ceiling: str | None = None  # the largest value the audit could certify
    sample_size: tuple[str, str] | None = None  # (column, what it counts)
    resolved_by: str | None = None  # empty while this column is set: "n/a", the sample cannot resolve it
    gate: str | None = None
    tolerance: float | None = None
    gate_reason: str | None = None

    def __post_init__(self) -> None:
        require(isinstance(self.name, str) and bool(NAME.fullmatch(self.name)) and not self.name.endswith("_std"),
                self, "name", self.name, "lower-case letters, digits and _, not ending in _std (the spread's suffix)")
        at = f"column {self.name}"
        require(self.source is None or (isinstance(self.source, tuple) and len(self.source) == 2
                                        and all(isinstance(s, str) and s for s in self.source)),
                self, "source", self.source, f"{at}: a (component, metric) pair of core.schema names, or None")
        require(self.kind in KINDS, self, "kind", self.kind, f"{at}: one of {sorted(KINDS)}")
        require(self.kind != "key" or self.source is None, self, "source", self.source, f"{at}: a key has no source")
        require(isinstance(self.description, str) and bool(self.description.strip()) and "\n" not in self.description,
                self, "description", self.description, f"{at}: one non-empty line")
        for field in ("summary_at", "status_at"):
            v = getattr(self, field)
            require(v is None or (type(v) is int and v > 0), self, field, v, f"{at}: a place > 0, or None")
        require(isinstance(self.spread, bool), self, "spread", self.spread, f"{at}: True or False")
        require(not (self.kind == "count" and self.spread), self, "spread", self.spread, f"{at}: a count has no spread")
        require(self.interval is None or (isinstance(self.interval, tuple) and len(self.interval) == 2
                                          and len({*self.interval, self.name}) == 3),
                self, "interval", self.interval, f"{at}: a (lo, hi) pair of two other columns, or None")
        for field in ("ceiling", "resolved_by"):
            v = getattr(self, field)
            require(v is None or (isinstance(v, str) and v != self.name), self, field, v, f"{at}: another column")
        require(self.sample_size is None or (isinstance(self.sample_size, tuple) and len(self.sample_size) == 2
                                             and self.sample_size[0] != self.name and bool(self.sample_size[1])),
                self, "sample_size", self.sample_size, f"{at}: a (column, what it counts) pair, or None")
        require(self.gate is None or self.gate in GATES, self, "gate", self.gate, f"{at}: one of {sorted(GATES)}")
        require(self.gate is None or self.kind in ("number", "fraction", "count"), self, "gate", self.gate,
                f"{at}: only a number can be gated, not a {self.kind}")
        ok_tol = (self.tolerance is None) if self.gate is None else (
            isinstance(self.tolerance, int | float) and not isinstance(self.tolerance, bool) and self.tolerance >= 0)
        require(ok_tol, self, "tolerance", self.tolerance, f"{at}: a number >= 0 exactly when gated")
        require(self.gate_reason is None or (self.gate is not None and isinstance(self.gate_reason, str)),
                self, "gate_reason", self.gate_reason, f"{at}: a string, for a gated column only")
        require(self.gate != "falling" or bool(self.gate_reason), self, "gate_reason", self.gate_reason,
                f"{at}: a falling gate needs a reason (a smaller sample is not 'attack stronger')")

    def partners(self) -> list[str]:
        """The other columns this one names."""
        return [*(self.interval or ()), *([self.ceiling] if self.ceiling else []),
                *([self.sample_size[0]] if self.sample_size else []), *([self.resolved_by] if self.resolved_by else [])]


C = Column
_MIA_N = ("mia_nonmembers", "non-member scores")
CATALOGUE: tuple[Column, ...] = (
    # -- the row and the defense's claim --
    C(name="defense", source=None, kind="key", summary_at=10, description="the defense's registry key"),
    C(name="eps_target", source=None, kind="key", summary_at=20, spread=False,
      description="the privacy budget the defense was configured for; empty for `none`"),
    C(name="delta", source=(GUARANTEE, "delta"), kind="number", description="the claim's delta"),
    C(name="guarantee", source=(GUARANTEE, "kind"), kind="text", summary_at=30,
      description="the kind of claim: `(eps,delta)-DP` (proven), `claimed (unproven)` or `none` (section 2)"),
    C(name="privacy_unit", source=PRIVACY_UNIT, kind="text", status_at=10,
      description="what the claim protects: a window, a recording or a subject"),
    C(name="eps_claimed", source=(GUARANTEE, "epsilon"), kind="number", summary_at=40, spread=False,
      description="the whole run's claimed epsilon (`inf` where nothing is claimed); the one-run audit's yardstick"),
    C(name="eps_claimed_pld", source=(GUARANTEE, "epsilon_pld"), kind="number", spread=False,
      description="the same claim under the PLD accountant (dp-accounting); the one-run audit tests the tighter "
                  "of the two readings"),
    C(name="eps_claimed_printed", source=(GUARANTEE, "epsilon_printed"), kind="number", spread=False,
      description="GANI's claim read from the paper's printed RDP formula over the run's steps "
                  "(defenses/paper_claims.py); empty for other defenses"),
    C(name="eps_claimed_printed_epochs", source=(GUARANTEE, "epsilon_printed_epochs"), kind="number", spread=False,
      description="the printed formula with the epoch index as Algorithm 1 passes it to the accountant"),
    C(name="eps_claimed_lemma", source=(GUARANTEE, "epsilon_lemma"), kind="number", spread=False,
      description="the claim of the paper's Lemmas 4-5 and Theorem 3 read literally, at the weights' worst case"),
    C(name="eps_step_claimed_printed", source=(GUARANTEE, "step_epsilon_printed"), kind="number", spread=False,
      description="the printed formula for one step without subsampling: the step audit's yardstick in that reading"),
    C(name="eps_step_claimed_lemma", source=(GUARANTEE, "step_epsilon_lemma"), kind="number", spread=False,
      description="Lemma 4 and Theorem 3 for one step without subsampling"),
    C(name="verdict_step_printed", source=(AUDIT_STEP, "verdict_printed"), kind="text",
      description="the step audit's verdict against `eps_step_claimed_printed` (`violated`, else `inconclusive`: "
                  "no power is simulated for that reading)"),
    C(name="verdict_step_lemma", source=(AUDIT_STEP, "verdict_lemma"), kind="text",
      description="the step audit's verdict against `eps_step_claimed_lemma`"),
    C(name="verdict_onerun_printed", source=(AUDIT_ONERUN, "verdict_printed"), kind="text",
      description="the one-run audit's verdict against `eps_claimed_printed` (`violated`, else `inconclusive`)"),
    C(name="verdict_onerun_printed_epochs", source=(AUDIT_ONERUN, "verdict_printed_epochs"), kind="text",
      description="the one-run audit's verdict against `eps_claimed_printed_epochs`"),
    C(name="verdict_onerun_lemma", source=(AUDIT_ONERUN, "verdict_lemma"), kind="text",
      description="the one-run audit's verdict against `eps_claimed_lemma`"),
    C(name="eps_step_claimed", source=STEP_CLAIM, kind="number", summary_at=50, spread=False,
      description="the per-step claim: one step's mechanism, no subsampling; the step audit's yardstick"),
    # -- the audits (sections 3-5) --
    C(name="eps_lb_onerun", source=ONERUN_BOUND, kind="number", summary_at=100, status_at=40,
      ceiling="eps_lb_onerun_max", gate="rising", tolerance=1.0,
      description="the one-run audit's assumption-free lower bound on the whole run's epsilon"),
    C(name="eps_lb_onerun_max", source=(AUDIT_ONERUN, "max_certifiable"), kind="number", summary_at=110,
      spread=False, description="the largest bound the one-run audit's canaries and guesses can certify"),
    C(name="eps_onerun_claimed", source=ONERUN_CLAIM, kind="number", spread=False,
      description="the whole-run claim the one-run audit tests: the tighter of `eps_claimed` and `eps_claimed_pld`"),
    C(name="eps_lb_onerun_fdp", source=(AUDIT_ONERUN, "eps_lb_fdp"), kind="number", ceiling="eps_lb_onerun_fdp_max",
      description="the one-run audit's f-DP reading (Mahloujifar, Melis, Chaudhuri 2025): eps at delta of the "
                  "largest Gaussian-DP mu the same guesses reject; a bound only if the run's trade-off curve is "
                  "Gaussian, so it never sets a verdict"),
    C(name="eps_lb_onerun_fdp_max", source=(AUDIT_ONERUN, "max_certifiable_fdp"), kind="number", spread=False,
      description="the largest f-DP reading the one-run audit's canaries can give (a perfect attack)"),
    C(name="onerun_score", source=(AUDIT_ONERUN, "score"), kind="text",
      description="the one-run audit's canary score: `llr` (the claimed mechanism's per-step likelihood ratio, "
                  "guess counts planned on the claim) or the summed release, `signed` or `abs` (guesses held out)"),
    C(name="eps_lb_step", source=STEP_BOUND, kind="number", summary_at=60, status_at=20, ceiling="eps_lb_step_max",
      gate="rising", tolerance=1.0,
      description="the step audit's assumption-free (Clopper-Pearson) lower bound on one step's epsilon"),
    C(name="eps_lb_step_max", source=(AUDIT_STEP, "max_certifiable"), kind="number", summary_at=70, spread=False,
      description="the largest bound the step audit's draws can certify (a perfect test)"),
    C(name="eps_lb_step_gdp", source=(AUDIT_STEP, "eps_lb_gdp"), kind="number", summary_at=80,
      description="the step audit's Gaussian-DP bound; empty where the scores fail the normality or "
                  "equal-variance diagnostic (p < 0.001; an SVD projection, for example)"),
    C(name="p_step", source=(AUDIT_STEP, "p_claim"), kind="number",
      description="the step audit's p-value of the per-step claim (the smallest alpha at which its bound exceeds "
                  "it); the gate corrects these for multiplicity (docs/gate.md)"),
    C(name="form_p", source=(AUDIT_STEP, "form_p"), kind="number",
      description="where the step audit used a closed form: the KS test of its draws against replays of the "
                  "defense's `release` at the audited coordinate (Bonferroni over the two worlds); the gate fails "
                  "a row below 0.001 (the bound would speak of the formula, not the code)"),
    C(name="power_step", source=(AUDIT_STEP, "power"), kind="fraction",
      description="the step audit's power: how often it refutes a claim false by a factor of two (simulated; "
                  "`not refuted` needs at least 80 %)"),
    C(name="power_onerun", source=(AUDIT_ONERUN, "power"), kind="fraction",
      description="the one-run audit's power against a claim false by a factor of two (simulated)"),
    C(name="p_onerun", source=(AUDIT_ONERUN, "p_claim"), kind="number",
      description="the one-run audit's p-value of the whole-run claim (Steinke et al. 2023, Theorem 5.2)"),
    C(name="verdict_onerun", source=(AUDIT_ONERUN, "verdict"), kind="verdict", summary_at=120, status_at=50,
      description="the one-run audit's verdict on `eps_claimed` (section 5)"),
    C(name="verdict_step", source=(AUDIT_STEP, "verdict"), kind="verdict", summary_at=90, status_at=30,
      description="the step audit's verdict on `eps_step_claimed` (section 5)"),
    # -- membership inference (section 6) --
    C(name="mia_attack", source=(MIA_BEST, "attack"), kind="text", summary_at=130,
      description="the headline membership attack, chosen without the target's labels"),
    C(name="mia_success", source=(MIA_BEST, "success"), kind="fraction", summary_at=140,
      interval=("mia_success_lo", "mia_success_hi"), gate="rising", tolerance=0.10,
      description="balanced accuracy at a threshold chosen on shadow models only"),
    C(name="mia_success_lo", source=(MIA_BEST, "success_lo"), kind="fraction", gate="rising", tolerance=0.10,
      description="lower end of `mia_success`'s 95 % interval (bootstrap over targets and recordings)"),
    C(name="mia_success_hi", source=(MIA_BEST, "success_hi"), kind="fraction", gate="rising", tolerance=0.10,
      description="upper end of `mia_success`'s 95 % interval"),
    C(name="mia_auc", source=MIA_AUC, kind="number", summary_at=150, status_at=60,
      interval=("mia_auc_lo", "mia_auc_hi"), sample_size=_MIA_N, gate="rising", tolerance=0.10,
      description="the headline attack's recording-level AUC, pooled over the leave-one-out targets"),
    C(name="mia_auc_lo", source=MIA_AUC_LO, kind="number", gate="rising", tolerance=0.10,
      description="lower end of `mia_auc`'s 95 % interval (bootstrap over targets and recordings)"),
    C(name="mia_auc_hi", source=MIA_AUC_HI, kind="number", gate="rising", tolerance=0.10,
      description="upper end of `mia_auc`'s 95 % interval"),
    C(name="mia_auc_target_mean", source=(MIA_BEST, "auc_target_mean"), kind="number",
      description="the mean of the headline attack's AUC scored on each leave-one-out target alone"),
    C(name="mia_auc_target_min", source=(MIA_BEST, "auc_target_min"), kind="number", summary_at=154,
      description="the lowest single-target AUC: the spread between targets that pooling hides"),
    C(name="mia_auc_target_max", source=(MIA_BEST, "auc_target_max"), kind="number", summary_at=156,
      description="the highest single-target AUC"),
    C(name="mia_auc_seeds", source=(MIA_SEEDS, "auc"), kind="number", summary_at=158, spread=False,
      interval=("mia_auc_seeds_lo", "mia_auc_seeds_hi"), sample_size=("mia_seeds_models", "target models"),
      description="with several seeds: the headline attack's recording AUC with every seed's targets pooled"),
    C(name="mia_auc_seeds_lo", source=(MIA_SEEDS, "auc_lo"), kind="number", spread=False,
      description="lower end of `mia_auc_seeds`'s 95 % interval (bootstrap over (seed, target) models and recordings)"),
    C(name="mia_auc_seeds_hi", source=(MIA_SEEDS, "auc_hi"), kind="number", spread=False,
      description="upper end of `mia_auc_seeds`'s 95 % interval"),
    C(name="mia_tpr_1pct_seeds", source=(MIA_SEEDS, "tpr_1pct"), kind="fraction", summary_at=162, spread=False,
      interval=("mia_tpr_1pct_seeds_lo", "mia_tpr_1pct_seeds_hi"),
      description="with several seeds: TPR at 1 % FPR of the pooled scores; empty when 1 % is below 1 / non-members"),
    C(name="mia_tpr_1pct_seeds_lo", source=(MIA_SEEDS, "tpr_1pct_lo"), kind="fraction", spread=False,
      description="lower end of `mia_tpr_1pct_seeds`'s 95 % interval"),
    C(name="mia_tpr_1pct_seeds_hi", source=(MIA_SEEDS, "tpr_1pct_hi"), kind="fraction", spread=False,
      description="upper end of `mia_tpr_1pct_seeds`'s 95 % interval"),
    C(name="mia_seeds_models", source=(MIA_SEEDS, "n_models"), kind="count", spread=False,
      description="the (seed, target) models whose scores `mia_auc_seeds` pools"),
    C(name="mia_seeds_nonmembers", source=(MIA_SEEDS, "n_nonmembers"), kind="count", spread=False,
      description="the non-member recording scores `mia_auc_seeds` pools"),
    C(name="mia_aggregation", source=(MIA_BEST, "aggregation"), kind="text",
      description="how the recording level reduced window scores, chosen per target on its pseudo-targets"),
    C(name="mia_tpr_1pct", source=(MIA_BEST, "tpr_1pct"), kind="fraction", summary_at=160,
      interval=("mia_tpr_1pct_lo", "mia_tpr_1pct_hi"), resolved_by="mia_fpr_min", gate="rising", tolerance=0.15,
      description="TPR at 1 % FPR; n/a (empty in the CSV) when `mia_fpr_min` exceeds 1 %"),
    C(name="mia_tpr_1pct_lo", source=(MIA_BEST, "tpr_1pct_lo"), kind="fraction", gate="rising", tolerance=0.15,
      description="lower end of `mia_tpr_1pct`'s 95 % interval"),
    C(name="mia_tpr_1pct_hi", source=(MIA_BEST, "tpr_1pct_hi"), kind="fraction", gate="rising", tolerance=0.15,
      description="upper end of `mia_tpr_1pct`'s 95 % interval"),
    C(name="mia_tpr_01pct", source=(MIA_BEST, "tpr_01pct"), kind="fraction", resolved_by="mia_fpr_min",
      gate="rising", tolerance=0.15, description="TPR at 0.1 % FPR; n/a when `mia_fpr_min` exceeds 0.1 %"),
    C(name="mia_fpr_min", source=(MIA_BEST, "fpr_min"), kind="fraction", summary_at=170, spread=False,
      gate="rising", tolerance=0.0, gate_reason="fewer non-member scores than the baseline: coarser FPR resolution",
      description="1 / pooled non-member scores: the smallest FPR the sample can tell apart from zero"),
    C(name="mia_nonmembers", source=(MIA_BEST, "n_nonmembers"), kind="count", summary_at=180, spread=False,
      description="the non-member recording scores pooled over the leave-one-out targets"),
    C(name="mia_nonmember_recordings", source=(MIA_BEST, "n_nonmember_recordings"), kind="count", summary_at=190,
      spread=False, description="the distinct non-member recordings behind those scores"),
    # -- memorisation: what there is to find (section 6) --
    C(name="mem_ratio", source=(MEMORISATION, "ratio"), kind="number", summary_at=195, status_at=65,
      interval=("mem_ratio_lo", "mem_ratio_hi"), sample_size=("mem_member_recordings", "member recordings"),
      description="the target's eval-mode loss on non-member pool recordings over that on its member ones"),
    C(name="mem_ratio_lo", source=(MEMORISATION, "ratio_lo"), kind="number",
      description="lower end of `mem_ratio`'s 95 % interval (bootstrap over recordings, each side apart)"),
    C(name="mem_ratio_hi", source=(MEMORISATION, "ratio_hi"), kind="number",
      description="upper end of `mem_ratio`'s 95 % interval"),
    C(name="mem_loss_member", source=(MEMORISATION, "member_loss"), kind="number",
      description="the target's mean eval-mode loss on the pool recordings it trained on (recordings weigh alike)"),
    C(name="mem_loss_nonmember", source=(MEMORISATION, "nonmember_loss"), kind="number",
      description="the target's mean eval-mode loss on the pool recordings it did not train on"),
    C(name="mem_member_recordings", source=(MEMORISATION, "n_member_recordings"), kind="count", spread=False,
      description="the pool recordings the target trained on (the non-members are the other pool recordings)"),
    # -- gradient inversion (section 7) --
    C(name="gia_attack", source=(GIA_BEST, "attack"), kind="text", summary_at=200,
      description="the headline inversion attack, chosen by the kind of release the defense declares (`gia.headline`)"),
    C(name="gia_similarity", source=(GIA_BEST, "similarity"), kind="number", summary_at=210, gate="rising",
      tolerance=0.15, description="mean RS of the headline attack's reconstructions with their source windows"),
    C(name="gia_success", source=(GIA_BEST, "success"), kind="fraction", summary_at=220, status_at=70,
      interval=("gia_success_lo", "gia_success_hi"), sample_size=("gia_n", "windows"), gate="rising", tolerance=0.50,
      description="fraction of windows with RS >= 0.7 and the source identified top-1 among 999 distractors; "
                  "a lower bound: success still rose with the budget (docs/methods.md section 3.7)"),
    C(name="gia_success_lo", source=(GIA_BEST, "success_lo"), kind="fraction", gate="rising", tolerance=0.50,
      description="lower end of `gia_success`'s 95 % Clopper-Pearson interval"),
    C(name="gia_success_hi", source=(GIA_BEST, "success_hi"), kind="fraction", gate="rising", tolerance=0.50,
      description="upper end of `gia_success`'s 95 % Clopper-Pearson interval"),
    C(name="gia_n", source=(GIA_BEST, "n"), kind="count", summary_at=230, gate="falling", tolerance=0.0,
      spread=False, gate_reason="fewer attacked windows than the baseline",
      description="the windows the headline attack inverted, pooled over the checkpoints (B = 1)"),
    # -- trajectory recovery (section 8) --
    C(name="tra_auc", source=(TRA, "auc"), kind="number", summary_at=235, status_at=80,
      interval=("tra_auc_lo", "tra_auc_hi"), sample_size=("tra_n", "pairs"), gate="rising", tolerance=0.15,
      description="TRA's membership signal: trajectory-level AUC of segment errors calibrated by OUT references"),
    C(name="tra_auc_lo", source=(TRA, "auc_lo"), kind="number", gate="rising", tolerance=0.15,
      description="lower end of `tra_auc`'s 95 % interval (bootstrap over subjects and targets)"),
    C(name="tra_auc_hi", source=(TRA, "auc_hi"), kind="number", gate="rising", tolerance=0.15,
      description="upper end of `tra_auc`'s 95 % interval"),
    C(name="tra_auc_seeds", source=(TRA_SEEDS, "auc"), kind="number", summary_at=237, spread=False,
      interval=("tra_auc_seeds_lo", "tra_auc_seeds_hi"), sample_size=("tra_seeds_models", "target models"),
      description="with several seeds: `tra_auc` with every seed's target games pooled"),
    C(name="tra_auc_seeds_lo", source=(TRA_SEEDS, "auc_lo"), kind="number", spread=False,
      description="lower end of `tra_auc_seeds`'s 95 % interval (bootstrap over (seed, target) models and subjects)"),
    C(name="tra_auc_seeds_hi", source=(TRA_SEEDS, "auc_hi"), kind="number", spread=False,
      description="upper end of `tra_auc_seeds`'s 95 % interval"),
    C(name="tra_seeds_models", source=(TRA_SEEDS, "n_models"), kind="count", spread=False,
      description="the (seed, target) games whose scores `tra_auc_seeds` pools"),
    C(name="tra_success", source=(TRA, "success"), kind="fraction", summary_at=240,
      interval=("tra_success_lo", "tra_success_hi"), gate="rising", tolerance=0.30,
      description="fraction of member segments recovered with a Euclidean ATE <= 5 m"),
    C(name="tra_success_lo", source=(TRA, "success_lo"), kind="fraction", gate="rising", tolerance=0.30,
      description="lower end of `tra_success`'s 95 % interval (Clopper-Pearson at the subject-cluster effective n)"),
    C(name="tra_success_hi", source=(TRA, "success_hi"), kind="fraction", gate="rising", tolerance=0.30,
      description="upper end of `tra_success`'s 95 % interval"),
    C(name="tra_advantage", source=(TRA, "advantage"), kind="fraction", summary_at=250,
      interval=("tra_advantage_lo", "tra_advantage_hi"), sample_size=("tra_n", "pairs"), gate="rising",
      tolerance=0.30, description="the success rate on members minus that on non-members of the same subjects"),
    C(name="tra_advantage_lo", source=(TRA, "advantage_lo"), kind="fraction", gate="rising", tolerance=0.30,
      description="lower end of `tra_advantage`'s 95 % interval (bootstrap over subjects)"),
    C(name="tra_advantage_hi", source=(TRA, "advantage_hi"), kind="fraction", gate="rising", tolerance=0.30,
      description="upper end of `tra_advantage`'s 95 % interval"),
    C(name="tra_n", source=(TRA, "n_pairs"), kind="count", summary_at=270, spread=False, gate="falling",
      tolerance=0.0, gate_reason="fewer segment pairs than the baseline",
      description="the (member, non-member) segment pairs played, over the bank models that play target"),
    C(name="tra_p", source=(TRA, "p"), kind="number", summary_at=260, status_at=90,
      description="the exact McNemar test of the paired outcomes (not gated: no stable scale at smoke size)"),
    # -- utility and the run (section 9) --
    C(name="ate", source=ATE, kind="number", summary_at=280, status_at=100,
      description="ATE per axis on held-out recordings (m), the mean over the bank's models"),
    C(name="ate_sd", source=ATE_SD, kind="number", summary_at=290,
      description="the sd of `ate` across the bank's models"),
    C(name="ate_n", source=(UTILITY_BANK, "n_models"), kind="count", spread=False,
      description="the bank's models that `ate` and `ate_sd` are over (the frontier's t-intervals use it)"),
    C(name="ate_euclid", source=(UTILITY_BANK, "ate_euclidean"), kind="number", summary_at=300,
      description="the Euclidean ATE (the paper's and the TRA game's), the mean over the bank's models"),
    C(name="rte", source=(UTILITY, "rte"), kind="number", summary_at=320,
      description="the target's RTE per recording, averaged (the bank's mean is in results.jsonl)"),
    C(name="vel_rmse", source=(UTILITY, "vel_rmse"), kind="number", summary_at=330,
      description="the target's velocity RMSE (m/s)"),
    C(name="seeds", source=None, kind="count", spread=False, description="the number of seeds averaged in the row"),
    C(name="wall_s", source=WALL_S, kind="number", status_at=120, spread=False,
      description="the row's wall time per seed (s); a row from the finished-job cache keeps its first time"),
    C(name="ate_naive", source=ATE_NAIVE, kind="number", summary_at=310,
      description="the ATE of constant training speed along the first window's heading"),
    C(name="tuned", source=TUNED, kind="text", summary_at=315, spread=False,
      description="the setting public-data tuning chose (`C=4, lr=0.01`), `untuned` for a defense that declares "
                  "nothing; empty with `--tune off` (docs/defenses.md section 6)"),
    C(name="tune_val_ate", source=(TUNING, "val_ate"), kind="number",
      description="the chosen setting's ATE on the tuning-validation recordings (public, never the test set)"),
    C(name="tune_lead", source=(TUNING, "lead"), kind="number", interval=("tune_lead_lo", "tune_lead_hi"),
      sample_size=("tune_n_val", "tuning-validation recordings"),
      description="how far the chosen setting's validation ATE is below the runner-up trial's (m), paired per "
                  "tuning-validation recording with a t 95% interval: an interval holding 0 means the search "
                  "could not tell its two best settings apart"),
    C(name="tune_lead_lo", source=(TUNING, "lead_lo"), kind="number",
      description="lower end of `tune_lead`'s interval"),
    C(name="tune_lead_hi", source=(TUNING, "lead_hi"), kind="number",
      description="upper end of `tune_lead`'s interval"),
    C(name="tune_defaults", source=(TUNING, "defaults"), kind="text", spread=False,
      description="the declared defaults of the tuned keys, the setting `--tune off` runs (`lr=0.001, C=1`)"),
    C(name="tune_gain", source=(TUNING, "gain"), kind="number", interval=("tune_gain_lo", "tune_gain_hi"),
      sample_size=("tune_n_val", "tuning-validation recordings"),
      description="how far the chosen setting's validation ATE is below that of the trial at `tune_defaults` (m), "
                  "paired per tuning-validation recording with a t 95% interval; empty when no trial ran the defaults"),
    C(name="tune_gain_lo", source=(TUNING, "gain_lo"), kind="number",
      description="lower end of `tune_gain`'s interval"),
    C(name="tune_gain_hi", source=(TUNING, "gain_hi"), kind="number",
      description="upper end of `tune_gain`'s interval"),
    C(name="tune_ratio", source=(TUNING, "ratio"), kind="number", interval=("tune_ratio_lo", "tune_ratio_hi"),
      sample_size=("tune_n_val", "tuning-validation recordings"),
      description="the chosen setting's mean validation ATE over that of the trial at `tune_defaults`, with "
                  "Fieller's paired 95% interval; empty when no trial ran the defaults"),
    C(name="tune_ratio_lo", source=(TUNING, "ratio_lo"), kind="number",
      description="lower end of `tune_ratio`'s interval (empty when the interval is unbounded)"),
    C(name="tune_ratio_hi", source=(TUNING, "ratio_hi"), kind="number",
      description="upper end of `tune_ratio`'s interval (empty when the interval is unbounded)"),
    C(name="tune_n_val", source=(TUNING, "n_public_val"), kind="count", spread=False,
      description="the public recordings that score the trials (tuning-validation)"),
    C(name="tune_trials", source=(TUNING, "trials"), kind="count", spread=False,
      description="the trials the search ran (the same budget for every defense)"),
    C(name="tune_failed", source=(TUNING, "failed_trials"), kind="count", spread=False,
      description="the trials whose training diverged (failed trials, not errors)"),
    C(name="tune_s", source=(RUN, "time_tune_s"), kind="number", spread=False,
      description="the wall time of the job's tuning (s); a search from the cache keeps its first time"),
    # -- clipping (section 10) --
    C(name="clipped_frac", source=(CLIPPING, "clipped_frac"), kind="fraction", summary_at=340, status_at=110,
      sample_size=("clip_rows", "rows per model"),
      description="the fraction of a training's rows that clipping scaled down, mean over the bank's models"),
    C(name="clipped_frac_sd", source=(CLIPPING, "clipped_frac_sd"), kind="fraction",
      description="the sd of `clipped_frac` across the bank's models"),
    C(name="clip_ratio_first", source=(CLIPPING, "ratio_first"), kind="number",
      description="the median row norm / C in the first epoch, mean over the bank's models"),
    C(name="clip_ratio", source=(CLIPPING, "ratio_last"), kind="number", summary_at=350,
      description="the median row norm / C in the last epoch, mean over the bank's models"),
    C(name="clip_ratio_sd", source=(CLIPPING, "ratio_last_sd"), kind="number",
      description="the sd of `clip_ratio` across the bank's models"),
    C(name="clip_rows", source=(CLIPPING, "rows"), kind="count", spread=False,
      description="the rows one training released, clipped or not, mean over the bank's models"),
    # -- the run --
    C(name="model", source=(RUN, "model"), kind="text", summary_at=360, description="the model variant and its size"),
    C(name="steps", source=(RUN, "steps"), kind="count", spread=False,
      description="the optimizer steps the target's plan calls for (and its claim is accounted over)"),
    C(name="steps_run", source=(RUN, "steps_run"), kind="count", spread=False,
      description="the steps the target's training ran; the gate fails a row where it differs from `steps`"),
    C(name="inclusion_rate", source=(RUN, "inclusion_rate"), kind="number",
      description="the rate at which the target's sampler drew each unit per step (the plan's q under Poisson)"),
    C(name="inclusion_p", source=(RUN, "inclusion_p"), kind="number",
      description="the exact binomial test of `inclusion_rate` against the plan's q (Poisson samplers); the gate "
                  "fails a row below 0.001"),
    C(name="inclusion_dispersion_p", source=(RUN, "inclusion_dispersion_p"), kind="number",
      description="Pearson's two-sided test that the target's batch sizes vary as Poisson sampling at q makes "
                  "them (a shuffle's fixed batches vary too little, its short last batches too much), where the "
                  "sampler or the claim is Poisson; the gate fails a row below 0.001"),
    C(name="onerun_diverged", source=ONERUN_DIVERGED, kind="text",
      description="empty unless the one-run audit's own model diverged: where (the step audit still stands)"),
    C(name="diverged", source=DIVERGED, kind="text", summary_at=370, status_at=130,
      description="empty unless a training of the row diverged: which model, at which epoch and step (section 11)"),
)
del C


@dataclasses.dataclass(frozen=True, kw_only=True)
class Views:
    """The column lists the reports read, all derived from one catalogue (treat them as read-only)."""

    keys: tuple[str, ...]  # the row keys
    columns: tuple[str, ...]  # table.csv's columns, in order
    sources: dict[str, tuple[str, str]]  # column -> (component, metric)
    fractions: frozenset[str]  # shown in percent in table.md / table.tex
    summary: tuple[str, ...]  # table.md / table.tex, in order
    status: tuple[str, ...]  # the CLI's status line, in order
    no_spread: frozenset[str]  # settings, ceilings and counts: no "± sd" shown
    intervals: dict[str, tuple[str, str]]
    ceilings: dict[str, str]
    sample_sizes: dict[str, tuple[str, str]]
    resolved_by: dict[str, str]
    gated: dict[str, str]  # column -> "rising" or "falling"
    default_tolerance: dict[str, float]  # column -> the gate's tolerance with one seed
    gate_reason: dict[str, str]  # column -> what a failing move means, when not "attack stronger"
    verdicts: tuple[str, ...]  # in summary order (the gate reports the step audit's first)

    @staticmethod
    def of(cs: tuple[Column, ...]) -> Views:
        """Every view of catalogue `cs`, after `check_catalogue`."""
        check_catalogue(cs)

        def placed(field: str) -> tuple[str, ...]:
            """The columns with a place in `field`, in place order."""
            return tuple(c.name for c in sorted((c for c in cs if getattr(c, field)), key=lambda c: getattr(c, field)))

        return Views(
            keys=tuple(c.name for c in cs if c.kind == "key"), columns=tuple(c.name for c in cs),
            sources={c.name: c.source for c in cs if c.source},
            fractions=frozenset(c.name for c in cs if c.kind == "fraction"),
            summary=placed("summary_at"), status=placed("status_at"),
            no_spread=frozenset(c.name for c in cs if not c.spread),
            intervals={c.name: c.interval for c in cs if c.interval},
            ceilings={c.name: c.ceiling for c in cs if c.ceiling},
            sample_sizes={c.name: c.sample_size for c in cs if c.sample_size},
            resolved_by={c.name: c.resolved_by for c in cs if c.resolved_by},
            gated={c.name: c.gate for c in cs if c.gate},
            default_tolerance={c.name: float(c.tolerance) for c in cs if c.gate and c.tolerance is not None},
            gate_reason={c.name: c.gate_reason for c in cs if c.gate_reason},
            verdicts=tuple(c.name for c in sorted((c for c in cs if c.kind == "verdict"),
                                                  key=lambda c: c.summary_at or 1 << 30)))


def check_catalogue(catalogue: tuple[Column, ...]) -> None:
    """What no single record can check: unique names, places and sources; partners that exist."""
    names = [c.name for c in catalogue]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"column catalogue: {twice} named twice")
    for field in ("summary_at", "status_at"):
        places = [getattr(c, field) for c in catalogue if getattr(c, field) is not None]
        if len(set(places)) != len(places):
            raise ValueError(f"column catalogue: two columns share a {field}: {sorted(places)}")
    sources = [c.source for c in catalogue if c.source]
    if len(set(sources)) != len(sources):
        raise ValueError(f"column catalogue: a (component, metric) pivots into two columns: {sources}")
    for c in catalogue:
        unknown = [p for p in c.partners() if p not in names]
        if unknown:
            raise ValueError(f"column {c.name}: names {unknown}, which are not columns")


def views() -> Views:
    """The views of the current `CATALOGUE`, read at call time (so a patched catalogue reaches every
    reader) and computed once per catalogue."""
    return _views_of(CATALOGUE)


@functools.lru_cache(maxsize=4)
def _views_of(catalogue: tuple[Column, ...]) -> Views:
    return Views.of(catalogue)
