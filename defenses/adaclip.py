"""`adaclip`: AdaCliP, Pichapati, Suresh, Yu, Reddi, Kumar 2019 (arXiv 1908.07643), Algorithm 1.

Coordinate-wise adaptive clipping. With running estimates m (per-coordinate mean) and b
(per-coordinate scale) of the gradient, per step:
    w_i  = (g_i - m) / b                          per-sample, all coordinates of all tensors
    w_i <- w_i / max(1, ||w_i||_2 / C)            clip the whole transformed gradient (C = 1 in the paper)
    W    = sum_i w_i + N(0, sigma^2 C^2 I)        the Gaussian mechanism, exactly as in DP-SGD
    g~   = (b * W + B_exp m) / B_exp              map back (= b * W / B_exp + m)
    m   <- beta1 m + (1 - beta1) g~
    v    = clamp((g~ - m_old)^2 - b^2 sigma^2 C^2 / B_exp^2, h1, h2)   (noise variance removed)
    s   <- beta2 s + (1 - beta2) v
    b    = s^(1/4) * sqrt(sum_j s_j^(1/2))        the paper's noise-minimising scale (the solution of
                                                  minimise sum_j b_j^2 s.t. sum_j s_j / b_j^2 <= 1)
Why DP-SGD accounting holds: the only data-dependent quantity is W, the sum of per-example vectors
of norm <= C plus N(0, sigma^2 C^2 I) -- the subsampled Gaussian mechanism DP-SGD is accounted for.
m and b are functions of earlier releases only (`_update_estimates` reads the released g~ and
nothing else), so they are public at step t, and g~ is post-processing of W. Hence the same
calibration, guarantee and per-step claim as `dpsgd` (the shared base in defenses/gaussian.py).

Departures / choices:
- The mean is mapped back with the *expected* batch size (b * W / B_exp + m), not the realised
  Poisson batch size: adding m * |B| would release the un-noised count |B|.
- The variance update uses the mean m_old that this step's transform used (the paper's m_t);
  the noise-variance correction is that of g~ (b^2 sigma^2 C^2 / B_exp^2).
- Initial state m = 0, b = 1, s = 1/d (so that b(s) = 1): the first step is exactly DP-SGD with
  clip C. beta1, beta2, h1, h2 defaults are ours (the paper tunes them per task).
- Sampler, accountant and noise-multiplier options as in `dpsgd`.
- b is capped at `max_scale` (default 1: per coordinate, never more noise than DP-SGD with clip C).
  Not in the paper, which trains small models: the variance estimate comes from noised releases, and
  its clamp at h1 biases it upward by a fraction of the noise variance (b sigma C / B)^2; b grows with
  the estimate, the noise with b. In d coordinates the loop gains about c d (sigma C / B)^2 per step,
  which exceeds 1 for ConvXformer-pico (d = 1.7e5, B = 64): b grew 10x in 300 steps on pure noise
  (tests/test_defenses.py) and the `default` run diverged (ATE 7e6 m). The cap is a function of
  public state, so the accounting is unchanged; `max_scale: null` restores the paper's rule.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from core.config import Config, require
from core.errors import ConfigError
from defenses.accounting import require_accounting
from defenses.base import Grads, TrainingPlan, gaussian_draws
from defenses.gaussian import (
    SAMPLERS,
    PoissonGaussianDefense,
    add_noise,
    clip_factors,
    flat_per_sample,
    per_sample_batch,
    weighted_sum,
)
from defenses.tunable import CLIP_NORM, LEARNING_RATE


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdaClipConfig(Config):
    """max_grad_norm: C, the norm bound of the transformed per-sample gradient (paper: 1; the name C
    has in every defense; `clip_norm` before).
    beta1/beta2: EMA rates of the mean and variance estimates; h1/h2: clamp of the variance;
    max_scale: upper bound on the scale b (None: uncapped, the paper's rule).
    accountant, noise_multiplier, sampler: as in DpSgdConfig.
    """

    RENAMED = {"clip_norm": "max_grad_norm"}

    max_grad_norm: float = 1.0
    beta1: float = 0.9
    beta2: float = 0.99
    h1: float = 1e-12
    h2: float = 1e2
    max_scale: float | None = 1.0
    accountant: str = "rdp"
    noise_multiplier: float | None = None
    sampler: str = "poisson"

    def validate(self) -> None:
        require(self.max_grad_norm > 0, self, "max_grad_norm", self.max_grad_norm, "must be > 0")
        require(0 <= self.beta1 < 1, self, "beta1", self.beta1, "must be in [0, 1)")
        require(0 <= self.beta2 < 1, self, "beta2", self.beta2, "must be in [0, 1)")
        require(self.h1 > 0, self, "h1", self.h1, "must be > 0 (b must stay positive)")
        require(self.h2 >= self.h1, self, "h2", self.h2, f"must be >= h1={self.h1}")
        require(self.max_scale is None or self.max_scale > 0, self, "max_scale", self.max_scale,
                "must be > 0 (or null for no cap)")
        require_accounting(self)
        require(self.sampler in SAMPLERS, self, "sampler", self.sampler, f"one of {SAMPLERS}")


class AdaClip(PoissonGaussianDefense):
    name = "adaclip"
    config_cls = AdaClipConfig
    tunables = (LEARNING_RATE, CLIP_NORM)

    def __init__(self, config: AdaClipConfig, plan: TrainingPlan) -> None:
        super().__init__(config, plan)
        # name -> tensor of the parameter's shape; empty until the first release sees the shapes
        self.mean: Grads = {}
        self.var: Grads = {}
        self.scale: Grads = {}
        self._scratch: torch.Tensor | None = None  # work buffer, not state

    def clip_norm(self) -> float | None:
        return float(self.config.max_grad_norm)

    def _init_estimates(self, grads: Grads) -> None:
        d = sum(g.shape[1:].numel() for g in grads.values())  # coordinates of the whole model
        for name, g in grads.items():
            shape, kw = g.shape[1:], {"dtype": g.dtype, "device": g.device}
            self.mean[name] = torch.zeros(shape, **kw)
            self.var[name] = torch.full(shape, 1.0 / d, **kw)
            self.scale[name] = torch.ones(shape, **kw)

    def release(self, grads: Grads, *, generator: torch.Generator) -> Grads:
        cfg = self.config
        batch = per_sample_batch(grads, self.name)
        if not self.mean:
            self._init_estimates(grads)
        if set(grads) != set(self.mean):
            raise ConfigError(
                f"{self.name}: gradient names {sorted(grads)} differ from the state's {sorted(self.mean)}"
            )
        m, b = self.mean, self.scale
        norms = self._transformed_norms(grads, batch)  # (B,)
        self._clip_ratios = norms / cfg.max_grad_norm
        factors = clip_factors(norms, cfg.max_grad_norm)  # (B,)
        # sum_i f_i (g_i - m) / b = (sum_i f_i g_i - m sum_i f_i) / b, without a (B, d) copy of w
        f_sum = factors.sum()
        w_sum = {p: (s - f_sum * m[p]) / b[p] for p, s in weighted_sum(grads, factors).items()}
        noised = add_noise(w_sum, self.sigma * cfg.max_grad_norm, generator)
        n_exp = self.plan.batch_size
        released = {name: self.scale[name] * noised[name] / n_exp + self.mean[name] for name in grads}
        self._update_estimates(released)
        return released

    def canary_gradient(self, param: str, index: int, norm: float, like: Grads) -> Grads:
        """The example g_c = m + b * (norm e) from the public state: its transformed gradient
        (g_c - m) / b is exactly the Dirac norm * e, which clipping at C = norm leaves whole."""
        if not self.mean:
            self._init_estimates(like)
        out = {k: self.mean[k].detach().clone().unsqueeze(0) for k in like}  # shape -> (1, *shape)
        # (1, *shape) -> (d_p,); shape -> (d_p,)
        out[param].view(-1)[index] += norm * float(self.scale[param].reshape(-1)[index])
        return out

    def release_samples(self, grads: Grads, param: str, index: int, n: int, *,
                        generator: torch.Generator) -> np.ndarray:
        """Closed form at the current state: b_j (w_j + sigma C z) / B_exp + m_j, with
        w_j = sum_i f_i (g_ij - m_j) / b_j computed once (the estimates are not updated)."""
        cfg = self.config
        batch = per_sample_batch(grads, self.name)
        if not self.mean:
            self._init_estimates(grads)
        factors = clip_factors(self._transformed_norms(grads, batch), cfg.max_grad_norm)  # (B,)
        column = flat_per_sample(grads[param], batch)[:, index]  # (B, d_p) -> (B,)
        m_j = float(self.mean[param].reshape(-1)[index])  # shape -> (d_p,)
        b_j = float(self.scale[param].reshape(-1)[index])  # shape -> (d_p,)
        w_j = float((factors.to(column.dtype) * (column - m_j)).sum()) / b_j
        b_exp = self.plan.batch_size
        return gaussian_draws(b_j * w_j / b_exp + m_j, b_j * self.sigma * cfg.max_grad_norm / b_exp, n, generator)

    def _transformed_norms(self, grads: Grads, batch: int) -> torch.Tensor:
        """||(g_i - m) / b|| over all tensors jointly: (B,). One reused scratch buffer, because fresh
        multi-megabyte temporaries per tensor cost more in page faults than the arithmetic."""
        biggest = max(g.numel() for g in grads.values())
        ref = next(iter(grads.values()))
        if self._scratch is None or self._scratch.numel() < biggest or self._scratch.dtype != ref.dtype:
            self._scratch = torch.empty(biggest, dtype=ref.dtype, device=ref.device)
        sq = []
        for p, g in grads.items():
            t = self._scratch[: g.numel()].view(g.shape)  # (B, *shape) view of the scratch buffer
            torch.sub(g, self.mean[p], out=t).div_(self.scale[p])  # (g_i - m) / b, broadcast over B
            sq.append(torch.linalg.vector_norm(flat_per_sample(t, batch), dim=1))  # (B, d_p) -> (B,)
        return torch.stack(sq).pow(2).sum(0).sqrt()  # (P, B) -> (B,)

    def _update_estimates(self, released: Grads) -> None:
        """Update m, s, b from the released (noised) gradient only: post-processing."""
        cfg = self.config
        noise_sd = self.sigma * cfg.max_grad_norm / self.plan.batch_size  # std of W / B_exp per coordinate
        new_mean, new_var = {}, {}
        for name, r in released.items():
            m_old, b = self.mean[name], self.scale[name]
            new_mean[name] = cfg.beta1 * m_old + (1 - cfg.beta1) * r
            v = ((r - m_old).pow(2) - (b * noise_sd).pow(2)).clamp(cfg.h1, cfg.h2)
            new_var[name] = cfg.beta2 * self.var[name] + (1 - cfg.beta2) * v
        total_sd = sum(float(s.sqrt().sum()) for s in new_var.values())  # sum_j s_j^(1/2)
        self.mean, self.var = new_mean, new_var
        self.scale = {name: s.pow(0.25) * total_sd**0.5 for name, s in new_var.items()}
        if cfg.max_scale is not None:
            self.scale = {name: b.clamp(max=cfg.max_scale) for name, b in self.scale.items()}

    def state_dict(self) -> dict[str, Any]:
        return {
            "mean": {k: v.clone() for k, v in self.mean.items()},
            "var": {k: v.clone() for k, v in self.var.items()},
            "scale": {k: v.clone() for k, v in self.scale.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if set(state) != {"mean", "var", "scale"}:
            raise ConfigError(f"{self.name}: state needs keys ['mean', 'scale', 'var'], got {sorted(state)}")
        names = set(state["mean"])
        if set(state["var"]) != names or set(state["scale"]) != names:
            raise ConfigError(f"{self.name}: state's mean/var/scale name different tensors")
        for name, b in state["scale"].items():
            if not bool(torch.all(b > 0)):
                raise ConfigError(f"{self.name}: state scale[{name!r}] must be > 0 everywhere")
        self.mean = {k: v.clone() for k, v in state["mean"].items()}
        self.var = {k: v.clone() for k, v in state["var"].items()}
        self.scale = {k: v.clone() for k, v in state["scale"].items()}
