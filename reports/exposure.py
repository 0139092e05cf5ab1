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
import dataclasses
import io
from pathlib import Path
from typing import Any

import numpy as np

from core.intervals import clopper_pearson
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


@dataclasses.dataclass(frozen=True, kw_only=True)
class Exposure:
    """One row's exposure under the rule above: the headline attack, its threshold, the counts, the
    most member-like member recordings and the subjects ranked by their exposed share."""

    label: str
    attack: str
    threshold: float
    n_exposed: int
    n_members: int
    n_nonmembers: int
    recordings: tuple[tuple[int, int, str, float, bool], ...]  # (target, recording, subject, score, exposed)
    subjects: tuple[tuple[str, int, int], ...]  # (subject, exposed member scores, member scores)
    above_all: int = 0  # member scores above every non-member score: the TPR at 0 % FPR is above_all / n_members

    def tpr_at_zero(self) -> tuple[float, float, float]:
        """(TPR at 0 % FPR, its 95 % Clopper-Pearson interval): always resolved, since the threshold
        above every non-member score has FPR 0 on this sample."""
        k, n = self.above_all, self.n_members
        if n == 0:
            return float("nan"), float("nan"), float("nan")
        lo, hi = clopper_pearson(k, n)
        return k / n, lo, hi

    def tpr_text(self) -> str:
        rate, lo, hi = self.tpr_at_zero()
        return (f"TPR at 0 % FPR: {self.above_all} of {self.n_members} member scores above every non-member score "
                f"({rate:.1%} [{lo:.1%}, {hi:.1%}])")


def exposures(arrays: dict[tuple[str, float | None], dict[str, Any]], top: int = TOP) -> list[Exposure]:
    """Every row with per-recording scores, in the arrays' order."""
    out = []
    for (defense, eps), arr in arrays.items():
        if ARRAY_MIA_SCORES not in arr:
            continue
        s = arr[ARRAY_MIA_SCORES]
        head = np.asarray(s["scores"][s["headline"]], dtype=float)
        member = np.asarray(s["member"], dtype=bool)
        thr, hit = exposed(s)
        order = [i for i in np.argsort(-head, kind="stable") if member[i]][:top]
        subjects = sorted({s["subject"][i] for i in range(len(head)) if member[i]})
        share = {u: (int(sum(hit[i] for i in range(len(head)) if member[i] and s["subject"][i] == u)),
                     sum(1 for i in range(len(head)) if member[i] and s["subject"][i] == u)) for u in subjects}
        ranked = sorted(subjects, key=lambda u: (-share[u][0] / share[u][1], u))[:top]
        out.append(Exposure(
            label=defense if eps is None else f"{defense} eps={eps:g}", attack=str(s["headline"]), threshold=thr,
            n_exposed=int(hit.sum()), n_members=int(member.sum()), n_nonmembers=int((~member).sum()),
            recordings=tuple((int(s["target"][i]), int(s["recording"][i]), str(s["subject"][i]), float(head[i]),
                              bool(hit[i])) for i in order),
            subjects=tuple((u, *share[u]) for u in ranked),
            above_all=int((head[member] > head[~member].max()).sum()) if (~member).any() else int(member.sum())))
    return out


RULE = (f"a member recording is exposed when the headline attack scores it above the threshold that {FPR:.0%} "
        "of the row's non-member scores exceed (pooled over its targets)")


def exposure_md(arrays: dict[tuple[str, float | None], dict[str, Any]]) -> str:
    """Per row: the rule, the most member-like members, and the subjects ranked by their exposed share."""
    parts = [f"# Per-recording exposure\n\nRule: {RULE}. Scores of every attack: mia_scores.csv.\n"]
    for e in exposures(arrays):
        lines = [f"\n## {e.label} ({e.attack}; threshold {e.threshold:.4g}; {e.n_exposed} of {e.n_members} "
                 f"member scores exposed, {e.n_nonmembers} non-member scores)\n", f"{e.tpr_text()}.\n",
                 "| target | recording | subject | score | exposed |", "|---|---|---|---|---|"]
        lines += [f"| {t} | {r} | {u} | {v:.4g} | {'yes' if x else 'no'} |" for t, r, u, v, x in e.recordings]
        lines += ["", "| subject | exposed member scores |", "|---|---|"]
        lines += [f"| {u} | {k} of {n} |" for u, k, n in e.subjects]
        parts.append("\n".join(lines) + "\n")
    return "".join(parts)


def write_exposure(arrays: dict[tuple[str, float | None], dict[str, Any]], out_dir: Path) -> list[Path]:
    """mia_scores.csv and exposure.md, when some row has per-recording scores (atomic writes)."""
    if not any(ARRAY_MIA_SCORES in arr for arr in arrays.values()):
        return []
    atomic_write_text(out_dir / "mia_scores.csv", scores_csv(arrays))
    atomic_write_text(out_dir / "exposure.md", exposure_md(arrays))
    return [out_dir / "mia_scores.csv", out_dir / "exposure.md"]
