"""The stronger membership attacks and the honesty of the MIA numbers (issue: intervals, resolution,
no choice with the target's labels, balanced references).

Known-answer tests on synthetic signals: augmented LiRA queries average out per-query noise, the
recording-level LiRA reaches the analytic AUC of a recording mean, RMIA with a held-out population
scores non-members uniformly; null tests: an attack reading only the references' keep matrix is at
chance after balancing (and far from it without); recording-bootstrap intervals cover the truth on
clustered data where a window bootstrap does not; low-FPR rates are n/a when unresolvable; the
headline attack does not move when the scored targets' labels are inverted.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats

from attacks.bank import BankSignals
from attacks.mia.base import MiaAttack, MiaConfig, Query, Signals
from attacks.mia.evaluate import leave_one_out, metrics
from attacks.mia.lira import Lira, LiraConfig
from attacks.mia.lira_rec import LiraRec, LiraRecConfig
from attacks.mia.registry import MIA_ATTACKS
from attacks.mia.rmia import Rmia, RmiaConfig
from attacks.mia.run import MiaRunConfig, run_mia
from attacks.stats import aggregate, auc
from core.errors import ConfigError
from pipeline.run import build_config


def balanced_keep(m: int, n_rec: int, rng: np.random.Generator) -> np.ndarray:
    """The harness's design: every recording in exactly m // 2 of the m models."""
    order = rng.uniform(size=(m, n_rec)).argsort(axis=0).argsort(axis=0)  # (M, R)
    return order < m // 2


def grouped(m: int = 8, n_rec: int = 200, per: int = 10, delta: float = 0.1, noise: float = 0.3,
            queries: int = 4, seed: int = 0) -> Signals:
    """phi = -log loss = difficulty_r + delta keep + noise per (model, window, query); balanced keep."""
    rng = np.random.default_rng(seed)
    keep = np.repeat(balanced_keep(m, n_rec, rng), per, axis=1)  # (M, R) -> (M, N)
    n = n_rec * per
    base = rng.normal(size=n_rec).repeat(per) + 0.3 * rng.normal(size=n)  # (N,)
    phi = base[None, :, None] + delta * keep[..., None] + noise * rng.normal(size=(m, n, queries))
    aug = np.exp(-phi)  # (M, N, A)
    pop_aug = np.exp(-(0.3 * rng.normal(size=400)[None, :, None] + rng.normal(size=400)[None, :, None]
                       + noise * rng.normal(size=(m, 400, queries))))  # (M, Z, A), phi drawn as a non-member's
    return Signals(loss=aug[..., 0], keep=keep, aug_loss=aug, groups=np.arange(n) // per, pop_loss=pop_aug[..., 0],
                   pop_aug_loss=pop_aug)


# -- reference balancing -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class KeepOnlyConfig(MiaConfig):
    """No settings."""


class KeepOnly(MiaAttack):
    """Reads nothing but the references' keep matrix: how many are IN, and which ones."""

    name = "keep_only"
    config_cls = KeepOnlyConfig

    def _score(self, query: Query, refs: Signals, rng: np.random.Generator) -> np.ndarray:
        weights = 1.0 + np.arange(refs.n_models)[:, None] / 100.0  # (K,) -> (K, 1): pattern, then count
        return (refs.keep * weights).sum(axis=0)


class KeepOnlyNoRefs(KeepOnly):
    """The same reader, declaring that it needs no references (as `loss` does)."""

    name = "keep_only_no_refs"
    min_references = 0


def keep_reader_bank(seed: int) -> Signals:
    """8 models, 1500 one-window recordings, every recording IN for exactly 4 models: among the
    others a member is IN for 3 and a non-member for 4, so unbalanced references reveal membership."""
    m, n_rec = 8, 1500
    return Signals(loss=np.ones((m, n_rec)), keep=balanced_keep(m, n_rec, np.random.default_rng(seed)),
                   groups=np.arange(n_rec))


@pytest.mark.parametrize("attack", [KeepOnly, KeepOnlyNoRefs])
def test_an_attack_reading_only_the_reference_keep_matrix_is_at_chance(attack: type[MiaAttack]) -> None:
    sig = keep_reader_bank(seed=0)
    targets = [0, 1, 2, 3]
    s = np.concatenate([attack().score(sig, t, seed=0) for t in targets])
    y = np.concatenate([sig.keep[t] for t in targets])
    # 6000 pooled scores: the sd of a null AUC is about 0.008; tolerance 0.03 (about 4 sd). With no
    # references declared, balancing used to be skipped, and this reader scored AUC 0.
    assert abs(auc(s, y) - 0.5) < 0.03
    # without balancing the same statistic is a near-perfect (inverted) membership oracle
    raw = np.concatenate([attack()._score(Query.of(sig, t), sig.without(t), np.random.default_rng(t))
                          for t in targets])
    assert auc(raw, y) < 0.1


