"""Gradient inversion at scale: stacked problems against one-by-one and plain-autograd references, the
window draw, and the scoring (distractors from other recordings, recording identification, the null)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import synthetic_windows

from attacks.gia.adaptive import Adaptive, AdaptiveConfig, _matrix, layerwise_cosine_loss
from attacks.gia.base import observe, total_cosine_loss, tv1d
from attacks.gia.evaluate import Reference, score_setting, summarize
from attacks.gia.head import head_labels
from attacks.gia.invertgrad import InvertGrad, InvertGradConfig
from attacks.gia.matching import GradientMatching, _Net
from attacks.gia.registry import GIA_ATTACKS
from attacks.gia.run import GiaRunConfig, draw_windows, release_kind
from core.errors import ConfigError
from defenses import DEFENSES, TrainingPlan, build_defense
from targets.grads import per_example_loss

PLAN = TrainingPlan(dataset_size=1000, batch_size=8, steps=100, eps=1.0, delta=1e-5)
MATCHING = [InvertGrad(InvertGradConfig(steps=4, restarts=2, signed=False)),
            Adaptive(AdaptiveConfig(steps=4, restarts=2, signed=False, fallback_rank=3))]


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py, as is the `model` fixture


@pytest.fixture(scope="module")
def windows():
    return synthetic_windows(4, 2, duration_s=20.0, stride=50)


def _observations(model, windows, name: str, idx: list[list[int]]):
    model.train()
    cls = DEFENSES[name]
    d = cls(cls.config_cls(), PLAN)
    return [observe(model, d, *windows.batch(np.array(i)), generator=torch.Generator().manual_seed(k))[0]
            for k, i in enumerate(idx)]


def _plain_objective(attack: GradientMatching, obs, z: torch.Tensor) -> torch.Tensor:
    """One problem's objective with plain autograd, every term written out (the slow reference)."""
    cfg = attack.config
    model = obs.model()
    names = list(obs.released)
    params = dict(model.named_parameters())
    x = cfg.box.to_physical(z)
    f0, y0 = head_labels(obs)
    feats = model.features(x, None)
    loss = per_example_loss(model.head(feats), y0).mean()
    grads = list(torch.autograd.grad(loss, [params[n] for n in names], create_graph=True))
    target = [obs.released[n].float() for n in names]
    if isinstance(attack, Adaptive):
        obj = cfg.cosine_weight * layerwise_cosine_loss(grads, target)
        k = obs.defense_rank if obs.defense_rank is not None else cfg.fallback_rank
        sub = []
        for g, r in zip(grads, target, strict=True):
            if r.numel() <= 1:
                continue
            u, _, vh = torch.linalg.svd(_matrix(r), full_matrices=False)
            kk = min(k, min(_matrix(r).shape))
            inside = (u[:, :kk].t() @ _matrix(g) @ vh[:kk].t()).square().sum()
            sub.append(1.0 - inside / _matrix(g).square().sum())
        obj = obj + cfg.subspace_weight * torch.stack(sub).mean()
    else:
        obj = total_cosine_loss(grads, target)
    first = [i for i, n in enumerate(names) if n.startswith(cfg.input_layer_prefix)]
    stem = sum(1 - (grads[i] * target[i]).sum() / (grads[i].norm() * target[i].norm()) for i in first)
    obj = obj + cfg.input_layer_weight * stem / len(first)
    obj = obj + cfg.feature_weight * (feats - f0).square().sum() / f0.square().sum()
    obj = obj + cfg.tv_weight * tv1d(z)
    dev = (x[:, 5].mean(-1) - cfg.box.mean[5]) / cfg.box.std[5]
    return obj + cfg.physics_weight * dev.square().mean()


