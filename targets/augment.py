"""Training-time augmentation (ConvXformer paper, Section IV-A, and RoNIN's RandomHoriRotate).

Paper: a horizontal transform T = S (R K) with rotation R(theta), theta ~ U[0, Theta_max], scale
S = s I, s ~ U[1 - D_s, 1 + D_s], skew K = [[1, k], [0, 1]], k ~ U[-D_k, D_k]; then additive Gaussian
noise N(0, sigma^2); values Theta_max = pi/4, D_s = 0.2, D_k = 0.1, sigma = 0.01. Then a random
horizontal rotation (uniform yaw, RoNIN). Departure, stated: the paper does not say which
quantities T acts on; here it acts on the horizontal (x, y) components of the gyro and the accel
channels *and* on the velocity target, so that the augmented pair stays consistent (a linear map of
the horizontal plane maps positions, hence velocities and accelerations, alike). Noise is added to
features only.
"""
from __future__ import annotations

import dataclasses
import math

import torch

from core.config import Config, require


@dataclasses.dataclass(frozen=True, kw_only=True)
class AugmentConfig(Config):
    enabled: bool = True
    rotation_max: float = math.pi / 4
    scale: float = 0.2
    skew: float = 0.1
    noise_std: float = 0.01
    random_yaw: bool = True

    def validate(self) -> None:
        require(self.rotation_max >= 0, self, "rotation_max", self.rotation_max, "must be >= 0")
        require(0 <= self.scale < 1, self, "scale", self.scale, "must be in [0, 1)")
        require(self.skew >= 0, self, "skew", self.skew, "must be >= 0")
        require(self.noise_std >= 0, self, "noise_std", self.noise_std, "must be >= 0")


def _rotation(theta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (B,) -> (B, 2, 2)


def yaw_rotation(theta: float) -> torch.Tensor:
    """The (2, 2) rotation of the horizontal plane by `theta` radians."""
    return _rotation(torch.tensor([theta], dtype=torch.float32))[0]  # (1, 2, 2) -> (2, 2)


def horizontal_transform(x: torch.Tensor, y: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply per-example 2x2 maps t (B, 2, 2) to gyro xy, accel xy of x (B, 6, T) and to y (B, 2)."""
    x = x.clone()
    for lo in (0, 3):  # gyro x,y at channels 0-1, accel x,y at channels 3-4
        x[:, lo:lo + 2] = t @ x[:, lo:lo + 2]  # (B, 2, 2) @ (B, 2, T) -> (B, 2, T)
    return x, (t @ y.unsqueeze(-1)).squeeze(-1)  # (B, 2) -> (B, 2, 1) -> (B, 2)


def augment(x: torch.Tensor, y: torch.Tensor, cfg: AugmentConfig, *,
            generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Augment a batch x (B, 6, T), y (B, 2); returns new tensors."""
    if not cfg.enabled or x.shape[0] == 0:
        return x, y
    b = x.shape[0]
    u = torch.rand(b, 4, generator=generator)
    theta = u[:, 0] * cfg.rotation_max
    s = 1 - cfg.scale + 2 * cfg.scale * u[:, 1]
    k = (2 * u[:, 2] - 1) * cfg.skew
    skew = torch.eye(2).repeat(b, 1, 1)  # (B, 2, 2)
    skew[:, 0, 1] = k
    t = s[:, None, None] * (_rotation(theta) @ skew)  # (B, 2, 2)
    if cfg.random_yaw:
        t = _rotation(u[:, 3] * 2 * math.pi) @ t
    x, y = horizontal_transform(x, y, t)
    if cfg.noise_std > 0:
        x = x + cfg.noise_std * torch.randn(x.shape, generator=generator)
    return x, y
