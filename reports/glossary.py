"""docs/columns.md, the column glossary: its hand-written prose (what a column's one line cannot say:
how each audit and attack is played, which rule picks a headline, what a diverged row keeps) around
one table line per record of `reports.columns.CATALOGUE`.

docs/columns.md is generated (`python -m reports.glossary`, or `python run_audit.py --write-notes`).
Edit the text here, never the generated file. Its numbered
headings are cited as `docs/columns.md section N`; the catalogue's descriptions cite them too.
"""
from __future__ import annotations

import sys
from pathlib import Path

from core.io import atomic_write_text
from reports import columns
from reports.column import GATES, KINDS, Column, check_catalogue

DOC = Path(__file__).resolve().parents[1] / "docs" / "columns.md"
REGENERATE = "python -m reports.glossary"

INTRO = """\
One row per (defense, eps) of a run; `table.csv` has every column below, in this order, and `table.md` /
`table.tex` the summary columns. A fraction is in [0, 1] in the CSV and in percent in Markdown and
LaTeX. A row of several seeds holds each number's mean, and `table.csv` adds a `<column>_std` column
(the sample sd across seeds); the summary cells read `mean ± sd`, then `[lo, hi]` for a column with a
95 % interval (except for settings, ceilings and counts, which show no spread). An empty cell (`--` in
Markdown and LaTeX) means the attack or audit did not run for the row: nothing is filled with a guess;
`n/a` means measured, but the sample cannot resolve the column. In table.md and table.tex, a row at
eps = 1 (or `none`) of a defense the ConvXformer paper measured is followed by the paper's published
row, `paper: ...` (in italics in LaTeX; `reports/paper.py`). Every number of every row, and many more,
is in the run's `results.jsonl` under its (component, metric).
"""

