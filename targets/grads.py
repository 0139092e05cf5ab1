"""The training loss and the gradients a defense asks for: mean batch or per-sample.

Loss (ConvXformer paper, Section V-C): MSE plus the "differential loss" E|v_hat - v|, both averaged
over the two velocity components; `per_example_loss` keeps the batch axis so that per-sample
gradients, MIA signals and the mean training loss all use one definition.
Per-sample gradients come from one batched pass with the book-keeping rules of targets/persample.py
(activations times output gradients). A model with a module those rules do not know falls back to
`torch.func` (functional_call + vmap + grad), where each example runs as a batch of one with its own
DropPath draws; `per_sample_gradients_vmap` is that path, and the tests' reference. Both are exact
for models whose examples do not interact (BatchNorm is refused by the defenses that need them).
"""
from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from targets.persample import hooked_per_sample_gradients

Grads = dict[str, torch.Tensor]


def per_example_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE + L1 per example: (B, 2), (B, 2) -> (B,)."""
    diff = pred - target
    return (diff.square() + diff.abs()).mean(dim=-1)


def batch_gradient(model: nn.Module, x: torch.Tensor, y: torch.Tensor,
                   drop_u: torch.Tensor | None) -> tuple[torch.Tensor, Grads]:
    """Mean loss over the batch and its gradient for every trainable parameter."""
    params = [p for p in model.parameters() if p.requires_grad]
    loss = per_example_loss(model(x, drop_u), y).mean()
    gs = torch.autograd.grad(loss, params)
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    return loss.detach(), dict(zip(names, gs, strict=True))


def per_sample_gradients(model: nn.Module, x: torch.Tensor, y: torch.Tensor,
                         drop_u: torch.Tensor | None) -> tuple[torch.Tensor, Grads]:
    """Per-example losses (B,) and per-example gradients {name: (B, *shape)}: one batched pass when
    every parameter-owning module has a book-keeping rule, else the vmap path."""
    if x.shape[0] > 0:
        hooked = hooked_per_sample_gradients(model, x, lambda xb: per_example_loss(model(xb, drop_u), y))
        if hooked is not None:
            return hooked
    return per_sample_gradients_vmap(model, x, y, drop_u)


def per_sample_gradients_vmap(model: nn.Module, x: torch.Tensor, y: torch.Tensor,
                              drop_u: torch.Tensor | None) -> tuple[torch.Tensor, Grads]:
    """Per-example losses (B,) and gradients {name: (B, *shape)} by torch.func: a batch of one per example."""
    params = {n: p.detach() for n, p in model.named_parameters() if p.requires_grad}
    buffers = {n: b.detach() for n, b in model.named_buffers()}
    if x.shape[0] == 0:
        return x.new_zeros(0), {n: p.new_zeros((0, *p.shape)) for n, p in params.items()}

    def loss_one(p: Grads, xi: torch.Tensor, yi: torch.Tensor, ui: torch.Tensor | None) -> torch.Tensor:
        u = None if ui is None else ui.unsqueeze(0)  # (n_drop,) -> (1, n_drop)
        pred = functional_call(model, (p, buffers), (xi.unsqueeze(0), u))  # (6, T) -> (1, 6, T) -> (1, 2)
        loss = per_example_loss(pred, yi.unsqueeze(0))[0]  # (2,) -> (1, 2) -> scalar
        return loss, loss

    in_u = None if drop_u is None else 0
    grads, losses = vmap(grad(loss_one, has_aux=True), in_dims=(None, 0, 0, in_u))(params, x, y, drop_u)
    return losses.detach(), grads


def group_means(grads: Grads, groups: torch.Tensor, n_groups: int) -> Grads:
    """Mean of the per-sample rows of each group: {name: (B, *shape)}, groups (B,) in
    0..n_groups-1 -> {name: (n_groups, *shape)}. Every group must have a row."""
    counts = torch.bincount(groups, minlength=n_groups)  # (n_groups,)
    if len(counts) != n_groups or bool((counts == 0).any()):
        raise ValueError(f"every one of {n_groups} groups needs a row, got counts {counts.tolist()}")
    out = {}
    for name, g in grads.items():
        sums = g.new_zeros((n_groups, *g.shape[1:])).index_add_(0, groups, g)  # (B, *s) -> (n_groups, *s)
        out[name] = sums / counts.to(g.dtype).reshape(-1, *([1] * (g.dim() - 1)))  # (n_groups,) -> (n_groups, 1..)
    return out
