"""Gradient inversion: the closed form, the optimization attacks, the metrics and the threat model."""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import torch
from helpers import synthetic_windows

from attacks.gia import metrics as M
from attacks.gia.adaptive import Adaptive, AdaptiveConfig, layerwise_cosine_loss
from attacks.gia.analytic import Analytic
from attacks.gia.base import Observation, PhysicalBox, observe
from attacks.gia.head import (
    head_inversion,
    project_mean_label,
    residual_from_bias_grad,
    residual_grad,
)
from attacks.gia.invertgrad import InvertGrad, InvertGradConfig
from attacks.gia.registry import GIA_ATTACKS
from core.errors import ConfigError
from defenses import DEFENSES, TrainingPlan
from targets.grads import per_example_loss
from targets.model import ModelConfig, build_model

PLAN = TrainingPlan(dataset_size=1000, batch_size=8, steps=100, eps=1.0, delta=1e-5)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py, as is the `model` fixture


@pytest.fixture(scope="module")
def windows():
    return synthetic_windows(3, 1, duration_s=20.0, stride=50)


def defense(name: str, plan: TrainingPlan = PLAN):
    cls = DEFENSES[name]
    return cls(cls.config_cls(), plan)


# -- the closed form ---------------------------------------------------------------------------------
def test_bias_gradient_is_residual_plus_half_sign():
    # hand derivation: dL/db_j = (1/2)(2 d_j + sign d_j) at B = 1 (mean over the 2 dims)
    pred = torch.tensor([[0.3, -1.2]], requires_grad=True)
    y = torch.tensor([[1.0, -2.0]])
    (g,) = torch.autograd.grad(per_example_loss(pred, y).mean(), pred)
    assert torch.allclose(g, torch.tensor([[-0.7 - 0.5, 0.8 + 0.5]]))
    d = torch.randn(1000, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(residual_from_bias_grad(residual_grad(d)), d, atol=1e-6)


def test_analytic_exact_label_and_features_at_b1(windows, model):
    x, y = windows.batch(np.array([7]))
    obs, truth = observe(model, defense("none"), x, y, generator=torch.Generator().manual_seed(0))
    rec = Analytic().run(obs, generator=torch.Generator())
    assert (rec.y_hat - y).norm() < 1e-4
    with torch.no_grad():
        assert torch.allclose(rec.features, model.features(x), atol=1e-5, rtol=1e-4)
    assert rec.x_hat.shape == (1, 6, 200) and M.rs(rec.x_hat.numpy(), x.numpy())[0] == 0.0


def test_head_inversion_by_hand():
    h = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    w = torch.tensor([[0.1, 0.2, 0.3], [-0.3, 0.0, 0.4]], dtype=torch.float64)
    b = torch.tensor([0.05, -0.1], dtype=torch.float64)
    y = torch.tensor([1.5, 0.2], dtype=torch.float64)
    d = w @ h + b - y  # (-1.6, 0.3)
    e = d + 0.5 * d.sign()  # (-2.1, 0.8)
    h_hat, y_hat = head_inversion(torch.outer(e, h), e, w, b)
    assert torch.allclose(h_hat, h) and torch.allclose(y_hat, y)


def test_mean_label_projection_restores_a_common_shift():
    g = torch.Generator().manual_seed(1)
    pred, y = torch.randn(6, 2, generator=g), torch.randn(6, 2, generator=g)
    g_b = residual_grad(pred - y).mean(0)  # what the head bias releases at B = 6
    shifted = y + torch.tensor([0.37, -0.81])
    fixed = project_mean_label(pred, shifted, g_b)
    assert torch.allclose(fixed, y, atol=1e-5)
    assert torch.allclose(residual_grad(pred - fixed).mean(0), g_b, atol=1e-5)


# -- the optimization attacks --------------------------------------------------------------------------
@pytest.mark.slow
def test_invertgrad_reconstructs_one_window_of_an_untrained_model(windows, model):
    x, y = windows.batch(np.array([5]))
    obs, _ = observe(model, defense("none"), x, y, generator=torch.Generator().manual_seed(1))
    seen: list[float] = []
    start = time.perf_counter()
    rec = InvertGrad(InvertGradConfig(steps=300, restarts=1)).run(
        obs, generator=torch.Generator().manual_seed(2), callback=lambda r, s, v: seen.append(v))
    elapsed = time.perf_counter() - start
    score = M.rs(rec.x_hat.numpy(), x.numpy())[0]
    assert score >= 0.8, f"RS {score:.3f} after 300 steps ({elapsed:.1f} s)"
    assert (rec.y_hat - y).norm() < 1e-4  # labels from the closed form at B = 1
    assert len(seen) == 300 and seen[-1] < seen[0]


def test_dlg_reduces_the_gradient_distance(windows, model):
    x, y = windows.batch(np.array([3]))
    obs, _ = observe(model, defense("none"), x, y, generator=torch.Generator().manual_seed(0))
    seen: list[float] = []
    rec = GIA_ATTACKS["dlg"](GIA_ATTACKS["dlg"].config_cls(steps=4, max_iter=5)).run(
        obs, generator=torch.Generator().manual_seed(0), callback=lambda r, s, v: seen.append(v))
    assert seen and rec.objective < seen[0]


def test_layerwise_cosine_ignores_per_layer_scaling_and_subspace_loss_ignores_sv_noise():
    g = torch.Generator().manual_seed(3)
    grads = [torch.randn(4, 6, generator=g), torch.randn(5, generator=g)]
    target = [torch.randn(4, 6, generator=g), torch.randn(5, generator=g)]
    scaled = [3.0 * target[0], 0.01 * target[1]]
    assert torch.allclose(layerwise_cosine_loss(grads, target), layerwise_cosine_loss(grads, scaled))
    # a rank-2 clean gradient and its release U (S + N) V^T with a full 2 x 2 noise core
    u, _ = torch.linalg.qr(torch.randn(4, 2, generator=g))
    v, _ = torch.linalg.qr(torch.randn(6, 2, generator=g))
    clean = u @ torch.diag(torch.tensor([2.0, 1.0])) @ v.t()
    released = u @ (torch.diag(torch.tensor([1.0, 1.0])) + torch.randn(2, 2, generator=g)) @ v.t()
    attack = Adaptive(AdaptiveConfig(cosine_weight=0.0, subspace_weight=1.0, fallback_rank=2))
    obs = dataclasses.replace(_fake_obs(), released={"w": released})
    ctx = {**attack.shared(obs, ["w"]), **attack.per_problem(obs, ["w"])}
    assert float(attack.matching_loss([clean], [released], ctx)) < 1e-6
    assert float(attack.matching_loss([torch.randn(4, 6, generator=g)], [released], ctx)) > 0.1


def _fake_obs() -> Observation:
    return Observation(released={}, state={}, model_config=ModelConfig(variant="pico"), train_mode=False,
                       batch_size=1, input_shape=(6, 200), defense_name="none",
                       defense_config=DEFENSES["none"].config_cls(), plan=PLAN)


# -- the threat model -------------------------------------------------------------------------------------
def test_observation_holds_exactly_the_released_gradient(windows, model):
    d = defense("dpsgd")
    returned = {}
    release = d.release

    def spy(grads, *, generator):
        out = release(grads, generator=generator)
        returned.update(out)
        return out

    d.release = spy
    x, y = windows.batch(np.array([1, 9]))
    obs, truth = observe(model, d, x, y, generator=torch.Generator().manual_seed(0))
    assert set(obs.released) == set(returned)
    assert all(torch.equal(obs.released[k], returned[k]) for k in returned)
    assert truth.clean["head.bias"].shape == (2, 2)  # per-sample: what dpsgd asked for
    assert not torch.allclose(obs.released["head.bias"], truth.clean["head.bias"].mean(0))
    # nothing in the observation is the batch or the clean gradient
    fields = [getattr(obs, f.name) for f in dataclasses.fields(obs)]
    tensors = [t for v in fields if isinstance(v, dict | type(obs.released)) for t in v.values()]
    assert not any(t.shape == x.shape for t in tensors)
    assert all(p.grad is None for p in obs.model().parameters())
    # the attack's answer depends on the released gradient and on nothing else
    attack = InvertGrad(InvertGradConfig(steps=3, restarts=1))
    a = attack.run(obs, generator=torch.Generator().manual_seed(5))
    b = attack.run(obs, generator=torch.Generator().manual_seed(5))
    other = obs.with_released({k: torch.flip(v, dims=[-1]) for k, v in obs.released.items()})
    c = attack.run(other, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.x_hat, b.x_hat) and not torch.equal(a.x_hat, c.x_hat)


def test_observe_refuses_an_empty_batch(model):
    with pytest.raises(ConfigError, match="empty batch"):
        observe(model, defense("dpsgd"), torch.zeros(0, 6, 200), torch.zeros(0, 2),
                generator=torch.Generator())


def test_observe_leaves_batchnorm_statistics_alone(windows):
    bn = build_model(ModelConfig(variant="pico", norm="batch"), generator=torch.Generator().manual_seed(0))
    bn.train()
    before = {k: v.clone() for k, v in bn.state_dict().items()}
    x, y = windows.batch(np.array([0, 30, 60]))
    obs, _ = observe(bn, defense("none"), x, y, generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(before[k], v) for k, v in bn.state_dict().items())
    replay = obs.model()
    assert replay.training
    replay(x)  # the attacker's forward passes never move the running statistics either
    assert all(torch.equal(obs.state[k], v) for k, v in replay.state_dict().items() if "running" in k)


@pytest.mark.parametrize("name", sorted(GIA_ATTACKS))
def test_every_attack_returns_finite_boxed_shapes(name, windows, model):
    cls = GIA_ATTACKS[name]
    fields = {f.name for f in dataclasses.fields(cls.config_cls)}
    small = {k: v for k, v in {"steps": 3, "restarts": 2, "max_iter": 3}.items() if k in fields}
    x, y = windows.batch(np.array([2, 11]))
    obs, _ = observe(model, defense("gani"), x, y, generator=torch.Generator().manual_seed(0))
    rec = cls(cls.config_cls(**small)).run(obs, generator=torch.Generator().manual_seed(0))
    assert rec.x_hat.shape == (2, 6, 200) and rec.y_hat.shape == (2, 2)
    assert torch.isfinite(rec.x_hat).all() and torch.isfinite(rec.y_hat).all()
    assert PhysicalBox().contains(rec.x_hat)


def test_configs_name_the_bad_value():
    with pytest.raises(ConfigError, match="InvertGradConfig.steps=0"):
        InvertGradConfig(steps=0)
    with pytest.raises(ConfigError, match="PhysicalBox.std"):
        PhysicalBox(std=(1.0, 1.0, 1.0, 1.0, 1.0, 0.0))
    with pytest.raises(ConfigError, match="labels"):
        InvertGradConfig.from_dict({"labels": "oracle"})


# -- the metrics --------------------------------------------------------------------------------------------
def test_rs_matches_a_slow_pearson_loop():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 6, 50)), rng.normal(size=(4, 6, 50))
    b[1] = a[0] + 0.5 * rng.normal(size=(6, 50))
    slow = np.array([[max(0.0, np.mean([np.corrcoef(a[i, c], b[j, c])[0, 1] for c in range(6)]))
                      for j in range(4)] for i in range(3)])
    assert np.allclose(M.rs_matrix(a, b), slow)