DETAILS = """\
## 2. Claims

`guarantee`, `privacy_unit`, `eps_claimed`, `delta` are the defense's claim, as data:

- `(eps,delta)-DP` (DP-SGD, AdaCliP): the Opacus RDP accountant over the run's sample rate and steps;
  the unit is one *window*. A shuffling sampler is stated, never silently accounted as Poisson.
- `claimed (unproven)` (GANI, directional): the paper's own accounting.
- `none` (no defense, or a noise multiplier of 0 set by `--set`): its epsilon is infinite, which claims
  nothing, so its verdicts are `n/a` and `eps_claimed` shows `inf`.

## 3. The step audit

`eps_step_claimed`, `eps_lb_step`, `eps_lb_step_max`, `eps_lb_step_gdp`, `verdict_step`: the
step-level white-box audit (docs/audits.md section 3; Nasr et al. 2021 and 2023). One fixed batch of
real per-sample gradients at the target's final weights, in the trained target's own defense state,
against the same batch plus one worst-case canary (a Dirac of the clip norm; for AdaCliP the example
whose transformed gradient is that Dirac; for the low-rank defenses one large enough to enter the
top-k subspace). Each world's release along the canary is drawn 10^6 times (`default`; 10^5 on
`smoke`) from the defense's closed form (`Defense.release_samples`; a replay of `release` for a
plug-in without one); the statistic and threshold are chosen on 10^5 separate pilot draws.
`eps_lb_step` is the assumption-free Clopper-Pearson bound, `eps_lb_step_max` the largest bound these
draws can certify (a perfect test), `eps_lb_step_gdp` a Gaussian-DP bound (valid only where the
statistic is Gaussian in both worlds, as for DP-SGD and AdaCliP; meaningless for the SVD defenses).
Compared with `eps_step_claimed`, the defense's per-step claim (one step's mechanism, no subsampling).

## 4. The one-run audit

`eps_claimed`, `eps_lb_onerun`, `eps_lb_onerun_max`, `verdict_onerun`, `onerun_score`: the white-box
one-run audit (docs/audits.md section 4; Steinke, Nasr, Jagielski 2023, Section 6): m Dirac gradient
canaries in little-used cells, each holding a slot of one extra training run (planned on all m
slots) and filled with probability 1/2. Where the defense declares the subsampled Gaussian it
claims, each canary is scored by that mechanism's per-step likelihood ratio summed over the run
(`llr`), at guess counts planned by simulating the claim; otherwise by the summed release at its
cell (`signed` or `abs`), with the score and guess counts chosen on a held-out half. Compared with
that run's whole-run claim. The input-space
version (held-out windows with random labels, scored by loss) is `--set audit.onerun=blackbox`.

## 5. Verdicts

`verdict_step` and `verdict_onerun` (docs/audits.md section 6) come from the assumption-free bound
only:

- `violated`: the bound exceeds the claim: the claim is false.
- `inconclusive`: the bound is 0, or the ceiling is not above the claim: no evidence either way.
- `not refuted`: the audit could have refuted the claim and did not.
- `n/a`: no claim.

## 6. Membership inference

`mia_*`: membership inference at the **recording** level (the privacy unit of the data: a member
recording puts all its windows in the training set), pooled leave-one-out over several models playing
target (docs/methods.md section 2). Attacks: `loss` (Yeom), `shadow` (Shokri: a scikit-learn
classifier on shadow signals), `lira` (Carlini 2022, online, per window, on 4 yaw-rotated queries of
each window), `lira_rec` (LiRA with the recording as the example: one Gaussian per recording over its
mean signal across reference models) and `rmia` (Zarifzadeh 2024, with held-out recordings as the
population). Before any attack sees its reference models, the interface balances them (equally many
IN and OUT per example, the extra ones dropped at random), so that no attack can read membership from
how many references hold an example.

- **Headline attack (`mia_attack`), chosen without the target's labels:** the attack with the highest
  recording-level AUC when the bank's models that are not scored (models 6 and 7 of the `default`
  bank) play target, with the real target removed (`mia.headline = "auto"`; a registry key fixes it
  instead). `results.jsonl` has every attack's numbers and the rule used.
- **Success** (`mia_success`) = balanced accuracy at a threshold chosen on shadow models only.
- **Intervals** (`_lo`, `_hi`) are 95 % bootstrap intervals over recordings: a recording's windows, and
  its scores from several leave-one-out targets, are correlated, so recordings are resampled whole.
- **Resolution:** `mia_fpr_min` = 1 / pooled non-member scores (`mia_nonmembers`, from
  `mia_nonmember_recordings` recordings) is the smallest FPR the sample can tell apart from zero.
  `mia_tpr_1pct` and `mia_tpr_01pct` are n/a (empty in the CSV) when it exceeds 1 % or 0.1 %;
  `results.jsonl` has the TPR at `mia_fpr_min`. `default` pools a non-member score from each of its 8
  leave-one-out targets for each pool recording it did not train on, a few hundred in all (fpr_min
  below 1 %, the run's NOTES.md gives it): 1 % is resolved, 0.1 % is not. With 9
  non-member scores, `smoke` resolves neither.
- **Threat model:** the attacker knows the training recipe and defense, has population data (the
  held-out recordings), trains K-1 shadow models, and queries the target's loss on windows and on yaw
  rotations of them.
- **Memorisation** (`mem_*`, attacks/mia/memorisation.py): not an attack but what there is for one
  to find. `mem_ratio` is the target's eval-mode loss on the pool recordings it did not train on over
  that on the ones it did (each recording's mean window loss, recordings weighed alike), with a 95 %
  bootstrap interval that resamples member and non-member recordings apart. Near 1, the model learned
  nothing private and a weak attack is all one can expect; well above 1 with an AUC near 0.5, the
  attacks are what is weak.

## 7. Gradient inversion

`gia_attack`, `gia_similarity`, `gia_success` (with `gia_success_lo/_hi`), `gia_n`: gradient inversion
of released updates (the defense's own `release` output for a batch, plus the weights and B -- never
the clean gradient or the batch's loss) at the early checkpoint and the final model. 64 training
windows per checkpoint at B = 1 on `default` (different windows at each checkpoint, distinct
recordings first), plus a B = 4 setting scored by Hungarian matching, in the detail rows. The headline
attack is fixed before the run by the kind of release the defense declares, never by its name
(`gia.headline`: `adaptive`, the layer-wise cosine and subspace attack, for a low-rank release, one
whose `subspace_rank()` is set, as `gani`, `directional` and `gani-dp` declare; `invertgrad`, Geiping
2020 adapted, otherwise); `analytic` and the
others run on 16 windows for comparison. Similarity RS = max(0, mean over the 6 channels of the Pearson
correlation); success = RS >= 0.7 and top-1 identification of the source among 999 distractor windows
of other recordings, with a 95 % Clopper-Pearson interval. `results.jsonl` also has, per attack,
checkpoint and B: recording identification, the attack-specific null (the same attack's reconstruction
of another window, scored against this one) and RS above it (`rs_excess`, with an interval), and the
chance RS of random real pairs. Independent problems are optimised together (vmapped) in two processes
(docs/methods.md section 3.7).

## 8. Trajectory recovery

`tra_success`, `tra_advantage` (each with `_lo/_hi`), `tra_p`, `tra_n`: the trajectory recovery game:
60 s segments of member recordings and of non-member recordings of the same subjects; the attacker sees
the IMU with half of the windows missing in 10 s gaps, the start position and query access; predicts
velocities, fills gaps (linear interpolation, Kalman/RTS smoother), dead-reckons. Success = Euclidean
ATE <= 5 m on members; advantage = members minus non-members, over 240 pairs on `default` (6 bank
models play target in turn). Intervals: subject clusters (Clopper-Pearson at the effective n for rates,
bootstrap for the advantage); `tra_p` is the exact McNemar test of the paired outcomes. `tra/auc` in
`results.jsonl` is a calibrated trajectory-level MIA: the target's segment error against the same
segment's error under shadow models that never saw the recording.

## 9. Utility and the run

`ate`, `ate_sd`, `ate_euclid`, `rte`, `vel_rmse`: utility on held-out recordings (RoNIN's `metric.py`
ATE, per axis, and RTE, per recording, averaged). `ate` and `ate_euclid` are the mean over the bank's
models, `ate_sd` the sd of `ate` across them; `rte` and `vel_rmse` are the target's alone (the bank's
means are in `results.jsonl`); `ate_euclid` is the Euclidean ATE (the paper's and the TRA game's);
`ate_naive` is constant training speed along the first window's heading. `seeds`, `wall_s`, `model`:
the number of seeds, the wall time of the row (the mean per seed; a row loaded from the finished-job
cache keeps the time it took when computed), the model variant and size.

## 10. Clipping

`clipped_frac` (with `clipped_frac_sd`), `clip_ratio` (with `clip_ratio_sd`), `clip_ratio_first`,
`clip_rows`: how much per-row clipping shortened the training steps, for the defenses that clip rows
(`dpsgd`, `dpsgd-user`, `adaclip`, `gani-dp`; "--" for the others, which clip nothing or, like `gani`,
clip singular values of the batch gradient). Each step the defense reports every row's norm over its
bound C (in the space it clips in: AdaCliP's transformed one). `clipped_frac` is the fraction of all
the rows of a training that were scaled down, `clip_ratio` the median norm / C in the last epoch and
`clip_ratio_first` in the first; each is the mean over the bank's models, the `_sd` columns their sd
across the models, and `clip_rows` the rows one training released, clipped or not, as the mean over
the models (every row of every step, counted, not sampled; the white-box audit's canaries are left
out). A `clip_ratio` of 20 means a typical example entered the sum 20 times shorter than its gradient,
so with the same learning rate the model takes steps about 20 times shorter than an undefended one;
docs/defenses.md section 3.8 measures what that costs in ATE.

## 11. Diverged trainings

`diverged` is empty unless a training of the row went to a NaN or infinite loss; then it says which
model, at which epoch and step. A diverged training is a result, not a crash: the run goes on, prints
a `note:` line per such row on stderr, and exits 0.

- If a model of the bank diverges, the bank's other models still finish (and are cached), and the
  cell names the lowest-numbered diverged model: `shadow 4 (first of 2 diverged models of 8) at epoch 5, step
  115 (loss nan); audit on the initial weights`. The row then has the claim (`guarantee` ...
  `eps_step_claimed`), the plan (`run` rows in `results.jsonl`) and the step audit, played on the
  target's *initial* weights and its defense's initial state (a DP claim must hold at every weights,
  so a bound found there counts against the claim). Utility, membership, inversion, trajectory
  recovery and the one-run audit need a trained bank: their cells stay empty.
- If only an attack's own model diverges (the one-run audit's, say), the cell reads `audit: audit at
  epoch 2, step 9 (loss nan)`, that family's columns stay empty and the rest of the row stands.
- The plots of ATE and MIA AUC against eps mark a diverged point with an x at the top of the axes.
- A diverged job is cached like any other (its row is deterministic); a diverged model never is.
"""


