"""Membership-inference attacks and metrics (attacks/mia/: base, evaluate, run, loss, shadow, lira,
lira_rec, rmia).

Interface and registry checks, statistical
checks on synthetic signals with known separation (per-example difficulty makes LiRA beat LOSS; no
membership signal gives AUC 0.5), and the threat-model checks: no attack reads keep[target], and the
"success" threshold is chosen without the target's labels. The newer attacks (augmented queries,
recording level, held-out population) and intervals are in tests/test_mia_strong.py; the
fast-versus-slow reference implementations of the balancing, LiRA and RMIA in tests/test_mia_reference.py.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from mia_signals import synth

from attacks.mia.base import Signals
from attacks.mia.evaluate import evaluate_attack, leave_one_out, shadow_scores
from attacks.mia.lira import Lira, LiraConfig
from attacks.mia.loss import Loss
from attacks.mia.registry import MIA_ATTACKS
from attacks.mia.rmia import Rmia, RmiaConfig
from attacks.mia.shadow import Shadow, ShadowConfig
from attacks.stats import (
    auc,
    threshold_balanced_accuracy,
)
from core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
FAST_SHADOW = ShadowConfig(max_train_rows=3000, max_iter=30)
VARIANTS = [
    Loss(), Shadow(FAST_SHADOW), Lira(), Lira(LiraConfig(mode="offline")),
    Lira(LiraConfig(statistic="residual")), Lira(LiraConfig(variance="shrunk")), Rmia(),
    Rmia(RmiaConfig(mode="online", gamma=2.0)),
]
IDS = ["loss", "shadow", "lira", "lira-off", "lira-res", "lira-shrunk", "rmia", "rmia-online"]


# -- interface, configs, registry --------------------------------------------------------------------
def test_signals_validation() -> None:
    with pytest.raises(ValueError):
        Signals(loss=np.ones((2, 3)), keep=np.ones((2, 4), bool))
    with pytest.raises(ValueError):
        Signals(loss=-np.ones((2, 3)), keep=np.ones((2, 3), bool))
    with pytest.raises(ValueError):
        Signals(loss=np.ones((2, 3)), keep=np.ones((2, 3), bool), resid=np.ones((2, 4, 2)))
    with pytest.raises(ValueError):
        Loss().score(synth(m=3, n=20), target=3, seed=0)
    with pytest.raises(ValueError):
        Lira().score(synth(m=2, n=20), target=0, seed=0)  # one reference model is too few


@pytest.mark.parametrize(
    "cls, kwargs, field",
    [
        (LiraConfig, {"mode": "both"}, "mode"),
        (LiraConfig, {"mode": "offline", "statistic": "residual"}, "statistic"),
        (LiraConfig, {"c": 0.0}, "c"),
        (RmiaConfig, {"gamma": 0.0}, "gamma"),
        (RmiaConfig, {"a_grid": (0.5, 1.5)}, "a_grid"),
        (ShadowConfig, {"classifier": "svm"}, "classifier"),
    ],
)
def test_config_errors_name_the_field(cls: type, kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{field}="):
        cls(**kwargs)


@pytest.mark.parametrize("name", sorted(MIA_ATTACKS))
def test_registry_key_is_name_and_file(name: str) -> None:
    cls = MIA_ATTACKS[name]
    assert cls.name == name and (ROOT / "attacks" / "mia" / f"{name}.py").exists()
    assert cls.__module__ == f"attacks.mia.{name}" and isinstance(cls().config, cls.config_cls)
    with pytest.raises(ConfigError):
        cls(LiraConfig() if cls is not Lira else RmiaConfig())


# -- statistics on synthetic signals ---------------------------------------------------------------
def test_lira_and_rmia_beat_loss_when_difficulty_varies() -> None:
    sig = synth(spread=1.0, delta=0.5, noise=0.3, seed=8)
    y = sig.keep[0]
    a_loss = auc(Loss().score(sig, 0, seed=0), y)
    assert 0.55 < a_loss < 0.72  # analytic value Phi(0.5 / sqrt(2 (1 + 0.09))) ~ 0.63
    assert auc(Lira().score(sig, 0, seed=0), y) > a_loss + 0.15  # analytic ~ Phi(0.5 / (0.3 sqrt 2)) ~ 0.88
    assert auc(Lira(LiraConfig(mode="offline")).score(sig, 0, seed=0), y) > a_loss + 0.15
    assert auc(Rmia().score(sig, 0, seed=0), y) > a_loss + 0.1
    assert auc(Shadow(FAST_SHADOW).score(sig, 0, seed=0), y) > 0.55  # a global rule: about LOSS level


@pytest.mark.parametrize("name", sorted(MIA_ATTACKS))
def test_no_membership_signal_gives_chance(name: str) -> None:
    sig = synth(delta=0.0, seed=9)
    attack = MIA_ATTACKS[name]() if name != "shadow" else Shadow(FAST_SHADOW)
    r = evaluate_attack(attack, sig, 3, n_pseudo=2)["window"]
    assert abs(r["auc"] - 0.5) < 0.05 and abs(r["success"] - 0.5) < 0.05
    assert r["tpr_at_0.01_fpr"]["tpr"] < 0.05


@pytest.mark.parametrize("attack", VARIANTS, ids=IDS)
def test_balanced_keep_matrix_without_signal_gives_chance_at_recording_level(attack) -> None:
    # the harness's design: every recording in exactly half of M = 8 models, leave-one-out targets,
    # recording score = mean over its windows. Unbalanced IN/OUT reference counts made LiRA's score
    # lower for members here (AUC 0.30-0.35 before the references were balanced).
    rng = np.random.default_rng(21)
    m, n_rec, per = 8, 160, 25
    keep_rec = np.zeros((m, n_rec), dtype=bool)
    for r in range(n_rec):
        keep_rec[rng.permutation(m)[: m // 2], r] = True
    keep = np.repeat(keep_rec, per, axis=1)  # (M, R) -> (M, R * per)
    d = np.exp(0.8 * rng.normal(size=n_rec * per))
    loss = d * np.exp(0.3 * rng.normal(size=keep.shape))  # no membership effect at all
    resid = rng.normal(size=(*keep.shape, 2)) * np.sqrt(loss / 2)[..., None]  # (M, N) -> (M, N, 1)
    sig = Signals(loss=loss, keep=keep, resid=resid)
    groups = np.arange(n_rec * per) // per
    r = leave_one_out(attack, sig, [0, 1, 2, 3], groups=groups, n_pseudo=2, n_boot=100)["recording"]
    assert abs(r["auc"] - 0.5) < 0.06, r["auc"]


@pytest.mark.parametrize("attack", VARIANTS, ids=IDS)
def test_scores_never_read_keep_of_target(attack) -> None:
    sig = synth(m=6, n=600, seed=10)
    keep = sig.keep.copy()
    keep[2] = np.random.default_rng(0).permutation(keep[2])
    shuffled = dataclasses.replace(sig, keep=keep)
    np.testing.assert_array_equal(attack.score(sig, 2, seed=0), attack.score(shuffled, 2, seed=0))
    keep[3] = ~keep[3]  # a reference model's labels do matter (except to LOSS)
    changed = dataclasses.replace(sig, keep=keep)
    assert attack.name == "loss" or not np.array_equal(attack.score(sig, 2, seed=0), attack.score(changed, 2, seed=0))


@pytest.mark.parametrize("attack", VARIANTS, ids=IDS)
def test_scores_are_reproducible_per_run_seed_and_another_seed_draws_other_references(attack) -> None:
    sig = synth(m=7, n=600, seed=12)  # 6 references: most examples have unequal IN and OUT counts
    first = attack.score(sig, 1, seed=3)
    np.testing.assert_array_equal(first, attack.score(sig, 1, seed=3))
    if attack.references_needed() == 0:  # LOSS has no references, so nothing to draw
        np.testing.assert_array_equal(first, attack.score(sig, 1, seed=4))
    else:  # the run's seed reaches the balancing (and the shadow classifier's subsample)
        assert not np.array_equal(first, attack.score(sig, 1, seed=4))


@pytest.mark.parametrize("attack", VARIANTS, ids=IDS)
def test_an_attack_on_references_balancing_cannot_pair_refuses_to_score(attack) -> None:
    """Two models: the one reference is IN or OUT for each example, never both, so balancing keeps
    none of it. Scoring must refuse (run_mia turns that into "raise --shadows") instead of returning
    scores computed from no reference; LOSS reads no reference and scores."""
    sig = synth(m=2, n=300, seed=13)
    if attack.references_needed() == 0:
        assert np.isfinite(attack.score(sig, 0, seed=0)).all()
        return
    with pytest.raises(ValueError, match="needs >= 2 reference models|balancing kept none"):
        attack.score(sig, 0, seed=0)
    assert attack.bank_needed() >= 4  # a target, a pseudo-target and at least one (IN, OUT) pair


def test_threshold_is_chosen_without_target_labels() -> None:
    sig = synth(m=8, n=2000, seed=11)
    attack = Lira()
    r = evaluate_attack(attack, sig, 0, n_pseudo=3)["window"]
    pseudo = shadow_scores(attack, sig, 0, 3, seed=0)
    sub = sig.without(0)
    for p, (s, y) in enumerate(pseudo):  # shadows play target among the other shadows only
        np.testing.assert_array_equal(s, attack.score(sub, p, seed=0))
        np.testing.assert_array_equal(y, sub.keep[p])
    pooled_s, pooled_y = np.concatenate([s for s, _ in pseudo]), np.concatenate([y for _, y in pseudo])
    want = threshold_balanced_accuracy(pooled_s, pooled_y)
    assert r["threshold"] == want
    flipped = sig.keep.copy()
    flipped[0] = ~flipped[0]  # invert the target's labels: the threshold must not move
    r2 = evaluate_attack(attack, dataclasses.replace(sig, keep=flipped), 0, n_pseudo=3)["window"]
    assert r2["threshold"] == r["threshold"]
    assert r2["success"] == pytest.approx(1 - r["success"]) and r2["auc"] == pytest.approx(1 - r["auc"])
    assert r["success"] > 0.65 and r["shadow_success"] > 0.65


def test_recording_level_and_leave_one_out() -> None:
    sig = synth(m=8, n=3000, delta=0.15, seed=12, group_size=20)
    groups = np.arange(3000) // 20
    r = evaluate_attack(Lira(), sig, 1, groups=groups, n_pseudo=2)
    assert r["recording"]["n_members"] + r["recording"]["n_nonmembers"] == 150
    assert r["recording"]["auc"] > r["window"]["auc"] + 0.1  # averaging 20 independent windows
    with pytest.raises(ValueError, match="mix member"):
        evaluate_attack(Lira(), sig, 1, groups=np.arange(3000) // 7)
    loo = leave_one_out(Lira(), sig, [0, 1, 2], groups=groups, n_pseudo=2)
    s = np.concatenate([Lira().score(sig, t, seed=0) for t in (0, 1, 2)])
    y = np.concatenate([sig.keep[t] for t in (0, 1, 2)])
    assert loo["window"]["auc"] == pytest.approx(auc(s, y))
    assert loo["window"]["n_members"] == int(y.sum())
    thresholds = loo["window"]["thresholds"]
    pred = np.concatenate([Lira().score(sig, t, seed=0) >= thr for t, thr in zip((0, 1, 2), thresholds, strict=True)])
    assert loo["window"]["success"] == pytest.approx(0.5 * (pred[y].mean() + (~pred[~y]).mean()))
    assert loo["window"]["thresholds"][1] == r["window"]["threshold"]
    assert loo["recording"]["n_members"] + loo["recording"]["n_nonmembers"] == 450
