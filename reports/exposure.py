"""Per-recording exposure (docs/usage.md section 2): `mia_scores.csv` and `exposure.md`.

`mia_scores.csv` holds one line per (defense, eps, target model, recording) of the run's first seed:
the recording's subject, whether it is a member of that target, the recording-level score of every
membership attack, and its rank under the headline attack within that target (1 = scored most
member-like). `exposure.md` says, per row, which members and subjects the headline attack singles
out, by one stated rule: a member recording is *exposed* when its score exceeds the threshold that
lets through `FPR` of that row's non-member scores (pooled over the targets, the same pool as the
headline AUC); a subject's exposure is the share of its member recordings that are exposed, with the
count. The rule reads the labels, as any evaluation does; it chooses nothing that the attack uses.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from core.io import atomic_write_text
from core.schema import ARRAY_MIA_SCORES

FPR = 0.05  # a few hundred non-member scores resolve 5 %, not 1 %
TOP = 5


def _ranks(scores: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rank of each score within its target (1 = highest; ties share the first rank of their run)."""
    out = np.zeros(len(scores), dtype=int)
    for t in np.unique(target):
        sel = np.flatnonzero(target == t)
        order = np.argsort(-scores[sel], kind="stable")
        ranks = np.empty(len(sel), dtype=int)
        ranks[order] = np.arange(1, len(sel) + 1)
        out[sel] = ranks
    return out


def scores_csv(arrays: dict[tuple[str, float | None], dict[str, Any]]) -> str:
    """The CSV text of every row's per-recording scores (rows without them are left out)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    attacks = sorted({a for arr in arrays.values() if ARRAY_MIA_SCORES in arr for a in arr[ARRAY_MIA_SCORES]["scores"]})
    writer.writerow(["defense", "eps", "target", "recording", "subject", "member", *attacks, "headline", "rank"])
    for (defense, eps), arr in arrays.items():
        if ARRAY_MIA_SCORES not in arr:
            continue
        s = arr[ARRAY_MIA_SCORES]
        head = np.asarray(s["scores"][s["headline"]], dtype=float)
        ranks = _ranks(head, np.asarray(s["target"]))
        for i in range(len(head)):
            cells = [f"{float(s['scores'][a][i]):.6g}" if a in s["scores"] else "" for a in attacks]
            writer.writerow([defense, "" if eps is None else f"{eps:g}", int(s["target"][i]), int(s["recording"][i]),
                             s["subject"][i], int(bool(s["member"][i])), *cells, s["headline"], int(ranks[i])])
    return buf.getvalue()


def exposed(s: dict[str, Any], fpr: float = FPR) -> tuple[float, np.ndarray]:
    """(threshold, exposed flag per line): members above the (1 - fpr) quantile of non-member scores."""
    head = np.asarray(s["scores"][s["headline"]], dtype=float)
    member = np.asarray(s["member"], dtype=bool)
    non = np.sort(head[~member])
    if non.size == 0:
        return float("inf"), np.zeros(len(head), dtype=bool)
    k = int(np.ceil((1.0 - fpr) * non.size)) - 1  # at most fpr of the non-members lie above it
    thr = float(non[min(max(k, 0), non.size - 1)])
    return thr, member & (head > thr)


def exposure_md(arrays: dict[tuple[str, float | None], dict[str, Any]]) -> str:
    """Per row: the rule, the most member-like members, and the subjects ranked by their exposed share."""
    parts = [f"# Per-recording exposure\n\nRule: a member recording is exposed when the headline attack scores it "
             f"above the threshold that {FPR:.0%} of the row's non-member scores exceed (pooled over its targets). "
             f"Scores of every attack: mia_scores.csv.\n"]
    for (defense, eps), arr in arrays.items():
        if ARRAY_MIA_SCORES not in arr:
            continue
        s = arr[ARRAY_MIA_SCORES]
        head = np.asarray(s["scores"][s["headline"]], dtype=float)
        member = np.asarray(s["member"], dtype=bool)
        thr, hit = exposed(s)
        label = defense if eps is None else f"{defense} eps={eps:g}"
        lines = [f"\n## {label} ({s['headline']}; threshold {thr:.4g}; {int(hit.sum())} of {int(member.sum())} "
                 f"member scores exposed, {int((~member).sum())} non-member scores)\n",
                 "| target | recording | subject | score | exposed |", "|---|---|---|---|---|"]
        top = [i for i in np.argsort(-head, kind="stable") if member[i]][:TOP]
        lines += [f"| {int(s['target'][i])} | {int(s['recording'][i])} | {s['subject'][i]} | {head[i]:.4g} | "
                  f"{'yes' if hit[i] else 'no'} |" for i in top]
        subjects = sorted({s["subject"][i] for i in range(len(head)) if member[i]})
        share = {u: (sum(hit[i] for i in range(len(head)) if member[i] and s["subject"][i] == u),
                     sum(1 for i in range(len(head)) if member[i] and s["subject"][i] == u)) for u in subjects}
        ranked = sorted(subjects, key=lambda u: (-share[u][0] / share[u][1], u))[:TOP]
        lines += ["", "| subject | exposed member scores |", "|---|---|"]
        lines += [f"| {u} | {share[u][0]} of {share[u][1]} |" for u in ranked]
        parts.append("\n".join(lines) + "\n")
    return "".join(parts)


def write_exposure(arrays: dict[tuple[str, float | None], dict[str, Any]], out_dir: Path) -> list[Path]:
    """mia_scores.csv and exposure.md, when some row has per-recording scores (atomic writes)."""
    if not any(ARRAY_MIA_SCORES in arr for arr in arrays.values()):
        return []
    atomic_write_text(out_dir / "mia_scores.csv", scores_csv(arrays))
    atomic_write_text(out_dir / "exposure.md", exposure_md(arrays))
    return [out_dir / "mia_scores.csv", out_dir / "exposure.md"]