# -- augmented queries, recording level, held-out population ----------------------------------------
def test_augmented_queries_average_out_query_noise() -> None:
    sig = grouped(m=64, delta=0.25, noise=0.5, seed=1)  # 64 models: little fitting error
    y = sig.keep[0]
    single = auc(Lira(LiraConfig(queries="single")).score(sig, 0, seed=0), y)
    per_query = auc(Lira(LiraConfig(queries="per_query")).score(sig, 0, seed=0), y)
    multi = auc(Lira(LiraConfig(queries="multivariate")).score(sig, 0, seed=0), y)
    # window-level signal delta against query noise 0.5 (1 query) or 0.5 / 2 (mean of 4): analytic
    # AUCs Phi(0.25 / (0.5 sqrt 2)) = 0.64 and Phi(0.25 / (0.25 sqrt 2)) = 0.76. The fitted Gaussians
    # (32 references a side) only lose power: over balancing seeds 0-7 the AUCs were 0.614-0.619 and
    # 0.719-0.722. 2000 windows: the sd of an AUC is about 0.012, so 0.03 above (2.5 sd) and 0.06 below.
    assert single < per_query - 0.05 and single < multi - 0.05
    for got, analytic in ((single, stats.norm.cdf(0.25 / (0.5 * np.sqrt(2)))),
                          (per_query, stats.norm.cdf(0.25 / (0.25 * np.sqrt(2))))):
        assert analytic - 0.06 < got < analytic + 0.03
    with pytest.raises(ValueError, match="aug_loss"):
        Lira(LiraConfig(queries="per_query")).score(dataclasses.replace(sig, aug_loss=None), 0, seed=0)


