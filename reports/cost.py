"""What a row costs: the wall time of each phase of each job of some kept run folders, side by side
(docs/findings.md, the `cost FOLDER` generated block).

A job records the seconds of each of its phases (`core.schema.phase_metric`): the bank (which
includes the target's own training, shown apart), the utility evaluation, and each attack family;
`run/wall_s` is the whole job, so the phases sum to a little less (splitting, set-up, writing). A
job read from the job cache keeps the times of the run that computed it and is marked so. The
folders may come from different commits and profiles; the block names both, since a time is a
measurement of one machine and one version, never reproduced (docs/results.md section 4).
"""
from __future__ import annotations

from core.results import Row
from core.schema import JOB_FROM_CACHE, RUN, WALL_S, phase_metric
from reports.markdown import markdown_table, number
from reports.notes import KeptFolder

PHASES = ("bank", "target_training", "utility", "mia", "gia", "tra", "audit")  # the order of a job
HEAD = ("folder", "commit", "profile", "job", "bank, s", "of it the target, s", "utility, s", "MIA, s", "GIA, s",
        "TRA, s", "audit, s", "wall, s")


def job_times(rows: tuple[Row, ...]) -> dict[tuple, dict[str, float]]:
    """{(defense, eps, seed): {phase or "wall" or "cached": value}} of one folder's rows."""
    metric_of = {phase_metric(p): p for p in PHASES}
    out: dict[tuple, dict[str, float]] = {}
    for r in rows:
        key = (r.defense, r.eps_target, r.seed)
        if not isinstance(r.value, float):
            continue
        if r.component == RUN and r.metric in metric_of:
            out.setdefault(key, {})[metric_of[r.metric]] = r.value
        elif (r.component, r.metric) == WALL_S:
            out.setdefault(key, {})["wall"] = r.value
        elif (r.component, r.metric) == JOB_FROM_CACHE:
            out.setdefault(key, {})["cached"] = r.value
    return out


def cost_block(folders: list[KeptFolder], source: str) -> str:
    """The generated block: one line per job of each folder, in the folders' order."""
    body = []
    for f in folders:
        commit = str((f.provenance or {}).get("commit") or "")[:7] or "--"
        profile = str(f.config.get("profile", "--"))
        for (defense, eps, seed), t in sorted(job_times(f.rows).items(), key=lambda kv: (kv[0][0], kv[0][2])):
            job = defense if eps is None else f"{defense} eps={eps:g}"
            job += f", seed {seed}" + (" (from the job cache)" if t.get("cached") else "")
            body.append([f"`{f.path}`", f"`{commit}`", profile, job, *(number(t.get(p), 0) for p in PHASES),
                         number(t.get("wall"), 0)])
    lines = [f"From the kept folders under `{source}` (how each was made: its NOTES.md). Seconds of wall time on "
             "the machine that made each folder; the target trains inside the bank; `--`: the phase did not run "
             "(a diverged bank trains nothing after it diverges, and its audit runs on the initial weights).", "",
             markdown_table(HEAD, body).rstrip("\n")]
    return "\n".join(lines) + "\n"
