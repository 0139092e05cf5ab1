"""ConvXformer (the ConvXformer paper, Section IV-B and Table "Brief Configurations").

Stem Conv1d(6, C1, k=4, s=4) + norm; four stages, each a downsampling Conv1d(k=2, s=2) + norm
(not before stage I) followed by B_i blocks; a block is a depthwise Conv1d(k=7, p=3) + norm, a
post-norm Transformer encoder layer with sinusoidal positional encoding (n_head heads, d_ff = 4C),
an inverted bottleneck (pointwise 4x, GELU, pointwise) + norm, DropPath and a residual; global
average pooling and a linear head to (vx, vy).

Departures from the paper, all deliberate:
- The time axis shrinks 200 -> 50 -> 25 -> 12 -> 6 (docs/architecture.md section 6: no downsampling before
  stage I); the paper's text is inconsistent about a final length of 3.
- `norm` is a config choice: "batch" (the paper's BatchNorm) or a per-sample norm ("layer": LayerNorm
  over channels at each time step; "group": GroupNorm with one group). Per-sample-gradient defenses
  need a per-sample norm, and the default uses one for every defense so rows compare like with like.
- Convolutions run channels-last as matrix products: the stem and downsampling convolutions
  (kernel = stride) as patch matrices (`PatchConv`), the pointwise ones as `nn.Linear`, the depthwise
  one as a sum of shifted copies; each is the same linear map as the paper's Conv1d (tests compare with
  `torch.nn.functional.conv1d`) and several times faster to differentiate on a CPU.
- Attention is written from `nn.Linear` with explicit softmax(QK^T/sqrt(d))V whenever autograd
  records, so per-sample gradients (torch.func) and double back-propagation (gradient inversion)
  work on the CPU; without gradients (every prediction) the fused `scaled_dot_product_attention`
  computes the same map faster (tests compare the two).
- DropPath takes its randomness as an input (`drop_u`, uniform draws per example and per path)
  instead of reading a global RNG, so training is reproducible from a generator and per-sample
  gradients under `vmap` see exactly the masks of the batched computation.
- The accelerometer's z channel enters the network minus g = 9.80665 m/s^2 (`remove_gravity`, a
  fixed, data-independent constant, so it costs no privacy). The features are in a gravity-aligned
  frame, so without it every time step carries a ~9.8 offset that a per-sample LayerNorm turns
  into the dominant feature: measured on the `default` data, pico with LayerNorm stayed at the
  predict-zero loss (~1.4) for 4 epochs in every seed tried, and reached 0.19 with the offset removed.
  The paper's BatchNorm absorbs the offset, which is why the paper does not need this.
- Small CPU variants (`pico`, `nano`, `micro`) reduce widths, depths and heads for the smoke and
  default profiles; their sizes are printed in the run's table.
"""
from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from core.config import Config, require

# name -> (channels, depths, heads). alpha..delta are the paper's table; the rest are CPU variants.
VARIANTS: dict[str, tuple[tuple[int, ...], tuple[int, ...], int]] = {
    "alpha": ((64, 128, 256, 512), (2, 2, 2, 2), 8),
    "beta": ((64, 128, 256, 512), (3, 3, 3, 3), 8),
    "gamma": ((72, 144, 288, 576), (3, 3, 4, 3), 8),
    "delta": ((96, 192, 384, 768), (4, 4, 6, 4), 8),
    "micro": ((32, 64, 128, 256), (1, 1, 2, 1), 8),
    "nano": ((24, 48, 96, 192), (1, 1, 1, 1), 4),
    "pico": ((16, 32, 48, 64), (1, 1, 1, 1), 4),
}
NORMS = ("batch", "layer", "group")
GRAVITY = 9.80665  # m/s^2, standard gravity


@dataclasses.dataclass(frozen=True, kw_only=True)
class ModelConfig(Config):
    """Which ConvXformer to build."""

    variant: str = "nano"
    norm: str = "layer"
    drop_path: float = 0.1
    remove_gravity: bool = True
    in_channels: int = 6
    out_dim: int = 2

    def validate(self) -> None:
        require(self.variant in VARIANTS, self, "variant", self.variant, f"choose one of {sorted(VARIANTS)}")
        require(self.norm in NORMS, self, "norm", self.norm, f"choose one of {NORMS}")
        require(0.0 <= self.drop_path < 1.0, self, "drop_path", self.drop_path, "must be in [0, 1)")
        require(self.in_channels > 0, self, "in_channels", self.in_channels, "must be > 0")
        require(self.out_dim > 0, self, "out_dim", self.out_dim, "must be > 0")
        require(not self.remove_gravity or self.in_channels == 6, self, "remove_gravity", self.remove_gravity,
                "needs the 6-channel gyro-then-accel layout (in_channels=6)")