def test_recording_level_lira_reaches_the_analytic_auc_of_a_recording_mean() -> None:
    per, delta, noise = 10, 0.1, 0.3
    sig = grouped(m=64, per=per, delta=delta, noise=noise, queries=1, seed=2)
    sig = dataclasses.replace(sig, aug_loss=None)
    res = leave_one_out(LiraRec(), sig, [0, 1, 2, 3], n_pseudo=2, n_boot=200)["recording"]
    # the recording mean of phi has noise sd noise / sqrt(per) and a shift delta for members
    want = stats.norm.cdf(delta / (np.sqrt(2) * noise / np.sqrt(per)))  # 0.77
    assert abs(res["auc"] - want) < 0.04, (res["auc"], want)  # 800 pooled recordings: sd about 0.02
    window_then_mean = leave_one_out(Lira(), sig, [0, 1, 2, 3], n_pseudo=2, n_boot=200)["recording"]
    assert res["auc"] > window_then_mean["auc"] - 0.02
    with pytest.raises(ValueError, match="recording-level membership"):
        mixed = dataclasses.replace(sig, groups=np.arange(sig.n_examples) // (per + 3))
        LiraRec().score(mixed, 0, seed=0)
    with pytest.raises(ValueError, match="groups"):
        LiraRec().score(dataclasses.replace(sig, groups=None), 0, seed=0)
    off = LiraRec(LiraRecConfig(mode="offline")).score(sig, 0, seed=0)
    assert auc(off, sig.keep[0]) > 0.7


def test_rmia_with_a_heldout_population_scores_nonmembers_uniformly() -> None:
    sig = grouped(n_rec=300, per=1, delta=0.4, noise=0.3, seed=3)
    y = sig.keep[0]
    held = Rmia(RmiaConfig(population="heldout")).score(sig, 0, seed=0)
    pool = Rmia(RmiaConfig(population="pool")).score(sig, 0, seed=0)
    # a non-member's ratio is distributed like a population point's: its score ~ U(0, 1)
    assert abs(held[~y].mean() - 0.5) < 0.06
    assert auc(held, y) > 0.7 and abs(auc(held, y) - auc(pool, y)) < 0.05
    with pytest.raises(ValueError, match="pop_loss"):
        Rmia(RmiaConfig(population="heldout")).score(dataclasses.replace(sig, pop_loss=None), 0, seed=0)


def test_rmia_reads_the_augmented_queries_of_x_and_of_z() -> None:
    sig = grouped(n_rec=600, per=1, delta=0.25, noise=0.5, seed=5)
    y = sig.keep[0]
    auto = Rmia(RmiaConfig(population="heldout")).score(sig, 0, seed=0)
    first = Rmia(RmiaConfig(population="heldout", queries="first")).score(sig, 0, seed=0)
    # "first" is the unrotated window alone: the same scores as on signals without the queries
    bare = dataclasses.replace(sig, aug_loss=None, pop_aug_loss=None)
    np.testing.assert_array_equal(first, Rmia(RmiaConfig(population="heldout")).score(bare, 0, seed=0))
    # the queries are read as their mean loss, for the examples and the population alike
    means = dataclasses.replace(sig, loss=sig.aug_loss.mean(-1), pop_loss=sig.pop_aug_loss.mean(-1),
                                aug_loss=None, pop_aug_loss=None)
    np.testing.assert_allclose(auto, Rmia(RmiaConfig(population="heldout")).score(means, 0, seed=0), atol=1e-12)
    # 4 queries halve the per-query noise (0.5 -> 0.25): analytic window AUCs 0.64 and 0.76 as for LiRA;
    # 600 windows, sd of an AUC about 0.023: 0.06 apart is 2.6 sd of the difference
    assert auc(auto, y) > auc(first, y) + 0.06
    # a non-member's ratio is still distributed like a population point's: scores ~ U(0, 1)
    assert abs(auto[~y].mean() - 0.5) < 0.06
    no_pop = dataclasses.replace(sig, pop_aug_loss=None)
    np.testing.assert_array_equal(Rmia(RmiaConfig(population="heldout")).score(no_pop, 0, seed=0), first)
    with pytest.raises(ValueError, match="pop_aug_loss"):
        Rmia(RmiaConfig(population="heldout", queries="mean")).score(no_pop, 0, seed=0)
    with pytest.raises(ConfigError, match="queries"):
        RmiaConfig(queries="median")


def test_pooled_numbers_keep_each_targets_auc_and_the_chosen_aggregation() -> None:
    sig = grouped(m=8, n_rec=120, per=8, delta=0.2, noise=0.3, queries=1, seed=6)
    sig = dataclasses.replace(sig, aug_loss=None, pop_aug_loss=None)
    targets = [0, 1, 2]
    loo = leave_one_out(Lira(), sig, targets, n_pseudo=2, n_boot=200)
    for level in ("window", "recording"):
        per = [leave_one_out(Lira(), sig, [t], n_pseudo=2, n_boot=200)[level]["auc"] for t in targets]
        assert loo[level]["auc_target_min"] == pytest.approx(min(per))
        assert loo[level]["auc_target_max"] == pytest.approx(max(per))
        assert loo[level]["auc_target_mean"] == pytest.approx(np.mean(per))
    assert loo["window"]["aggregations"] == ["mean"] * 3
    assert set(loo["recording"]["aggregations"]) <= {"mean", "trim20", "top25"}


def test_recording_aggregation_is_chosen_on_pseudo_targets_without_the_target_labels() -> None:
    # heavy-tailed window noise (Student t, 1.5 dof): a few wild windows per recording swamp the mean
    # of LiRA's window scores; the trimmed mean drops them. On the pseudo-targets the AUCs were 0.75
    # (mean), 0.92 (trim20) and 0.68 (top25)
    rng = np.random.default_rng(7)
    m, n_rec, per = 8, 200, 16
    keep = np.repeat(balanced_keep(m, n_rec, rng), per, axis=1)  # (M, R) -> (M, N)
    phi = rng.normal(size=n_rec * per)[None] + 0.5 * keep + 0.3 * rng.standard_t(1.5, size=(m, n_rec * per))
    sig = Signals(loss=np.exp(-np.clip(phi, -30, 30)), keep=keep, groups=np.arange(n_rec * per) // per)
    got = leave_one_out(Lira(), sig, [0], n_pseudo=3, n_boot=200)["recording"]
    assert got["aggregations"] == ["trim20"]
    mean_only = auc(aggregate(Lira().score(sig, 0, seed=0), sig.groups)[0], keep[0][::per])
    assert got["auc"] > mean_only + 0.05
    flipped = sig.keep.copy()
    flipped[0] = ~flipped[0]  # the scored target's labels inverted: the choice must not move
    again = leave_one_out(Lira(), dataclasses.replace(sig, keep=flipped), [0], n_pseudo=3, n_boot=200)["recording"]
    assert again["aggregations"] == ["trim20"] and again["auc"] == pytest.approx(1 - got["auc"])


# -- intervals and resolution --------------------------------------------------------------------------
def test_recording_bootstrap_covers_the_null_where_a_window_bootstrap_does_not() -> None:
    rng = np.random.default_rng(4)
    n_rec, per, trials = 40, 10, 60
    cover_rec = cover_win = 0
    for _ in range(trials):
        g = np.arange(n_rec * per) // per
        y = np.repeat(rng.random(n_rec) < 0.5, per)
        if y.all() or not y.any():
            y[:per] = ~y[:per]
        s = np.repeat(rng.normal(size=n_rec), per) + 0.3 * rng.normal(size=n_rec * per)  # no signal
        for units, hit in ((g, "rec"), (np.arange(g.size), "win")):
            r = metrics(s, y, s > 0, units, fprs=(0.01,), n_boot=200, alpha=0.05, rng=rng)
            inside = r["auc_lo"] <= 0.5 <= r["auc_hi"]
            cover_rec += inside and hit == "rec"
            cover_win += inside and hit == "win"
    assert cover_rec / trials >= 0.85  # nominal 0.95, 60 trials
    assert cover_win / trials <= 0.6  # windows of a recording are not independent


def test_low_fpr_rates_are_nan_where_the_sample_cannot_resolve_them() -> None:
    rng = np.random.default_rng(5)
    for n_neg, resolved in ((60, False), (150, True)):
        y = np.r_[np.ones(100, bool), np.zeros(n_neg, bool)]
        s = rng.normal(size=y.size) + 2 * y
        r = metrics(s, y, s > 1, np.arange(y.size), fprs=(0.01, 0.001), n_boot=200, alpha=0.05, rng=rng)
        assert r["fpr_min"] == pytest.approx(1 / n_neg)
        assert np.isnan(r["tpr_at_0.001_fpr"]["tpr"])
        assert np.isnan(r["tpr_at_0.01_fpr"]["tpr"]) != resolved
        assert 0 <= r["tpr_at_fpr_min"]["lo"] <= r["tpr_at_fpr_min"]["tpr"] <= r["tpr_at_fpr_min"]["hi"] <= 1
        assert r["n_nonmembers"] == n_neg == r["n_nonmember_recordings"]


def test_a_nominal_fpr_equal_to_fpr_min_keeps_both_keys() -> None:
    rng = np.random.default_rng(8)
    y = np.r_[np.ones(50, bool), np.zeros(100, bool)]  # fpr_min = 1 / 100 = the 1 % column
    s = rng.normal(size=y.size) + y
    r = metrics(s, y, s > 0.5, np.arange(y.size), fprs=(0.01, 0.001), n_boot=100, alpha=0.05, rng=rng)
    assert r["tpr_at_0.01_fpr"]["tpr"] == r["tpr_at_fpr_min"]["tpr"]
    assert np.isnan(r["tpr_at_0.001_fpr"]["tpr"])


# -- the headline choice ---------------------------------------------------------------------------------
def _bank(sig: Signals) -> BankSignals:
    resid = np.zeros((*sig.loss.shape, 2))
    return BankSignals(np.arange(sig.n_examples), sig.groups, sig.loss, resid, sig.keep,
                       aug_loss=sig.aug_loss, pop_loss=sig.pop_loss)


def test_headline_is_chosen_on_unscored_models_without_the_target_labels() -> None:
    sig = grouped(n_rec=120, per=5, delta=0.15, noise=0.3, seed=6)
    cfg = MiaRunConfig(attacks=("loss", "lira", "lira_rec"), loo_targets=5, n_pseudo=2, n_boot=100,
                       use_resid=False)
    res = run_mia(_bank(sig), cfg, seed=0)
    assert res.best == max(res.selection, key=res.selection.get) and "models [5, 6, 7]" in res.rule
    keep = sig.keep.copy()
    keep[0] = ~keep[0]  # invert the real target's labels: the choice must not move
    flipped = run_mia(_bank(dataclasses.replace(sig, keep=keep)), cfg, seed=0)
    assert flipped.selection == res.selection and flipped.best == res.best
    assert flipped.numbers[("lira", "target", "recording")]["auc"] == pytest.approx(
        1 - res.numbers[("lira", "target", "recording")]["auc"])  # ...while the scored numbers do
    head = res.headline()
    rec_keep = sig.keep[:5, ::5]  # (5, N) -> (5, R): one column per recording
    assert head["n_nonmembers"] == (~rec_keep).sum() and head["n_nonmember_recordings"] == 120
    assert head["auc_lo"] <= head["auc"] <= head["auc_hi"]
    fixed = run_mia(_bank(sig), dataclasses.replace(cfg, headline="loss"), seed=0)
    assert fixed.best == "loss" and fixed.rule == "fixed in the config" and not fixed.selection
    with pytest.raises(ConfigError, match="headline"):
        MiaRunConfig(attacks=("loss",), headline="lira")


def test_the_run_seed_draws_the_intervals_and_leaves_the_points() -> None:
    """Each run seed resamples recordings from its own stream: with --seeds N the seeds' intervals
    are independent draws, while a point estimate without randomness (LOSS) stays the same."""
    sig = grouped(n_rec=60, per=5, delta=0.15, noise=0.3, seed=7)
    cfg = MiaRunConfig(attacks=("loss",), loo_targets=3, n_pseudo=2, n_boot=100, use_resid=False,
                       headline="loss")
    a, b = (run_mia(_bank(sig), cfg, seed=s).headline() for s in (0, 1))
    assert a["auc"] == b["auc"] and a["success"] == b["success"]
    assert (a["auc_lo"], a["auc_hi"]) != (b["auc_lo"], b["auc_hi"])
    again = run_mia(_bank(sig), cfg, seed=0).headline()  # the same seed, the same draws
    assert again.keys() == a.keys() and all(np.array_equal(again[k], a[k], equal_nan=True) for k in a)
    # an attack with references draws them from the run seed too (the balancing), so its points move
    lira = dataclasses.replace(cfg, attacks=("lira",), headline="lira")
    a, b = (run_mia(_bank(sig), lira, seed=s).headline() for s in (0, 1))
    assert a["auc"] != b["auc"]


@pytest.mark.parametrize("name", sorted(MIA_ATTACKS))
def test_the_bank_size_the_config_asks_for_is_the_one_the_attack_runs_on(name: str) -> None:
    """`models_needed`, checked before any training, is exactly the bank size below which `run_mia`
    fails on a balanced bank, with the default run settings (6 leave-one-out targets, 4 pseudo-targets)."""
    cfg = MiaRunConfig(attacks=(name,), loo_targets=6, n_boot=100, use_resid=False, queries=1, population=False)
    need = cfg.models_needed()[name]

    def mia(m: int, delta: float = 0.1) -> dict:
        sig = dataclasses.replace(grouped(m=m, n_rec=60, per=3, delta=delta, queries=1, seed=3), aug_loss=None,
                                  pop_loss=None, pop_aug_loss=None)
        return run_mia(_bank(sig), cfg, seed=0).headline()

    # ...and at that size it works: a planted leak (members' log loss lower by 1.0, against a per-window
    # noise sd of 0.3 and a recording difficulty sd of 1) is found, and no leak gives chance. Over data
    # seeds 0-3 the leak's AUC was 0.73-0.79 for the loss and shadow attacks, 0.93-1.0 for the others;
    # the null's 0.44-0.62: tolerances 0.65 and 0.5 +- 0.15. The interval is two-level (targets, then
    # recordings): at the smallest bank (`loss`: 2 models, so 2 targets) it spans both targets' AUCs,
    # and its low end stays above chance only.
    leak, null = mia(need, delta=1.0), mia(need, delta=0.0)
    assert leak["auc"] > 0.65 and leak["auc_lo"] > 0.5, leak["auc"]
    assert abs(null["auc"] - 0.5) < 0.15 and null["auc_lo"] <= 0.5 <= null["auc_hi"], null["auc"]
    # a bank of one model is refused by BankConfig itself: no attack runs without a shadow model
    refused = (f"MIA attack '{name}' needs a bank of at least {need} models" if need > 2 else
               "need the target and at least one shadow")
    if need > 2:
        with pytest.raises(ConfigError, match="more shadow models|cannot run"):
            mia(need - 1)
    with pytest.raises(ConfigError, match=f"BankConfig.n_models={need - 1}: {refused}"):
        build_config("smoke", {"bank": {"n_models": need - 1}}, [f'mia.attacks=["{name}"]'])
    assert build_config("smoke", {"bank": {"n_models": need}}, [f'mia.attacks=["{name}"]']).bank.n_models == need