@pytest.mark.parametrize("attack", MATCHING, ids=lambda a: a.name)
def test_vmapped_objective_and_gradient_match_plain_autograd(attack, model, windows):
    obs = _observations(model, windows, "gani", [[3], [17]])
    first = obs[0]
    m = first.model()
    net = _Net(m)
    params = {n: p.detach() for n, p in net.named_parameters()}
    buffers = {n: b.detach() for n, b in net.named_buffers()}
    names = list(first.released)
    shared = {"names": names, "use_features": True, **attack.shared(first, names)}
    ctxs = [{"target": [o.released[n].float() for n in names], **attack.per_problem(o, names),
             "f0": head_labels(o)[0]} for o in obs]
    one = attack.objective(net, buffers, params, shared)
    z = torch.randn(2, 1, 6, 200, generator=torch.Generator().manual_seed(5))
    for k, o in enumerate(obs):
        zk = z[k].clone().requires_grad_(True)
        slow = _plain_objective(attack, o, zk)
        (g_slow,) = torch.autograd.grad(slow, [zk])
        g_fast, fast = torch.func.grad_and_value(one)(z[k], head_labels(o)[1], ctxs[k])
        assert float(fast.detach()) == pytest.approx(float(slow.detach()), rel=1e-4, abs=1e-6)
        assert torch.allclose(g_fast, g_slow, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("attack", MATCHING, ids=lambda a: a.name)
@pytest.mark.parametrize("batch", [1, 2])
def test_stacked_problems_follow_the_path_each_takes_alone(attack, batch, model, windows):
    idx = [[3, 30][:batch], [11, 40][:batch], [25, 7][:batch]]
    obs = _observations(model, windows, "gani", idx)
    gens = lambda: [torch.Generator().manual_seed(100 + k) for k in range(len(obs))]  # noqa: E731
    together = attack.run_batch(obs, generators=gens())
    alone = [attack.run(o, generator=g) for o, g in zip(obs, gens(), strict=True)]
    for a, b in zip(together, alone, strict=True):
        assert torch.allclose(a.x_hat, b.x_hat, atol=1e-3)
        assert torch.allclose(a.y_hat, b.y_hat, atol=1e-4)
        assert a.objective == pytest.approx(b.objective, rel=1e-3, abs=1e-5)


def test_a_non_finite_problem_does_not_disturb_its_neighbours(model, windows):
    obs = _observations(model, windows, "none", [[3], [11], [25]])
    bad = obs[1].with_released({k: torch.full_like(v, float("nan")) for k, v in obs[1].released.items()})
    attack = MATCHING[0]
    gens = lambda: [torch.Generator().manual_seed(k) for k in range(3)]  # noqa: E731
    mixed = attack.run_batch([obs[0], bad, obs[2]], generators=gens())
    clean = attack.run_batch(obs, generators=gens())
    for k in (0, 2):
        assert torch.allclose(mixed[k].x_hat, clean[k].x_hat, atol=1e-4)
    assert torch.isfinite(mixed[1].x_hat).all()


def test_run_batch_refuses_mixed_states(model, windows):
    obs = _observations(model, windows, "none", [[3], [11]])
    other = dataclasses.replace(obs[1], state={k: v + 1.0 if v.is_floating_point() else v
                                               for k, v in obs[1].state.items()})
    with pytest.raises(ValueError, match="share the model state"):
        MATCHING[0].run_batch([obs[0], other], generators=[torch.Generator(), torch.Generator()])


# -- the draw and the scoring ------------------------------------------------------------------------------
def test_draw_windows_takes_every_recording_once_before_any_twice(windows):
    rng = np.random.default_rng(0)
    n_rec = len(windows.recordings)
    got = draw_windows(windows, np.arange(len(windows)), n_rec + 3, rng)
    assert len(set(got.tolist())) == len(got)
    assert len(np.unique(windows.rec[got[:n_rec]])) == n_rec


def _setting(windows, x_hat_of, n=8, seed=0):
    rng = np.random.default_rng(seed)
    picked = draw_windows(windows, np.arange(len(windows)), n, rng)
    pool = np.setdiff1d(np.arange(len(windows)), picked)
    ref = Reference.build(windows, picked, pool, n_distractors=999)
    x, y = windows.batch(picked)
    x, y = x.numpy()[:, None], y.numpy()[:, None]  # (n, 6, T) -> (n, 1, 6, T)
    x_hat = x_hat_of(x, picked, rng)
    return score_setting(x_hat, y, x, y, picked[:, None], windows, ref, threshold=0.7, null_shifts=4)


def test_a_perfect_reconstruction_is_identified_and_far_above_the_null(windows):
    found = _setting(windows, lambda x, p, rng: x)
    assert found["success"].all() and found["identified"].all()
    s = summarize(found, n_boot=200, rng=np.random.default_rng(0))
    assert s["success"] == 1.0 and s["success_lo"] > 0.6 and s["n"] == 8
    assert s["rs_excess_lo"] > 0.5 and s["rs"] == pytest.approx(1.0)


def test_null_a_reconstruction_of_another_recording_scores_at_chance(windows):
    # every "reconstruction" is a real window of a different recording: no leakage, gait-like output
    def elsewhere(x, picked, rng):
        out = []
        for w in picked:
            others = np.flatnonzero(windows.rec != windows.rec[w])
            out.append(windows.inputs(np.array([rng.choice(others)]))[0])
        return np.stack(out)[:, None]

    found = _setting(windows, elsewhere, n=8)
    s = summarize(found, n_boot=200, rng=np.random.default_rng(0))
    assert s["success"] == 0.0 and s["identified"] <= 0.25
    assert s["rs_excess_lo"] <= 0.0 <= s["rs_excess_hi"]


CHEAP = {"steps": 2, "restarts": 1, "max_iter": 1}  # the budget fields a registered attack has, if any


@pytest.mark.parametrize("name", sorted(GIA_ATTACKS))
def test_null_every_attack_on_a_release_of_pure_noise_is_at_chance(name, model, windows):
    """The released update is Gaussian noise drawn independently of the window (B = 1, 8 windows
    from 8 recordings): whatever the attack outputs carries no information about its window, so every
    score is at chance. Chance here: a reconstruction independent of its source beats all M > 500
    distractors of other recordings with probability about 1 / (M + 1) < 0.002, and a random label
    lies within 0.1 m/s of the truth rarely, so 2 or more of 8 windows identified (or succeeding, or
    labelled within 0.1 m/s) has probability below 28 / 500^2 ~ 1e-4 under the null: the test allows 1.
    RS exceeds its own null pairing by at most 0.05 (measured: |excess| <= 0.002, intervals +-0.012)."""
    cls = GIA_ATTACKS[name]
    fields = {f.name for f in dataclasses.fields(cls.config_cls)}
    attack = cls(cls.config_cls.from_dict({k: v for k, v in CHEAP.items() if k in fields}))
    picked = draw_windows(windows, np.arange(len(windows)), 8, np.random.default_rng(0))
    obs = _observations(model, windows, "none", [[int(w)] for w in picked])
    noise = torch.Generator().manual_seed(1000)
    obs = [o.with_released({k: torch.randn(v.shape, generator=noise) for k, v in o.released.items()}) for o in obs]
    recs = attack.run_batch(obs, generators=[torch.Generator().manual_seed(k) for k in range(len(obs))])
    x, y = windows.batch(picked)
    ref = Reference.build(windows, picked, np.setdiff1d(np.arange(len(windows)), picked), n_distractors=999)
    x_hat = torch.stack([r.x_hat for r in recs]).numpy()  # 8 x (1, 6, T) -> (8, 1, 6, T)
    y_hat = torch.stack([r.y_hat for r in recs]).numpy()  # 8 x (1, 2) -> (8, 1, 2)
    found = score_setting(x_hat, y_hat, x.numpy()[:, None], y.numpy()[:, None], picked[:, None], windows, ref,
                          threshold=0.7, null_shifts=4)
    s = summarize(found, n_boot=200, rng=np.random.default_rng(0))
    assert s["n"] == 8 and s["n_distractors_min"] > 500
    assert found["identified"].sum() <= 1 and found["success"].sum() <= 1, name
    assert (found["label_error"] <= 0.1).sum() <= 1, name  # the labels are not recovered either
    assert abs(s["rs_excess"]) <= 0.05 and s["rs_excess_lo"] <= 0.0 <= s["rs_excess_hi"], name
    assert s["identified_rec_lo"] <= s["identified_rec_null"] <= s["identified_rec_hi"], name


def test_own_recording_windows_are_not_distractors_but_count_for_recording_identification(windows):
    # the reconstruction copies another (non-overlapping) window of the source's own recording
    def sibling(x, picked, rng):
        out = []
        for w in picked:
            same = np.flatnonzero((windows.rec == windows.rec[w]) & (np.abs(windows.start - windows.start[w]) >= 400))
            out.append(windows.inputs(same[:1])[0])
        return np.stack(out)[:, None]

    found = _setting(windows, sibling)
    assert found["identified_rec"].all()  # it points at its recording...
    assert (found["rs_distractor"] < 0.999).all()  # ...and its twin was never a distractor


def test_gia_config_names_the_bad_value():
    with pytest.raises(ConfigError, match=r"HeadlineConfig: unknown key.*'gani'.*\['default', 'low_rank'\]"):
        GiaRunConfig.from_dict({"headline": {"gani": "adaptive"}})  # the choice is per capability, not name
    with pytest.raises(ConfigError, match="HeadlineConfig.low_rank='nope'"):
        GiaRunConfig.from_dict({"headline": {"low_rank": "nope"}})
    with pytest.raises(ConfigError, match="n_windows"):
        GiaRunConfig(batch_size=4, n_windows=6)
    with pytest.raises(ConfigError, match="multi_batch_size"):
        GiaRunConfig(multi_batch_size=1)


@pytest.mark.parametrize("name", sorted(DEFENSES))
def test_the_headline_follows_the_declared_rank_of_every_builtin(name):
    defense = build_defense(name, {}, TrainingPlan(dataset_size=100, batch_size=10, steps=5, eps=1.0, delta=1e-5))
    low_rank = defense.subspace_rank() is not None
    assert release_kind(defense) == ("low_rank" if low_rank else "default")
    cfg = GiaRunConfig()
    assert cfg.headline_for(release_kind(defense)) == ("adaptive" if low_rank else "invertgrad")
    assert cfg.attacks_for(release_kind(defense)) == ["analytic", "invertgrad"] + (["adaptive"] if low_rank else [])
    # a user overrides one kind; the other keeps its default
    changed = GiaRunConfig().with_overrides(["headline.low_rank=dlg"])
    assert changed.headline_for("low_rank") == "dlg" and changed.headline_for("default") == "invertgrad"
