"""`gani-dp`: DP-SGD's clipped and noised gradient, then GANI's truncated SVD as post-processing.

The ConvXformer paper (Tariq et al., arXiv 2510.19352, Algorithm 1, eqs. 1 and 5) keeps the top-k
singular directions of each parameter's gradient. Here that projection is applied to the output of
DP-SGD (Abadi et al., CCS 2016, Algorithm 1) instead of to the private batch gradient:

    g_i <- g_i * min(1, C / ||g_i||)                        per example, all tensors jointly
    g~   = (sum_i g_i + N(0, sigma^2 C^2 I)) / B_exp         DP-SGD's release
    G    = matricize(g~_p)                                   (out, rest), per tensor p
    released_p = U_k S_k V_k^T, the top-k SVD of G           eq. 1 on the *noised* gradient

The subspace is a function of g~ only (and of the SVD's own test vectors, drawn after the noise), so
the projection is post-processing and the claim is DP-SGD's: proven under Poisson sampling at the
accountant's (eps, delta) (docs/defenses.md section 3.8).

What survives of GANI: the rank-k release per tensor, so an update lies in a k-dimensional subspace
and the noise outside the top-k directions of the noised gradient is discarded. What does not: the
clip of singular values at an EMA lambda, and the noise shaped by the gradient's own singular values,
which are the parts that break the proof (docs/defenses.md section 4). A 1-D tensor (1 x n) or one
with min(out, rest) <= k is left as DP-SGD released it, because its rank-k truncation is itself.

Departures / choices: the subspace comes from the noised gradient (not from public data, which the
harness does not have); the SVD options are those of the low-rank family (defenses/lowrank.py).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from core.config import Config, require
from defenses.accounting import require_accounting
from defenses.base import Grads, matrix_shape
from defenses.gaussian import (
    SAMPLERS,
    ClippedGaussianDefense,
    clip_factors,
    flat_per_sample,
    per_sample_batch,
    per_sample_norms,
)
from defenses.lowrank import RANK, SVD_METHODS, truncated_svd
from defenses.tunable import CLIP_NORM, LEARNING_RATE

_DRAW_ELEMENTS = 1 << 22  # entries per chunk of stacked draws in release_samples (bounds memory)


@dataclasses.dataclass(frozen=True, kw_only=True)
class GaniDpConfig(Config):
    """max_grad_norm, accountant, noise_multiplier, sampler: as in `dpsgd`. rank: k of the
    projection. svd / exact_max_dim / oversample / power_iters: as in the low-rank family."""

    max_grad_norm: float = 1.0
    accountant: str = "rdp"
    noise_multiplier: float | None = None
    sampler: str = "poisson"
    rank: int = 10
    svd: str = "auto"
    exact_max_dim: int = 32
    oversample: int = 6
    power_iters: int = 2

    def validate(self) -> None:
        require(self.max_grad_norm > 0, self, "max_grad_norm", self.max_grad_norm, "must be > 0")
        require_accounting(self)
        require(self.sampler in SAMPLERS, self, "sampler", self.sampler, f"one of {SAMPLERS}")
        require(self.rank >= 1, self, "rank", self.rank, "must be >= 1")
        require(self.svd in SVD_METHODS, self, "svd", self.svd, f"one of {SVD_METHODS}")
        require(self.exact_max_dim >= 1, self, "exact_max_dim", self.exact_max_dim, "must be >= 1")
        require(self.oversample >= 0, self, "oversample", self.oversample, "must be >= 0")
        require(self.power_iters >= 0, self, "power_iters", self.power_iters, "must be >= 0")


class GaniDp(ClippedGaussianDefense):
    name = "gani-dp"
    config_cls = GaniDpConfig
    tunables = (LEARNING_RATE, CLIP_NORM, RANK)
    costly_draws = True  # one SVD of the canary tensor per draw

    def subspace_rank(self) -> int | None:
        return int(self.config.rank)

    def _project(self, mats: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Rank-k truncation of a stack (G, m, n); the identity where min(m, n) <= k."""
        cfg: GaniDpConfig = self.config
        m, n = mats.shape[-2:]
        if min(m, n) <= cfg.rank:
            return mats
        u, s, vh = truncated_svd(mats, cfg.rank, method=cfg.svd, exact_max_dim=cfg.exact_max_dim,
                                 oversample=cfg.oversample, power_iters=cfg.power_iters, generator=generator)
        return u @ torch.diag_embed(s) @ vh  # (G, m, k) @ (G, k, k) @ (G, k, n) -> (G, m, n)

    def release(self, grads: Grads, *, generator: torch.Generator) -> Grads:
        noised = super().release(grads, generator=generator)  # DP-SGD's release
        shapes = {name: matrix_shape(g.shape) for name, g in noised.items()}
        groups: dict[tuple[int, int], list[str]] = {}
        for name in noised:
            groups.setdefault(shapes[name], []).append(name)
        out: Grads = {}
        for (m, n), members in groups.items():  # the SVD's test vectors are drawn after all the noise
            mats = torch.stack([noised[p].reshape(m, n) for p in members])  # G x (m, n) -> (G, m, n)
            projected = self._project(mats, generator)
            for i, p in enumerate(members):
                out[p] = projected[i].reshape(noised[p].shape)  # (m, n) -> parameter shape
        return {p: out[p] for p in noised}

    def release_samples(self, grads: Grads, param: str, index: int, n: int, *,
                        generator: torch.Generator) -> np.ndarray:
        """Closed form in the noise: the clipped sum of `param` is computed once; each draw adds
        sigma C z to that tensor alone (the projection is per tensor) and truncates it, n draws
        stacked into batched SVDs."""
        clip = self.config.max_grad_norm
        batch = per_sample_batch(grads, self.name)
        factors = clip_factors(per_sample_norms(grads, batch), clip)  # (B,)
        g = grads[param]
        total = factors.to(g.dtype) @ flat_per_sample(g, batch)  # (B,) @ (B, d_p) -> (d_p,)
        m, cols = matrix_shape(g.shape[1:])
        mean = (total / self.plan.batch_size).reshape(1, m, cols)  # (d_p,) -> (1, m, n)
        std = self.sigma * clip / self.plan.batch_size
        row, col = divmod(int(index), cols)
        chunk = max(1, _DRAW_ELEMENTS // (m * cols))
        out = np.empty(n)
        for lo in range(0, n, chunk):
            k = min(chunk, n - lo)
            z = torch.randn((k, m, cols), generator=generator, dtype=g.dtype, device=generator.device)
            projected = self._project(mean + std * z.to(g.device), generator)  # (k, m, n)
            out[lo:lo + k] = projected[:, row, col].double().cpu().numpy()
        return out
