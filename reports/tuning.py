"""table.md's tuning section: every trial of every job's public-data search (pipeline/tune.py), with
the chosen setting's lead over the runner-up and its interval, so a reader sees how sure each choice is,
and, for a defense searched at several eps, how its bank ATE at the highest eps compares with the lowest.

It reads the `tuning.trial` rows of results.jsonl (core/schema.py); a run without tuning gets no section.
"""
from __future__ import annotations

import math
from collections import defaultdict

from core.intervals import t_interval, welch_interval
from core.results import Row
from core.schema import ATE, ATE_SD, TUNING, TUNING_TRIAL, UTILITY_BANK, trial_metric
from reports.markdown import STALE_NOTE, markdown_table, number, row_label

HEAD = ("job", "seed", "chosen", "lead over the runner-up, m [95 %]", "n", "the declared defaults",
        "gain over the defaults, m [95 %]", "chosen / defaults [95 %]", "bank ATE at the choice, m [95 %], models",
        "trials: validation ATE, m (lowest first)")


def _trials(metrics: dict[str, object]) -> list[tuple[str, float, str]]:
    """(setting, validation ATE, where it diverged) of each trial, in trial order."""
    out = []
    i = 0
    while trial_metric(i, "setting") in metrics:
        ate = metrics.get(trial_metric(i, "val_ate"))
        value = float(ate) if isinstance(ate, int | float) or ate == "inf" else math.nan
        out.append((str(metrics[trial_metric(i, "setting")]), value, str(metrics.get(trial_metric(i, "failed")) or "")))
        i += 1
    return out


def _trial_text(setting: str, ate: float, failed: str) -> str:
    if failed or not math.isfinite(ate):
        return f"{setting}: diverged"
    return f"{setting}: {ate:.2f}"


def tuning_rows(rows: list[Row]) -> list[list[str]]:
    """One line of cells (`HEAD`) per job that ran a search, in first-seen order; [] when none did."""
    trial: dict[tuple, dict[str, object]] = defaultdict(dict)
    summary: dict[tuple, dict[str, object]] = defaultdict(dict)
    bank: dict[tuple, dict[str, object]] = defaultdict(dict)
    for r in rows:
        key = (r.defense, r.eps_target, r.seed)
        if r.component == TUNING_TRIAL:
            trial[key][r.metric] = r.value
        elif r.component == TUNING:
            summary[key][r.metric] = r.value
        elif r.component == UTILITY_BANK:
            bank[key][r.metric] = r.value
    body = []
    for key in trial:
        s = summary.get(key, {})
        trials = sorted(_trials(trial[key]), key=lambda t: (not math.isfinite(t[1]), t[1]))
        lead = s.get("lead")
        lead_text = "--" if not isinstance(lead, float) else \
            f"{number(lead)} [{number(s.get('lead_lo'))}, {number(s.get('lead_hi'))}]"
        n = s.get("n_public_val")
        body.append([row_label(key[0], key[1]), str(key[2]), str(s.get("tuned", "--")), lead_text,
                     f"{n:.0f}" if isinstance(n, float) else "--", str(s.get("defaults", "--")),
                     *_gain_cells(s), _bank_cell(bank.get(key, {})), "; ".join(_trial_text(*t) for t in trials)])
    return body


def _gain_cells(s: dict[str, object]) -> list[str]:
    """The gain and ratio cells: "--" when no trial ran the defaults (or an older run did not record it)."""
    gain, ratio = s.get("gain"), s.get("ratio")
    if not isinstance(gain, float) or not isinstance(ratio, float):
        return ["--", "--"]
    ends = (f"[{number(s.get('ratio_lo'))}, {number(s.get('ratio_hi'))}]" if isinstance(s.get("ratio_lo"), float)
            else "[unbounded]")
    return [f"{number(gain)} [{number(s.get('gain_lo'))}, {number(s.get('gain_hi'))}]", f"{number(ratio)} {ends}"]


def _bank_cell(b: dict[str, object]) -> str:
    """The job's bank ATE (trained at the chosen setting, scored on the test recordings) with the t
    interval over its models; "--" without a bank ATE (a diverged bank)."""
    mean, spread = b.get(ATE[1]), _bank_spread(b)
    if not isinstance(mean, float):
        return "--"
    if spread is None:
        return f"{number(mean)}"
    lo, hi = t_interval(*spread)
    return f"{number(mean)} [{number(lo)}, {number(hi)}], {spread[2]}"


