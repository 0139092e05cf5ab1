"""The book-keeping per-sample gradients (targets/persample.py) against torch.func's vmap path and a
one-example loop, for every norm kind that allows them, and the fallback for modules without a rule."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from targets.grads import per_example_loss, per_sample_gradients, per_sample_gradients_vmap
from targets.model import ModelConfig, build_model
from targets.persample import hooked_per_sample_gradients

RTOL, ATOL = 1e-4, 1e-6  # float32 sums taken in a different order


def batch(n: int, n_drop: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 6, 200, generator=g), torch.randn(n, 2, generator=g), torch.rand(n, n_drop, generator=g)


@pytest.mark.parametrize("norm", ["layer", "group"])
@pytest.mark.parametrize("variant", ["pico", "nano"])
def test_hooked_gradients_equal_the_vmap_path(variant: str, norm: str) -> None:
    m = build_model(ModelConfig(variant=variant, norm=norm), generator=torch.Generator().manual_seed(1)).train()
    x, y, u = batch(6, m.n_drop)
    hooked = hooked_per_sample_gradients(m, x, lambda xb: per_example_loss(m(xb, u), y))
    assert hooked is not None, "every module of ConvXformer has a rule"
    losses, grads = hooked
    ref_losses, ref = per_sample_gradients_vmap(m, x, y, u)
    assert list(grads) == list(ref) == [n for n, _ in m.named_parameters()]
    assert torch.allclose(losses, ref_losses, rtol=RTOL, atol=ATOL)
    for name in ref:
        assert grads[name].shape == ref[name].shape, name
        scale = float(ref[name].abs().max()) + 1e-12
        assert float((grads[name] - ref[name]).abs().max()) <= 1e-4 * scale, name
    # the examples differ, so a rule mixing up the batch axis would not pass the comparison above
    assert not torch.allclose(ref["head.weight"][0], ref["head.weight"][1])


def test_drop_path_draws_reach_the_hooked_path() -> None:
    m = build_model(ModelConfig(variant="pico"), generator=torch.Generator().manual_seed(2)).train()
    x, y, u = batch(3, m.n_drop)
    _, kept = per_sample_gradients(m, x, y, torch.ones_like(u))
    _, dropped = per_sample_gradients(m, x, y, torch.zeros_like(u))
    # every residual branch dropped: the blocks' own weights get no gradient at all
    assert float(dropped["stages.0.0.pw2.weight"].abs().max()) == 0.0
    assert float(kept["stages.0.0.pw2.weight"].abs().max()) > 0.0


class Twice(nn.Module):
    """A Linear used twice (gradients of both uses add up) and a frozen bias."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(4, 4)
        self.out = nn.Linear(4, 2)
        self.out.bias.requires_grad_(False)

    def forward(self, x: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        return self.out(torch.tanh(self.lin(torch.tanh(self.lin(x)))).mean(1))  # (B, T, 4) -> (B, 2)


class Custom(nn.Module):
    """A parameter owned by a module the rules do not know."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.tensor([1.5, -0.5]))

    def forward(self, x: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        return x.mean(dim=(1, 2))[:, None] * self.scale  # (B, T, C) -> (B, 2)


def test_shared_modules_and_frozen_parameters() -> None:
    m = Twice()
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(5, 3, 4, generator=g), torch.randn(5, 2, generator=g)
    losses, grads = hooked_per_sample_gradients(m, x, lambda xb: per_example_loss(m(xb), y))
    assert set(grads) == {"lin.weight", "lin.bias", "out.weight"}
    for i in range(5):  # against a plain one-example backward
        m.zero_grad()
        per_example_loss(m(x[i:i + 1]), y[i:i + 1]).sum().backward()
        for name, p in m.named_parameters():
            if p.requires_grad:
                assert torch.allclose(grads[name][i], p.grad, rtol=RTOL, atol=ATOL), name


def test_a_module_without_a_rule_falls_back_to_vmap() -> None:
    m = Custom()
    g = torch.Generator().manual_seed(4)
    x, y = torch.randn(4, 3, 5, generator=g), torch.randn(4, 2, generator=g)
    assert hooked_per_sample_gradients(m, x, lambda xb: per_example_loss(m(xb), y)) is None
    losses, grads = per_sample_gradients(m, x, y, None)
    _, ref = per_sample_gradients_vmap(m, x, y, None)
    assert torch.allclose(grads["scale"], ref["scale"])
    assert grads["scale"].shape == (4, 2)


def test_an_enclosing_no_grad_does_not_change_the_result() -> None:
    m = build_model(ModelConfig(variant="pico"), generator=torch.Generator().manual_seed(6))
    x, y, u = batch(3, m.n_drop, seed=1)
    _, free = per_sample_gradients(m, x, y, u)
    with torch.no_grad():
        _, inside = per_sample_gradients(m, x, y, u)
    for name in free:
        assert torch.equal(free[name], inside[name]), name