def test_rs_is_zero_on_noise_and_one_on_an_affine_copy():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 6, 200))
    noise = rng.normal(size=(200, 6, 200))
    assert M.rs(noise, x).mean() < 0.03  # E max(0, N(0, 1/(6 T))) ~ 0.012
    scale, offset = rng.uniform(0.1, 10, size=(1, 6, 1)), rng.normal(scale=9.81, size=(1, 6, 1))
    assert np.allclose(M.rs(scale * x + offset, x), 1.0)
    assert np.allclose(M.channel_correlation(scale * x + offset, x), 1.0)
    assert np.allclose(M.affine_nrmse(scale * x + offset, x), 0.0, atol=1e-9)
    assert np.allclose(M.rs(-x, x), 0.0)  # anti-correlation is clipped to 0
    const = np.ones_like(x)
    assert np.allclose(M.rs(const, x), 0.0)  # a constant window is uncorrelated, not NaN


def test_hungarian_matching_recovers_a_shuffled_batch(windows):
    x = windows.inputs(np.arange(0, 80, 10)).astype(np.float64)  # 8 windows
    perm = np.random.default_rng(2).permutation(8)
    x_hat = x[perm] + 0.1 * np.random.default_rng(3).normal(size=x.shape)
    order = M.match(x_hat, x)
    assert np.array_equal(perm[order], np.arange(8))
    y = np.zeros((8, 2))
    s = M.score(x_hat, y[perm] + [3.0, 4.0], x, y, windows.inputs(np.arange(100, 200)))
    assert np.allclose(s.label_error, 5.0) and s.success.all() and s.rs.min() > 0.7
    summary = s.summary()
    assert summary["label_success"] == 0.0 and min(summary["rs_gyro"], summary["rs_accel"]) > 0.7


