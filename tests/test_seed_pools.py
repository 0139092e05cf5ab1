"""Scores pooled over a row's seeds: the headline MIA (attacks/mia/seeds.py), the calibrated TRA
(attacks/tra/evaluate.py) and the pipeline's pooled rows (pipeline.run.seed_pool_rows)."""
from __future__ import annotations

import numpy as np
import pytest

from attacks.mia.seeds import pool_seeds
from attacks.stats import auc, rate_intervals
from attacks.tra.evaluate import pool_seeds as pool_tra_seeds
from core.results import Row
from core.schema import ARRAY_MIA_SCORES, ARRAY_TRA_SCORES, MIA_SEEDS, TRA_SEEDS
from pipeline.run import seed_pool_rows
from reports.table import build_table


def scores(rng: np.random.Generator, *, shift: float, targets: int = 4, recordings: int = 40) -> dict:
    """One seed's `recording_scores`: every target scores every recording, half of them members."""
    t = np.repeat(np.arange(targets), recordings)  # (targets * recordings,)
    r = np.tile(np.arange(recordings), targets)  # (targets * recordings,)
    member = np.concatenate([rng.permutation(recordings) < recordings // 2 for _ in range(targets)])
    s = rng.normal(size=t.size) + shift * member
    return {"target": t, "recording": r, "member": member, "subject": ["s"] * t.size,
            "scores": {"lira_rec": s, "loss": -s}, "headline": "lira_rec"}


def test_the_pooled_auc_is_that_of_every_seeds_scores_together():
    rng = np.random.default_rng(0)
    runs = [scores(rng, shift=1.0) for _ in range(3)]
    runs[1]["scores"]["lira_rec"][:5] = np.nan  # a pair the attack did not score is left out
    out = pool_seeds(runs, rng=np.random.default_rng(1), n_boot=200)
    keep = [np.isfinite(r["scores"]["lira_rec"]) for r in runs]
    s = np.concatenate([r["scores"]["lira_rec"][k] for r, k in zip(runs, keep, strict=True)])
    y = np.concatenate([r["member"][k] for r, k in zip(runs, keep, strict=True)])
    assert out["auc"] == pytest.approx(auc(s, y))
    assert out["n_models"] == 12 and out["n_seeds"] == 3 and out["n_nonmembers"] == (~y).sum()
    assert out["seed_auc_min"] <= out["auc"] <= out["seed_auc_max"]
    assert out["auc_lo"] < out["auc"] < out["auc_hi"]
    assert out["attack"] == "lira_rec"
    assert out["tpr_1pct_lo"] <= out["tpr_1pct"] <= out["tpr_1pct_hi"]


def test_pooling_three_seeds_narrows_the_interval_by_about_root_three():
    rng = np.random.default_rng(2)
    runs = [scores(rng, shift=0.8) for _ in range(3)]
    first = runs[0]
    s, y = first["scores"]["lira_rec"], first["member"]
    one = rate_intervals(s, y, np.zeros_like(y), first["recording"], fprs=(0.01,), n_boot=400,
                         rng=np.random.default_rng(3), clusters=first["target"])["auc"]
    three = pool_seeds(runs, rng=np.random.default_rng(3), n_boot=400)
    assert three["auc_hi"] - three["auc_lo"] < 0.8 * (one[1] - one[0])


def test_without_signal_the_pooled_interval_holds_chance():
    """Null test: 40 experiments of 3 seeds without signal; the 95 % interval misses 0.5 at most 5 times."""
    misses = 0
    for k in range(40):
        rng = np.random.default_rng([7, k])
        out = pool_seeds([scores(rng, shift=0.0) for _ in range(3)], rng=rng, n_boot=200)
        misses += not out["auc_lo"] <= 0.5 <= out["auc_hi"]
    assert misses <= 5


def test_seeds_whose_headlines_differ_pool_the_first_seeds_attack():
    rng = np.random.default_rng(6)
    runs = [scores(rng, shift=1.0) for _ in range(2)]
    runs[1]["headline"] = "loss"  # its own choice differed: its scores of the first seed's attack are pooled
    out = pool_seeds(runs, rng=np.random.default_rng(1), n_boot=100)
    s = np.concatenate([r["scores"]["lira_rec"] for r in runs])
    y = np.concatenate([r["member"] for r in runs])
    assert out["attack"] == "lira_rec" and out["auc"] == pytest.approx(auc(s, y))
    del runs[1]["scores"]["lira_rec"]
    with pytest.raises(ValueError, match="no scores of 'lira_rec'"):
        pool_seeds(runs, rng=rng)


def test_one_run_or_one_class_is_refused():
    rng = np.random.default_rng(4)
    with pytest.raises(ValueError, match=">= 2 runs"):
        pool_seeds([scores(rng, shift=1.0)], rng=rng)
    run = scores(rng, shift=1.0)
    run["member"] = np.ones_like(run["member"])
    with pytest.raises(ValueError, match="one class"):
        pool_seeds([run, run], rng=rng)


def tra_scores(rng: np.random.Generator, *, shift: float, targets: int = 3, pairs: int = 30) -> dict:
    """One seed's `pair_scores` (attacks/tra/evaluate.py): every game's members, then its non-members."""
    n = targets * pairs
    subject = np.array([f"s{k % 6}" for k in range(n)])
    target = np.repeat(np.arange(targets), pairs)
    score = np.r_[rng.normal(size=n) + shift, rng.normal(size=n)]
    score[3] = np.nan  # a segment without a reference model is left out
    return {"score": score, "member": np.r_[np.ones(n, bool), np.zeros(n, bool)],
            "subject": np.r_[subject, subject], "target": np.r_[target, target]}


def test_the_pooled_trajectory_auc_is_that_of_every_seeds_games_together():
    rng = np.random.default_rng(8)
    runs = [tra_scores(rng, shift=0.7) for _ in range(3)]
    out = pool_tra_seeds(runs, rng=np.random.default_rng(9), n_boot=300)
    s = np.concatenate([r["score"] for r in runs])
    y = np.concatenate([r["member"] for r in runs])
    ok = np.isfinite(s)
    assert out["auc"] == pytest.approx(auc(s[ok], y[ok]))
    assert out["n_models"] == 9 and out["auc_lo"] < out["auc"] < out["auc_hi"]
    assert "tpr_1pct" not in out  # a few hundred pairs resolve no low FPR


def test_a_games_pair_scores_survive_the_job_cache_and_arrays_pt():
    from types import SimpleNamespace

    from attacks.tra.evaluate import pair_scores
    from core.arrays import pack, unpack

    games = [SimpleNamespace(pairs=[(SimpleNamespace(rec=r), None) for r in (0, 1)], score_member=np.array([0.4, 0.1]),
                             score_nonmember=np.array([np.nan, -0.2])) for _ in range(2)]
    recordings = [SimpleNamespace(subject="s0"), SimpleNamespace(subject="s1")]
    back = unpack(pack({ARRAY_TRA_SCORES: pair_scores(games, recordings)}))[ARRAY_TRA_SCORES]
    assert list(back["subject"]) == ["s0", "s1"] * 4 and list(np.asarray(back["target"])) == [0, 0, 1, 1] * 2
    assert list(np.asarray(back["member"])) == [True] * 4 + [False] * 4
    np.testing.assert_array_equal(np.asarray(back["score"]), [0.4, 0.1, 0.4, 0.1, np.nan, -0.2, np.nan, -0.2])


def test_a_row_of_several_seeds_gets_one_pooled_reading_per_family_without_a_spread():
    from pipeline.config import from_dict, load_profile

    cfg = from_dict(load_profile("smoke"))
    rng = np.random.default_rng(5)
    arrays = [{ARRAY_MIA_SCORES: scores(rng, shift=1.0), ARRAY_TRA_SCORES: tra_scores(rng, shift=0.5)}
              for _ in range(3)]
    assert seed_pool_rows(cfg, "none", None, arrays[:1]) == []  # one seed: nothing to pool
    partial = seed_pool_rows(cfg, "none", None, [arrays[0], {ARRAY_TRA_SCORES: arrays[1][ARRAY_TRA_SCORES]}])
    assert {r.component for r in partial} == {TRA_SEEDS}  # a seed without MIA scores: no MIA pool
    rows = seed_pool_rows(cfg, "none", None, arrays)
    assert {r.component for r in rows} == {MIA_SEEDS, TRA_SEEDS} and {r.seed for r in rows} == {cfg.run.seed}
    per_seed = [Row(defense="none", eps_target=None, seed=s, component="mia.best", metric="auc", value=0.7 + 0.01 * s,
                    level="recording") for s in range(3)]
    table = build_table(per_seed + rows)
    assert table[0]["seeds"] == 3 and "mia_auc_std" in table[0]
    assert isinstance(table[0]["mia_auc_seeds"], float) and "mia_auc_seeds_std" not in table[0]
    assert isinstance(table[0]["tra_auc_seeds"], float) and table[0]["tra_seeds_models"] == 9