INTRO = ("Public-data tuning (docs/defenses.md section 6): every trial's ATE on the n tuning-validation "
         "recordings. The lead is the runner-up's ATE minus the chosen one's, paired per recording; an "
         "interval that holds 0 means the search could not tell its two best settings apart. Where a trial "
         "ran the declared defaults (the setting `--tune off` runs), the gain is the defaults' ATE minus "
         "the chosen one's, paired the same way, and the ratio the chosen mean ATE over the defaults' "
         "(Fieller's interval); elsewhere they are --. The bank ATE is what the choice bought on the test "
         "recordings, which the search never reads: the job's bank, trained at the chosen setting.")


TREND_INTRO = ("Where one defense was searched at several eps (per seed), its bank ATE at the highest eps "
               "against the lowest, with Welch's 95 % interval, and the gap in units of the larger of the two "
               "banks' sds over their models:")


def _bank_spread(b: dict[str, object]) -> tuple[float, float, int] | None:
    """(mean, sd, models) of a job's bank ATE; None without two models and a finite sd."""
    mean, sd, n = (b.get(k) for k in (ATE[1], ATE_SD[1], "n_models"))
    if not all(isinstance(v, float) and math.isfinite(v) for v in (mean, sd, n)) or float(n) < 2:
        return None
    return float(mean), float(sd), int(n)


def eps_trend_lines(rows: list[Row]) -> list[str]:
    """For each (defense, seed) searched at two or more eps with a bank at each: the bank ATE at its
    highest eps minus that at its lowest (Welch), and that gap over the larger bank sd."""
    searched = {(r.defense, r.eps_target, r.seed) for r in rows if r.component == TUNING_TRIAL}
    bank: dict[tuple, dict[str, object]] = defaultdict(dict)
    for r in rows:
        if r.component == UTILITY_BANK and (r.defense, r.eps_target, r.seed) in searched:
            bank[(r.defense, r.eps_target, r.seed)][r.metric] = r.value
    by_defense: dict[tuple, dict[float, tuple[float, float, int]]] = defaultdict(dict)
    for (defense, eps, seed), b in bank.items():
        spread = _bank_spread(b)
        if eps is not None and spread is not None:
            by_defense[(defense, seed)][eps] = spread
    lines = []
    for (defense, seed), at in by_defense.items():
        if len(at) < 2:
            continue
        low, high = min(at), max(at)
        d, lo, hi = welch_interval(at[high], at[low])
        sd = max(at[high][1], at[low][1])
        how = "a fall" if d < 0 else "a rise"
        units = f"{abs(d) / sd:.2f} times" if sd > 0 else "an unbounded multiple of"
        lines.append(f"- `{defense}` (seed {seed}): bank ATE at eps {high:g} minus eps {low:g}: {d:+.2f} m "
                     f"[{lo:+.2f}, {hi:+.2f}], {how} of {units} the larger bank sd ({sd:.2f} m; "
                     f"{at[high][2]} and {at[low][2]} models).")
    return lines


def tuning_block(rows: list[Row]) -> str:
    """table.md's section, or "" when no row holds a search trial."""
    body = tuning_rows(rows)
    trend = eps_trend_lines(rows)
    tail = "\n" + TREND_INTRO + "\n\n" + "\n".join(trend) + "\n" if trend else ""
    return f"\n{INTRO}\n\n" + markdown_table(HEAD, body) + tail if body else ""


def tuning_doc_block(rows: list[Row], source: str, *, stale: bool) -> str:
    """The generated block `tuning FOLDER` of the docs: the section above for the kept folders under `source`."""
    body = tuning_rows(rows)
    lines = [f"From the kept folders under `{source}` (how each was made: its NOTES.md). {INTRO}", ""]
    lines += [markdown_table(HEAD, body).rstrip("\n")] if body else ["No job of these folders ran a search."]
    trend = eps_trend_lines(rows)
    lines += ["", TREND_INTRO, "", *trend] if trend else []
    if stale:
        lines += ["", STALE_NOTE]
    return "\n".join(lines) + "\n"
