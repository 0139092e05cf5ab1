"""GANI and directional noise: the batched implementation against a slow per-tensor loop written
straight from the paper's Algorithm 1, the span of the release, the EMA threshold, the clipping."""
from __future__ import annotations

import math

import pytest
import torch

from core.errors import ConfigError
from defenses.accounting import gaussian_step_epsilon
from defenses.base import TrainingPlan
from defenses.directional import Directional, DirectionalConfig
from defenses.gani import Gani, GaniConfig
from defenses.lowrank import randomized_svd

PLAN = TrainingPlan(dataset_size=2000, batch_size=40, steps=200, eps=1.0, delta=1e-5)
# repeated shapes (batched together), 1-D and 0-D tensors, and one matrix above exact_max_dim
SHAPES = {
    "a.w": (6, 4, 3), "a.b": (6,), "b.w": (6, 4, 3), "b.b": (6,), "c.w": (5, 20),
    "big.w": (40, 50), "gain": (), "d.w": (12, 3),
    "e.w": (8, 6),  # rank 6 like a.w / b.w, another shape: groups of one rank share the elementwise pass
}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_grads(seed: int, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = gen(seed)
    return {k: scale * torch.randn(s, generator=g) for k, s in SHAPES.items()}


def matricize(t: torch.Tensor) -> torch.Tensor:
    if t.dim() == 0:
        return t.reshape(1, 1)  # () -> (1, 1)
    if t.dim() == 1:
        return t.reshape(1, -1)  # (n,) -> (1, n)
    return t.reshape(t.shape[0], -1)  # (out, *rest) -> (out, prod(rest))


def reference_release(grads, lam_state, *, sigma, rank, gamma, lambda0, norm, weights, noise_shape,
                      xi_scale, generator, fixed_clip=None):
    """Algorithm 1, one tensor at a time (exact SVD), sharing only the noise draw layout."""
    names = list(grads)
    ks = [min(rank, *matricize(grads[p]).shape) for p in names]
    z = torch.randn(sum(k * k if noise_shape == "full" else k for k in ks), generator=generator)
    total_norm = math.sqrt(sum(float(grads[p].norm()) ** 2 for p in names))
    if norm == "global" and fixed_clip is None:
        lam_state[""] = gamma * lam_state.get("", lambda0) + (1 - gamma) * total_norm
    out, offset = {}, 0
    for p, k in zip(names, ks, strict=True):
        mat = matricize(grads[p])
        u, s, vh = torch.linalg.svd(mat, full_matrices=False)
        u, s, vh = u[:, :k], s[:k], vh[:k]
        if fixed_clip is not None:
            lam = fixed_clip
        elif norm == "tensor":
            lam_state[p] = gamma * lam_state.get(p, lambda0) + (1 - gamma) * float(grads[p].norm())
            lam = lam_state[p]
        elif norm == "sequential":
            lam_state[""] = gamma * lam_state.get("", lambda0) + (1 - gamma) * float(grads[p].norm())
            lam = lam_state[""]
        else:
            lam = lam_state[""]
        s_clip = torch.clamp(s, max=lam)
        if weights == "uniform":
            w = torch.full((k,), 1.0 / k)
        else:
            src = s if weights == "raw" else s_clip
            w = src / src.sum() if float(src.sum()) > 0 else torch.full((k,), 1.0 / k)
        sd = sigma * lam if xi_scale == "std" else math.sqrt(sigma * lam)
        if noise_shape == "full":
            xi = sd * z[offset:offset + k * k].reshape(k, k)  # (k*k,) -> (k, k)
            offset += k * k
            sigma_n = xi * w[:, None]
        else:
            sigma_n = torch.diag(sd * z[offset:offset + k] * w)
            offset += k
        out[p] = (u @ (torch.diag(s_clip) + sigma_n) @ vh).reshape(grads[p].shape)  # (m, n) -> shape
    return out


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"norm": "sequential"},
        {"norm": "global", "noise_shape": "diagonal"},
        {"xi_scale": "variance", "weights_from": "clipped", "rank": 3},
        {"noise_multiplier": 0.0, "lambda0": 0.5},
    ],
)
def test_gani_equals_the_per_tensor_loop_of_algorithm_1(options: dict) -> None:
    cfg = GaniConfig(svd="exact", **options)
    defense = Gani(cfg, PLAN)
    lam_ref: dict[str, float] = {}
    for step in range(3):
        grads = make_grads(step, scale=0.3 + step)
        got = defense.release(grads, generator=gen(100 + step))
        want = reference_release(
            grads, lam_ref, sigma=defense.sigma, rank=cfg.rank, gamma=cfg.gamma, lambda0=cfg.lambda0,
            norm=cfg.norm, weights=cfg.weights_from, noise_shape=cfg.noise_shape, xi_scale=cfg.xi_scale,
            generator=gen(100 + step),
        )
        for k in SHAPES:
            torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)
        assert defense.state_dict()["lambda"] == pytest.approx(lam_ref)