def test_identification_and_lag_tolerance():
    rng = np.random.default_rng(4)
    t = np.arange(200)
    x = np.sin(2 * np.pi * t / 40 + rng.uniform(0, 6, size=(1, 6, 1))) + 0.1 * rng.normal(size=(1, 6, 200))
    shifted = np.roll(x, 7, axis=-1)
    assert M.rs(shifted, x)[0] < 0.9 < M.lag_rs(shifted, x, max_lag=10)[0]
    distractors = rng.normal(size=(999, 6, 200))
    assert M.identified(x + 0.5 * rng.normal(size=x.shape), x, distractors)[0]
    assert not M.identified(np.ones_like(x), x, distractors)[0]  # RS ties at 0 never identify


def test_chance_level_uses_pairs_from_different_groups():
    rng = np.random.default_rng(5)
    base = rng.normal(size=(2, 6, 200))
    windows = np.concatenate([base[:1].repeat(10, 0), base[1:].repeat(10, 0)])
    groups = np.repeat([0, 1], 10)
    assert M.chance_rs(windows, n_pairs=50, rng=rng) > 0.3  # same-group pairs correlate fully
    assert M.chance_rs(windows, n_pairs=50, rng=rng, groups=groups) == pytest.approx(
        M.rs(base[:1], base[1:])[0])
