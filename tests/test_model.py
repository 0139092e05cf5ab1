from __future__ import annotations

import pytest
import torch

from core.errors import ConfigError
from targets.grads import batch_gradient, per_example_loss, per_sample_gradients
from targets.model import VARIANTS, ModelConfig, build_model, count_parameters


def make(variant: str = "pico", norm: str = "layer", seed: int = 0):
    return build_model(ModelConfig(variant=variant, norm=norm), generator=torch.Generator().manual_seed(seed))


def test_alpha_has_paper_size() -> None:
    n = count_parameters(make("alpha"))
    assert 14_000_000 <= n <= 16_000_000, n


@pytest.mark.parametrize("variant", ["pico", "nano"])
@pytest.mark.parametrize("norm", ["batch", "layer", "group"])
def test_shapes_and_features(variant: str, norm: str) -> None:
    m = make(variant, norm).eval()
    x = torch.randn(3, 6, 200)
    out = m(x)
    assert out.shape == (3, 2)
    feats = m.features(x)
    assert feats.shape == (3, VARIANTS[variant][0][-1])
    assert torch.allclose(m.head(feats), out, atol=1e-5)


def test_init_is_a_function_of_the_generator() -> None:
    a, b, c = make(seed=1), make(seed=1), make(seed=2)
    for (n, pa), pb, _pc in zip(a.named_parameters(), b.parameters(), c.parameters(), strict=True):
        assert torch.equal(pa, pb), n
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters(), strict=True))


def test_drop_path_uses_given_draws() -> None:
    m = make().train()
    x = torch.randn(2, 6, 200)
    keep_all = torch.ones(2, m.n_drop)  # u >= p everywhere: nothing dropped, outputs rescaled 1/(1-p)
    drop_all = torch.zeros(2, m.n_drop)  # every residual branch dropped
    assert torch.equal(m(x, keep_all), m(x, keep_all))
    assert not torch.allclose(m(x, keep_all), m(x, drop_all))
    assert not torch.allclose(m(x, keep_all), m(x, None))


def test_per_sample_gradients_equal_a_one_example_loop() -> None:
    m = make("pico").train()
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(5, 6, 200, generator=g), torch.randn(5, 2, generator=g)
    u = torch.rand(5, m.n_drop, generator=g)
    losses, grads = per_sample_gradients(m, x, y, u)
    for i in range(5):
        m.zero_grad()
        loss = per_example_loss(m(x[i:i + 1], u[i:i + 1]), y[i:i + 1]).sum()
        loss.backward()
        assert torch.allclose(losses[i], loss.detach(), atol=1e-6)
        for name, p in m.named_parameters():
            assert torch.allclose(grads[name][i], p.grad, atol=1e-5, rtol=1e-4), name
    # and their mean is the batch gradient
    _, mean = batch_gradient(m, x, y, u)
    for name in mean:
        assert torch.allclose(grads[name].mean(0), mean[name], atol=1e-5, rtol=1e-4), name


def test_per_sample_gradients_of_empty_batch() -> None:
    m = make()
    losses, grads = per_sample_gradients(m, torch.zeros(0, 6, 200), torch.zeros(0, 2), torch.zeros(0, m.n_drop))
    assert losses.shape == (0,)
    assert all(g.shape[0] == 0 and g.shape[1:] == p.shape for (_, p), g in zip(
        m.named_parameters(), grads.values(), strict=True))


def test_double_backprop_equals_a_finite_difference_for_gradient_inversion() -> None:
    """What gradient inversion differentiates: f(x) = ||d loss / d theta||^2 by x, through the parameter
    gradient (create_graph). In float64 the autograd directional derivative equals the central
    difference (f(x + hv) - f(x - hv)) / 2h, h = 1e-5, to rel 1e-6 (truncation error ~h^2); a
    gradient path that autograd misses (a detach, a once-differentiable kernel) breaks it."""
    m = make().double().train()  # train mode without DropPath draws, as the GIA observes
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 6, 200, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(1, 2, generator=g, dtype=torch.float64)
    v = torch.randn(x.shape, generator=g, dtype=torch.float64)

    def f(x: torch.Tensor, create_graph: bool) -> torch.Tensor:
        loss = per_example_loss(m(x), y).sum()
        gs = torch.autograd.grad(loss, list(m.parameters()), create_graph=create_graph)
        return sum(p.square().sum() for p in gs)

    (gx,) = torch.autograd.grad(f(x, True), x)
    h = 1e-5
    fd = (f((x + h * v).detach(), False) - f((x - h * v).detach(), False)) / (2 * h)
    assert float(gx.norm()) > 1.0  # not a vanishing gradient that any check would pass
    assert float((gx * v).sum()) == pytest.approx(float(fd), rel=1e-6)


def test_bad_config_names_the_value() -> None:
    with pytest.raises(ConfigError, match="variant='huge'"):
        ModelConfig(variant="huge")
    with pytest.raises(ConfigError, match="norm='instance'"):
        ModelConfig(norm="instance")


def test_channels_last_convolutions_equal_conv1d() -> None:
    from targets.model import DepthwiseConv, PatchConv

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 40, 5, generator=g)  # (B, L, C)
    pc = PatchConv(5, 3, 4)
    w = pc.proj.weight.view(3, 4, 5).permute(0, 2, 1)  # (out, k*in) -> (out, k, in) -> (out, in, k)
    ref = torch.nn.functional.conv1d(x.transpose(1, 2), w, pc.proj.bias, stride=4)  # (B, out, L/4)
    torch.testing.assert_close(pc(x), ref.transpose(1, 2))
    dw = DepthwiseConv(5)
    ref = torch.nn.functional.conv1d(x.transpose(1, 2), dw.weight.unsqueeze(1), dw.bias, padding=3, groups=5)
    torch.testing.assert_close(dw(x), ref.transpose(1, 2))


def test_group_norm_equals_torch_group_norm() -> None:
    from targets.model import Norm

    x = torch.randn(3, 12, 8)  # (B, L, C)
    n = Norm("group", 8)
    with torch.no_grad():
        n.weight.uniform_(0.5, 1.5)
        n.bias.uniform_(-1, 1)
    ref = torch.nn.functional.group_norm(x.transpose(1, 2), 1, n.weight, n.bias).transpose(1, 2)
    torch.testing.assert_close(n(x), ref, atol=1e-5, rtol=1e-4)


def test_fused_inference_attention_equals_the_explicit_one() -> None:
    m = make("nano").eval()
    x = torch.randn(4, 6, 200, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        fused = m(x)
    explicit = m(x).detach()  # grad enabled: the explicit softmax path
    torch.testing.assert_close(fused, explicit, rtol=1e-5, atol=1e-6)
