"""The trajectory-recovery family's entry point: the TRA-P game (attacks/tra/evaluate.py) on the
bank's first `targets` models, each in turn playing target, pooled.

For target t, members are t's training recordings; non-members are the pool and test recordings t
did not train on (docs/methods.md section 4.1). The attacker queries t's predictions only; for the
calibrated trajectory-level MIA it also queries up to `n_reference` shadow models that did not train
on the segment's recording (OUT models, as LiRA's offline attack).
"""
from __future__ import annotations

import numpy as np

from attacks.bank import Bank, FamilyResult
from attacks.tra.evaluate import pair_scores, pool_games, run_game
from attacks.tra.game import TraConfig
from core import schema
from core.results import Measure
from core.seeds import np_rng
from targets.data.windows import WindowSet
from targets.predict import predictor

HEADLINE = ("success", "success_lo", "success_hi", "advantage", "advantage_lo", "advantage_hi", "p", "auc",
            "auc_lo", "auc_hi", "success_nonmember", "n_pairs")


def data_stride(windows: WindowSet) -> int:
    """The frames between consecutive training windows of a recording (the windowing stride)."""
    same = windows.rec[1:] == windows.rec[:-1]
    steps = np.diff(windows.start)[same]
    return int(steps.min()) if steps.size else 1


def run_family(bank: Bank, cfg: TraConfig) -> FamilyResult:
    """Pooled headline ('tra': success, advantage, tra_p, calibrated AUC, with intervals), every scalar
    ('tra.detail'), one recovered segment."""
    recs = bank.windows.recordings
    keep = bank.splits.keep  # (K, R): which model trained on which recording
    heldout = np.concatenate([bank.splits.pool, bank.splits.test])
    preds = [predictor(m.model) for m in bank.models]
    grid = data_stride(bank.windows) if cfg.align else cfg.stride
    games = []
    for t in range(min(cfg.targets, len(bank.models))):
        members = bank.splits.members(t)
        nonmembers = np.setdiff1d(heldout, members)
        rng = np_rng(bank.recipe.seed, "tra", t)

        def references(r: int, t: int = t) -> list:
            outs = [k for k in range(len(bank.models)) if k != t and not keep[k, r]]
            order = np_rng(bank.recipe.seed, "tra", "refs", t, r).permutation(outs)
            return [preds[int(k)] for k in order[:cfg.n_reference]]

        games.append(run_game(recs, preds[t], members, nonmembers, cfg, rng, references=references, grid=grid))
    found = pool_games(games, recs, cfg, np_rng(bank.recipe.seed, "tra", "boot"))
    out = [Measure(schema.TRA, k, found[f"tra_{k}" if f"tra_{k}" in found else k]) for k in HEADLINE]
    out += [Measure(schema.TRA_DETAIL, k, v) for k, v in found.items()]
    return FamilyResult(out, {schema.ARRAY_TRA: games[0].example,
                              schema.ARRAY_TRA_SCORES: pair_scores(games, recs)})
