"""Per-sample gradients from one batched forward and backward pass, by book-keeping: each layer's
per-example parameter gradient is a product of the activation it saw and the gradient of the loss
with respect to its output (Goodfellow 2015, "Efficient per-example gradient computations";
the book-keeping form of Bu, Wang, Zha, Karypis 2023, "Differentially private optimization on
large model at small cost", ICML, Section 3: activations kept in the forward pass, output
gradients taken from one back-propagation of the summed loss).

For a layer y = f(a; theta) applied to every example separately, the gradient of example i's loss
is a function of (a_i, dL_i/dy_i) alone, and dL_i/dy_i is the i-th slice of d(sum_j L_j)/dy because
no other example's loss depends on y_i. So one back-propagation of the summed per-example loss,
taken with respect to the layer *outputs* only (the batch weight gradients are never formed), gives
every example's gradient. The rules, per parameter-owning module type:
    Linear         dW_i = sum_t g_it a_it^T,  db_i = sum_t g_it             a: (B, T, in), g: (B, T, out)
    LayerNorm      dgamma_i = sum_t g_it * xhat_it,  dbeta_i = sum_t g_it   xhat: a normalised over C
    Norm("group")  as LayerNorm, xhat normalised over (T, C) per example
    DepthwiseConv  dw_i[c, j] = sum_t g_itc pad(a)_i,t+j,c,  db_i = sum_t g_it
Exact only when examples do not interact inside the network: BatchNorm does, and the per-sample
defenses refuse it (defenses/base.py). A model holding a module without a rule returns None from
`hooked_per_sample_gradients`, and targets/grads.py falls back to `torch.func.vmap`, which is also
the reference the tests compare this with.
"""
from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from targets.model import DepthwiseConv, Norm

Grads = dict[str, torch.Tensor]
LossFn = Callable[[torch.Tensor], torch.Tensor]


def _seq(t: torch.Tensor) -> torch.Tensor:
    """(B, *, C) -> (B, T, C) with T the product of the middle dimensions (T = 1 for (B, C))."""
    return t.reshape(t.shape[0], -1, t.shape[-1])  # (B, *, C) -> (B, T, C)


def _linear(mod: nn.Linear, a: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
    a3, g3 = _seq(a), _seq(g)  # (B, T, in), (B, T, out)
    out = {"weight": torch.bmm(g3.transpose(1, 2), a3)}  # (B, out, T) @ (B, T, in) -> (B, out, in)
    if mod.bias is not None:
        out["bias"] = g3.sum(1)  # (B, T, out) -> (B, out)
    return out


def _affine(xhat: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample gradients of xhat * weight + bias with channel-wise weight and bias."""
    return {"weight": _seq(g * xhat).sum(1), "bias": _seq(g).sum(1)}  # (B, T, C) -> (B, C)


def _layer_norm(mod: nn.LayerNorm, a: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
    xhat = nn.functional.layer_norm(a, mod.normalized_shape, eps=mod.eps)  # no affine: (B, T, C)
    return _affine(xhat, g)


def _group_norm(mod: Norm, a: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
    xhat = nn.functional.layer_norm(a, a.shape[-2:])  # over (T, C) per example, as Norm.forward
    return _affine(xhat, g)


def _depthwise(mod: DepthwiseConv, a: torch.Tensor, g: torch.Tensor) -> dict[str, torch.Tensor]:
    pad, n = mod.k // 2, a.shape[1]
    ap = nn.functional.pad(a, (0, 0, pad, pad))  # (B, T, C) -> (B, T + k - 1, C)
    taps = [(g * ap[:, j:j + n]).sum(1) for j in range(mod.k)]  # k x (B, C)
    return {"weight": torch.stack(taps, dim=-1), "bias": g.sum(1)}  # (B, C, k), (B, C)


Rule = Callable[[nn.Module, torch.Tensor, torch.Tensor], dict[str, torch.Tensor]]
RULES: dict[type, Rule] = {
    nn.Linear: _linear,
    nn.LayerNorm: _layer_norm,
    DepthwiseConv: _depthwise,
}


def _rule_of(mod: nn.Module) -> Rule | None:
    if isinstance(mod, Norm):  # only the group kind owns parameters directly (layer: a LayerNorm child)
        return _group_norm if mod.kind == "group" else None
    return RULES.get(type(mod))


def hooked_per_sample_gradients(model: nn.Module, x: torch.Tensor, loss_of: LossFn
                                ) -> tuple[torch.Tensor, Grads] | None:
    """(per-example losses (B,), {name: (B, *shape)}) of every trainable parameter, from one batched
    pass; loss_of maps the batch x to per-example losses (B,). None when some module owning a
    trainable parameter has no rule (the caller then uses the vmap path)."""
    owners: dict[nn.Module, tuple[str, Rule]] = {}
    for prefix, mod in model.named_modules():
        own = [p for p in mod.parameters(recurse=False) if p.requires_grad]
        if not own:
            continue
        rule = _rule_of(mod)
        if rule is None:
            return None
        owners[mod] = (prefix, rule)
    seen: list[tuple[nn.Module, torch.Tensor, torch.Tensor]] = []  # (module, input, output) per call

    def keep(mod: nn.Module, args: tuple, out: torch.Tensor) -> None:
        seen.append((mod, args[0].detach(), out))

    handles = [m.register_forward_hook(keep) for m in owners]
    try:
        with torch.enable_grad():  # as torch.func.grad, this ignores an enclosing no_grad
            losses = loss_of(x)  # (B,)
            outs = torch.autograd.grad(losses.sum(), [o for _, _, o in seen], allow_unused=True)
    finally:
        for h in handles:
            h.remove()
    acc: Grads = {}
    for (mod, a, o), g in zip(seen, outs, strict=True):
        prefix, rule = owners[mod]
        g = torch.zeros_like(o) if g is None else g
        for local, val in rule(mod, a, g).items():
            name = f"{prefix}.{local}" if prefix else local
            acc[name] = acc[name] + val if name in acc else val  # a module used twice adds its uses
    grads: Grads = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            # a parameter the loss never reached has zero gradient, as under vmap
            grads[name] = acc[name].reshape(len(x), *p.shape) if name in acc else p.new_zeros((len(x), *p.shape))
    return losses.detach(), grads