def test_directional_equals_the_loop_with_fixed_threshold_and_uniform_weights() -> None:
    cfg = DirectionalConfig(svd="exact", clip=0.8)
    defense = Directional(cfg, PLAN)
    grads = make_grads(5)
    got = defense.release(grads, generator=gen(6))
    want = reference_release(
        grads, {}, sigma=defense.sigma, rank=cfg.rank, gamma=0.0, lambda0=0.0, norm="tensor",
        weights="uniform", noise_shape="full", xi_scale="std", generator=gen(6), fixed_clip=0.8,
    )
    for k in SHAPES:
        torch.testing.assert_close(got[k], want[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("cls,cfg_cls", [(Gani, GaniConfig), (Directional, DirectionalConfig)])
def test_release_lies_in_the_span_of_the_top_k_singular_vectors(cls, cfg_cls) -> None:
    grads = make_grads(7)
    # a matrix of rank exactly k above exact_max_dim: its top-k span is unique and the randomized SVD
    # must find it (with rank < k the extra "top" directions would be arbitrary)
    g = gen(8)
    grads["big.w"] = torch.randn(40, 10, generator=g) @ torch.randn(10, 50, generator=g)
    out = cls(cfg_cls(), PLAN).release(grads, generator=gen(9))
    for name in SHAPES:
        mat, rel = matricize(grads[name]), matricize(out[name])
        k = min(10, *mat.shape)
        u, _, vh = torch.linalg.svd(mat.double(), full_matrices=False)
        pu, pv = u[:, :k] @ u[:, :k].T, vh[:k].T @ vh[:k]  # projectors on the top-k spans
        projected = pu @ rel.double() @ pv
        assert float((rel.double() - projected).norm()) <= 1e-4 * max(1.0, float(rel.norm())), name


def test_randomized_release_has_rank_at_most_k_on_full_rank_input() -> None:
    grads = make_grads(10)
    out = Gani(GaniConfig(svd="randomized"), PLAN).release(grads, generator=gen(11))
    s = torch.linalg.svdvals(matricize(out["big.w"]).double())
    assert float(s[10:].max()) <= 1e-5 * float(s[0])


@pytest.mark.parametrize("norm", ["tensor", "global", "sequential"])
def test_lambda_follows_the_ema(norm: str) -> None:
    defense = Gani(GaniConfig(norm=norm, gamma=0.9, lambda0=2.0), PLAN)
    lam: dict[str, float] = {}
    for step in range(4):
        grads = make_grads(20 + step, scale=0.1 * (step + 1))
        defense.release(grads, generator=gen(step))
        norms = [float(t.norm()) for t in grads.values()]
        if norm == "tensor":
            for name, n in zip(grads, norms, strict=True):
                lam[name] = 0.9 * lam.get(name, 2.0) + 0.1 * n
        elif norm == "global":
            lam[""] = 0.9 * lam.get("", 2.0) + 0.1 * math.sqrt(sum(n * n for n in norms))
        else:
            for n in norms:
                lam[""] = 0.9 * lam.get("", 2.0) + 0.1 * n
        assert defense.state_dict()["lambda"] == pytest.approx(lam)


def test_singular_values_are_clipped_at_lambda_before_noise() -> None:
    defense = Gani(GaniConfig(noise_multiplier=0.0, gamma=0.8, lambda0=0.0, svd="exact"), PLAN)
    grads = make_grads(30, scale=2.0)
    out = defense.release(grads, generator=gen(31))
    lam = defense.state_dict()["lambda"]
    for name in ("a.w", "c.w", "big.w", "d.w"):
        s_in = torch.linalg.svdvals(matricize(grads[name]))
        s_out = torch.linalg.svdvals(matricize(out[name]))
        k = min(10, *matricize(grads[name]).shape)
        assert lam[name] == pytest.approx(0.2 * float(grads[name].norm()))
        assert float(s_in[0]) > lam[name]  # the clip binds for the top direction
        torch.testing.assert_close(s_out[:k], s_in[:k].clamp(max=lam[name]), rtol=1e-4, atol=1e-5)
        assert float(s_out[k:].sum()) <= 1e-4  # nothing outside the top k


def test_noise_scales_with_sigma_lambda_and_the_weights() -> None:
    # with an all-equal spectrum the weights are 1/k: U^T R V - diag(S~) = sigma lambda xi / k
    defense = Directional(DirectionalConfig(noise_multiplier=2.0, clip=0.5, svd="exact"), PLAN)
    eye = torch.eye(10) * 0.1
    out = defense.release({"w": eye}, generator=gen(40))["w"]
    xi = torch.randn(100, generator=gen(40)).reshape(10, 10)  # (100,) -> (10, 10)
    u, s, vh = torch.linalg.svd(eye)
    core = u.T @ out @ vh.T  # (10, 10): the release in the singular basis
    torch.testing.assert_close(core - torch.diag(s), 2.0 * 0.5 * xi / 10, rtol=1e-4, atol=1e-6)


def test_randomized_svd_matches_exact_on_a_decaying_spectrum() -> None:
    g = gen(50)
    q1, _ = torch.linalg.qr(torch.randn(60, 60, generator=g))
    q2, _ = torch.linalg.qr(torch.randn(80, 60, generator=g))
    s = 0.7 ** torch.arange(60.0)
    a = (q1 * s) @ q2.T  # (60, 60) * (60,) @ (60, 80) -> (60, 80)
    u, s_hat, vh = randomized_svd(a[None].double(), 10, oversample=6, power_iters=2, generator=gen(51))
    torch.testing.assert_close(s_hat[0], s[:10].double(), rtol=1e-3, atol=1e-6)
    low = (u[0] * s_hat[0]) @ vh[0]
    best = (q1[:, :10] * s[:10]) @ q2[:, :10].T  # (60, 10) @ (10, 80) -> (60, 80)
    assert float((low - best.double()).norm()) <= 1e-3


def test_claims_are_the_papers_and_marked_unproven() -> None:
    for defense in (Gani(GaniConfig(), PLAN), Directional(DirectionalConfig(), PLAN)):
        g = defense.guarantee()
        assert g.kind == "claimed (unproven)" and g.sampler == "shuffle" and g.accountant == "rdp"
        assert 0.95 <= g.epsilon <= 1.0 and g.privacy_unit == "window"
        assert defense.per_step_claim() == gaussian_step_epsilon(noise_multiplier=defense.sigma, delta=1e-5)
        assert not defense.per_sample


def test_zero_gradient_and_bad_config() -> None:
    zeros = {k: torch.zeros(s) for k, s in SHAPES.items()}
    out = Gani(GaniConfig(), PLAN).release(zeros, generator=gen(0))
    assert all(torch.isfinite(v).all() and float(v.abs().sum()) > 0 for k, v in out.items())  # noise only
    with pytest.raises(ConfigError, match="GaniConfig.norm"):
        GaniConfig(norm="frobenius")
    with pytest.raises(ConfigError, match="GaniConfig.noise_shape"):
        GaniConfig(noise_shape="square")
    with pytest.raises(ConfigError, match="DirectionalConfig.clip"):
        DirectionalConfig(clip=0.0)
    with pytest.raises(ConfigError, match="lambda"):
        Gani(GaniConfig(), PLAN).load_state_dict({"lambda": {"w": -1.0}})
