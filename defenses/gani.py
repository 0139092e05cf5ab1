"""`gani`: the ConvXformer paper's defense (Tariq et al., arXiv 2510.19352), Algorithm 1 and eqs. 1-7:
truncated-SVD adaptive clipping of the singular values plus gradient-aligned noise injection (GANI),
applied to each parameter tensor of the aggregated *batch* gradient (not per sample).

Per step t and tensor p (the mechanism itself is in defenses/lowrank.py):
    lambda_t = gamma lambda_{t-1} + (1 - gamma) ||grad||_2        eq. 2 (gamma = 0.9, lambda_0 config)
    sigma_i~ = min(sigma_i, lambda_t)                             eq. 3
    w_i = sigma_i / sum_j sigma_j                                 eq. 6
    xi ~ N(0, (sigma lambda_t)^2) in R^{k x k}, Sigma_n = xi (.) w, released U_k (S~ + Sigma_n) V_k^T.
The claimed guarantee is the paper's: sigma calibrated to the requested eps by the subsampled-Gaussian
RDP accountant (Opacus), epsilon reported by that same accountant, kind "claimed (unproven)".

Ambiguities, the choices made, and the switches (besides those listed in lowrank.py):
- What ||grad||_2 is and which lambda it feeds (`norm`): Algorithm 1 updates one lambda_hist inside
  the per-tensor loop with the current tensor's norm. `"tensor"` (default): one lambda per tensor,
  updated with that tensor's Frobenius norm -- the threshold then tracks the scale of the tensor it
  clips; `"sequential"`: Algorithm 1 to the letter, one scalar threaded through the tensors in dict
  order (and across steps); `"global"`: one lambda per step, updated with the norm of the whole
  batch gradient.
- The order of Algorithm 1 is kept: lambda is updated with the current gradient *before* clipping.
- Weights from raw singular values (eq. 6 writes sigma_i, not sigma_i~); `weights_from="clipped"`
  uses the clipped ones.
Departures: the paper's printed R(lambda) formula is not the standard subsampled-Gaussian RDP bound
and its Algorithm 1 passes the epoch index to the accountant; we use Opacus's RDP accountant
(orders up to 63 instead of the paper's 1.2..31.1 grid) over plan.steps steps.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from core.config import require
from core.errors import ConfigError
from defenses.base import Grads, TrainingPlan
from defenses.lowrank import RANK, LowRankConfig, LowRankDefense, normalized_weights
from defenses.tunable import LEARNING_RATE, Tunable

NORMS = ("tensor", "sequential", "global")
WEIGHTS_FROM = ("raw", "clipped")


@dataclasses.dataclass(frozen=True, kw_only=True)
class GaniConfig(LowRankConfig):
    """gamma: EMA momentum of the threshold; lambda0: its initial value; norm: see module docstring;
    weights_from: singular values the weights of eq. 6 are computed from ("raw" or "clipped")."""

    gamma: float = 0.9
    lambda0: float = 1.0
    norm: str = "tensor"
    weights_from: str = "raw"

    def validate(self) -> None:
        super().validate()
        require(0 <= self.gamma < 1, self, "gamma", self.gamma, "must be in [0, 1)")
        ok = self.lambda0 >= 0 and math.isfinite(self.lambda0)
        require(ok, self, "lambda0", self.lambda0, "must be a finite number >= 0")
        require(self.norm in NORMS, self, "norm", self.norm, f"one of {NORMS}")
        require(
            self.weights_from in WEIGHTS_FROM, self, "weights_from", self.weights_from,
            f"one of {WEIGHTS_FROM}",
        )


class Gani(LowRankDefense):
    name = "gani"
    config_cls = GaniConfig
    # the threshold's EMA momentum sets how far clipping lags the gradient scale (eq. 2)
    tunables = (LEARNING_RATE, RANK, Tunable(key="gamma", values=(0.5, 0.9, 0.99), label="gamma"))

    def __init__(self, config: GaniConfig, plan: TrainingPlan) -> None:
        super().__init__(config, plan)
        # "tensor": name -> lambda; "sequential"/"global": the single lambda under the key ""
        self.lam: dict[str, float] = {}

    def thresholds(self, grads: Grads) -> list[float]:
        cfg: GaniConfig = self.config
        g, lam0 = cfg.gamma, cfg.lambda0
        norms = torch.stack(torch._foreach_norm([t.detach() for t in grads.values()])).tolist()  # P x () -> (P,)
        if cfg.norm == "tensor":
            for name, nrm in zip(grads, norms, strict=True):
                self.lam[name] = g * self.lam.get(name, lam0) + (1 - g) * nrm
            return [self.lam[name] for name in grads]
        if cfg.norm == "global":
            total = math.sqrt(sum(x * x for x in norms))
            self.lam[""] = g * self.lam.get("", lam0) + (1 - g) * total
            return [self.lam[""]] * len(norms)
        out = []
        cur = self.lam.get("", lam0)
        for nrm in norms:  # Algorithm 1: lambda_hist updated inside the per-tensor loop
            cur = g * cur + (1 - g) * nrm
            out.append(cur)
        self.lam[""] = cur
        return out

    def weights(self, s_raw: torch.Tensor, s_clipped: torch.Tensor) -> torch.Tensor:
        return normalized_weights(s_raw if self.config.weights_from == "raw" else s_clipped)

    def state_dict(self) -> dict[str, Any]:
        return {"lambda": dict(self.lam)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if set(state) != {"lambda"} or not isinstance(state["lambda"], dict):
            raise ConfigError(f"{self.name}: state needs one key 'lambda' (a dict), got {sorted(state)}")
        bad = {k: v for k, v in state["lambda"].items() if not (isinstance(v, int | float) and v >= 0)}
        if bad:
            raise ConfigError(f"{self.name}: state lambda values must be numbers >= 0, got {bad}")
        self.lam = {str(k): float(v) for k, v in state["lambda"].items()}