def glossary_markdown(catalogue: tuple[Column, ...] | None = None) -> str:
    """docs/columns.md: the fixed prose of reports/glossary.py around one table line per column."""
    cs = columns.CATALOGUE if catalogue is None else catalogue  # read at call time: a patched catalogue counts
    check_catalogue(cs)
    lines = [f"<!-- generated from reports/columns.py and reports/glossary.py by `{REGENERATE}`:"
             " edit those, not this file -->", "", "# Table columns", "", INTRO,
             "## 1. Every column", "", "Each column's kind:", ""]
    lines += [f"- `{k}`: {v}" for k, v in KINDS.items()]
    lines += ["", "The CI gate (`reports/check.py`) tracks the columns with a direction:", ""]
    lines += [f"- `{k}`: {v}" for k, v in GATES.items()]
    lines += ["", "The tolerance below is the baseline's with one seed; with several seeds it is the larger of it and "
              "3 sd across the seeds.", "",
             "| column | kind | from (component, metric) | shown in | shown with | CI gate | meaning |",
             "|---|---|---|---|---|---|---|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in _glossary_cells(c)) + " |" for c in cs]
    return "\n".join(lines) + "\n\n" + DETAILS


def _glossary_cells(c: Column) -> list[str]:
    source = (f"`{c.source[0]}` `{c.source[1]}`" if c.source
              else "row key" if c.kind == "key" else "counted by the table")
    shown = ", ".join(["csv"] + ["summary"] * (c.summary_at is not None) + ["status"] * (c.status_at is not None))
    extra = [f"95 % interval `{c.interval[0]}`, `{c.interval[1]}`"] if c.interval else []
    extra += [f"ceiling `{c.ceiling}`"] if c.ceiling else []
    extra += [f"n = `{c.sample_size[0]}` {c.sample_size[1]}"] if c.sample_size else []
    extra += [f"n/a while `{c.resolved_by}` is too coarse"] if c.resolved_by else []
    extra += ["no ± sd"] if not c.spread and c.kind not in ("key", "text", "verdict") else []
    gate = "" if c.gate is None else f"{c.gate} {c.tolerance:g}" + (f" ({c.gate_reason})" if c.gate_reason else "")
    return [f"`{c.name}`", c.kind, source, shown, "; ".join(extra), gate, c.description]


def write_glossary(path: str | Path = DOC) -> Path:
    """Write docs/columns.md (or `path`) from the catalogue, atomically."""
    atomic_write_text(path, glossary_markdown())
    return Path(path)


if __name__ == "__main__":  # python -m reports.glossary [PATH]: writes, prints nothing (only run_audit.py draws)
    write_glossary(*sys.argv[1:2])