class Norm(nn.Module):
    """Normalization of a channels-last (B, L, C) tensor.

    "batch": BatchNorm over (B, L) per channel (the paper's); "layer": LayerNorm over C at each
    time step; "group": one-group GroupNorm, i.e. over (L, C) per example with per-channel affine.
    """

    def __init__(self, kind: str, channels: int) -> None:
        super().__init__()
        self.kind = kind
        if kind == "batch":
            self.norm: nn.Module = nn.BatchNorm1d(channels)
        elif kind == "layer":
            self.norm = nn.LayerNorm(channels)
        else:
            self.weight = nn.Parameter(torch.ones(channels))
            self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "batch":
            return self.norm(x.reshape(-1, x.shape[-1])).view_as(x)  # (B, L, C) -> (B*L, C) -> (B, L, C)
        if self.kind == "layer":
            return self.norm(x)
        return nn.functional.layer_norm(x, x.shape[-2:]) * self.weight + self.bias


class PatchConv(nn.Module):
    """Conv1d with kernel k and stride k (the stem, k=4, and the downsampling layers, k=2) on a
    channels-last tensor: non-overlapping patches times a (out, k*in) matrix, which is the same
    linear map as the convolution and far faster to differentiate on a CPU."""

    def __init__(self, c_in: int, c_out: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.proj = nn.Linear(k * c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        n_out = n // self.k
        patches = x[:, : n_out * self.k].reshape(b, n_out, self.k * c)  # (B, L, C) -> (B, L/k, k*C)
        return self.proj(patches)


class DepthwiseConv(nn.Module):
    """Depthwise Conv1d(kernel 7, padding 3, groups=C) on a channels-last (B, L, C) tensor."""

    def __init__(self, channels: int, k: int = 7) -> None:
        super().__init__()
        self.k = k
        bound = 1.0 / math.sqrt(k)
        self.weight = nn.Parameter(torch.empty(channels, k).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pad = self.k // 2
        xp = nn.functional.pad(x, (0, 0, pad, pad))  # (B, L, C) -> (B, L + k - 1, C)
        n = x.shape[1]
        # a sum of k shifted copies: cheaper than unfold and batched natively under vmap
        out = torch.addcmul(self.bias, xp[:, 0:n], self.weight[:, 0])  # bias + x * w_0, one op
        for j in range(1, self.k):
            out = torch.addcmul(out, xp[:, j:j + n], self.weight[:, j])
        return out


def drop_path(x: torch.Tensor, u: torch.Tensor | None, p: float) -> torch.Tensor:
    """Stochastic depth: zero a residual branch per example when its uniform draw u < p."""
    if u is None or p == 0.0:
        return x
    keep = (u >= p).to(x.dtype) / (1.0 - p)  # (B,)
    return x * keep.view(-1, *([1] * (x.dim() - 1)))  # (B,) -> (B, 1, ..., 1)


def sinusoidal_encoding(length: int, dim: int, device: torch.device) -> torch.Tensor:
    """The Transformer's fixed positional encoding, (length, dim)."""
    pos = torch.arange(length, device=device, dtype=torch.float32)[:, None]  # (L, 1)
    freq = torch.exp(torch.arange(0, dim, 2, device=device, dtype=torch.float32) * (-math.log(1e4) / dim))
    pe = torch.zeros(length, dim, device=device)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return pe


class EncoderLayer(nn.Module):
    """Post-norm Transformer encoder layer (the paper: residual + LayerNorm after MHA and FFN)."""

    def __init__(self, dim: int, heads: int, p_drop: float) -> None:
        super().__init__()
        self.heads, self.p_drop = heads, p_drop
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ln1 = nn.LayerNorm(dim)
        self.ff1 = nn.Linear(dim, 4 * dim)
        self.ff2 = nn.Linear(4 * dim, dim)
        self.ln2 = nn.LayerNorm(dim)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        h = self.heads
        qkv = self.qkv(x).view(b, n, 3, h, c // h)  # (B, L, 3C) -> (B, L, 3, H, D)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # (B, L, 3, H, D) -> 3 x (B, H, L, D)
        if torch.is_grad_enabled():  # explicit: twice differentiable, and batched by vmap, everywhere
            att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(c // h), dim=-1)  # (B, H, L, L)
            out = att @ v  # (B, H, L, D)
        else:  # inference (predictions, MIA signals, TRA): the same map by the fused kernel, ~20% faster
            out = nn.functional.scaled_dot_product_attention(q, k, v)  # (B, H, L, D)
        out = out.transpose(1, 2).reshape(b, n, c)  # (B, H, L, D) -> (B, L, H, D) -> (B, L, C)
        return self.proj(out)

    def forward(self, x: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        u1, u2 = (None, None) if u is None else (u[:, 0], u[:, 1])
        x = self.ln1(x + drop_path(self.attention(x), u1, self.p_drop))
        ff = self.ff2(nn.functional.gelu(self.ff1(x)))
        return self.ln2(x + drop_path(ff, u2, self.p_drop))


class Block(nn.Module):
    """ConvNeXt block with an integrated Transformer encoder; uses three DropPath draws.
    Works channels-last: (B, L, C) in and out."""

    n_drop = 3

    def __init__(self, dim: int, heads: int, norm: str, p_drop: float) -> None:
        super().__init__()
        self.p_drop = p_drop
        self.dwconv = DepthwiseConv(dim)
        self.norm1 = Norm(norm, dim)
        self.encoder = EncoderLayer(dim, heads, p_drop)
        self.pw1 = nn.Linear(dim, 4 * dim)  # pointwise Conv1d(k=1) == Linear over channels
        self.pw2 = nn.Linear(4 * dim, dim)
        self.norm2 = Norm(norm, dim)

    def forward(self, x: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        y = self.norm1(self.dwconv(x))  # (B, L, C)
        y = y + sinusoidal_encoding(y.shape[1], y.shape[2], y.device)
        y = self.encoder(y, None if u is None else u[:, :2])
        y = self.norm2(self.pw2(nn.functional.gelu(self.pw1(y))))
        return x + drop_path(y, None if u is None else u[:, 2], self.p_drop)


class ConvXformer(nn.Module):
    """IMU window (B, 6, 200) -> horizontal velocity (B, 2)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        channels, depths, heads = VARIANTS[cfg.variant]
        self.cfg = cfg
        self.stem = PatchConv(cfg.in_channels, channels[0], 4)
        self.stem_norm = Norm(cfg.norm, channels[0])
        self.downs = nn.ModuleList()
        self.stages = nn.ModuleList()
        for i, (c, d) in enumerate(zip(channels, depths, strict=True)):
            self.downs.append(nn.Identity() if i == 0 else nn.Sequential(
                PatchConv(channels[i - 1], c, 2), Norm(cfg.norm, c)))
            self.stages.append(nn.ModuleList(Block(c, heads, cfg.norm, cfg.drop_path) for _ in range(d)))
        self.head = nn.Linear(channels[-1], cfg.out_dim)
        # subtracted from the input (gravity on accel z, channel 5 of RoNIN's gyro-then-accel layout)
        offset = torch.zeros(cfg.in_channels, 1)
        if cfg.remove_gravity and cfg.in_channels == 6:
            offset[5, 0] = GRAVITY
        self.register_buffer("input_offset", offset, persistent=False)
        self.n_drop = Block.n_drop * sum(depths)

    def features(self, x: torch.Tensor, drop_u: torch.Tensor | None = None) -> torch.Tensor:
        """Penultimate features (B, C4): the input of the linear head (used by analytic GIA)."""
        x = x - self.input_offset  # (B, 6, T) - (6, 1)
        h = self.stem_norm(self.stem(x.transpose(1, 2)))  # (B, 6, 200) -> (B, 200, 6) -> (B, 50, C1)
        j = 0
        for down, blocks in zip(self.downs, self.stages, strict=True):
            h = down(h)  # (B, L, C_{i-1}) -> (B, L/2, C_i)
            for blk in blocks:
                h = blk(h, None if drop_u is None else drop_u[:, j:j + Block.n_drop])
                j += Block.n_drop
        return h.mean(dim=1)  # (B, L, C4) -> (B, C4)

    def forward(self, x: torch.Tensor, drop_u: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, 6, T); drop_u: (B, n_drop) uniform draws enabling DropPath, or None (no drop)."""
        return self.head(self.features(x, drop_u))


def build_model(cfg: ModelConfig, *, generator: torch.Generator) -> ConvXformer:
    """A ConvXformer with weights drawn from `generator` (PyTorch's default init schemes)."""
    model = ConvXformer(cfg)
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, nn.Linear | DepthwiseConv):
                # PyTorch's default for Conv1d/Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for both
                bound = 1.0 / math.sqrt(mod.weight[0].numel())
                mod.weight.uniform_(-bound, bound, generator=generator)
                if mod.bias is not None:
                    mod.bias.uniform_(-bound, bound, generator=generator)
    return model


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
