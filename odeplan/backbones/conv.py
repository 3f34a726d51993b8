"""A small convolutional autoencoder as the observation backbone for 64×64 frames.

f_obs: image (B, H, W, 3) uint8 → feature tokens (B, N, C) with N = (H/8)·(W/8) patch
tokens; g_obs: tokens → image. Trained on the episode frames (``odeplan
train-backbone``) with L1 plus a structural term on image gradients (LPIPS needs
pretrained weights that cannot be had here). Frozen while PT-Flow trains.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from odeplan import checkpoint
from odeplan.exceptions import UsageError


@dataclass(frozen=True)
class ConvConfig:
    """image_size (square, a multiple of 8), channels C of each token, width of the convs."""

    image_size: int = 64
    channels: int = 32
    width: int = 32  # 64 costs ~29 GMAC per batch of 64 on the CPU: seconds per step

    def __post_init__(self) -> None:
        if self.image_size % 8 or self.image_size < 16:
            raise UsageError(f"image_size must be a multiple of 8 and ≥ 16, got {self.image_size}")
        if self.channels < 1 or self.width < 1:
            raise UsageError("channels and width must be ≥ 1")

    @property
    def tokens(self) -> tuple[int, int]:
        side = self.image_size // 8
        return side * side, self.channels


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(8, cout), nn.SiLU())


class ConvBackbone(nn.Module):
    has_decoder = True

    def __init__(self, config: ConvConfig) -> None:
        super().__init__()
        self.config = config
        w, c = config.width, config.channels
        self.encoder = nn.Sequential(
            _block(3, w, 2), _block(w, w, 1), _block(w, 2 * w, 2), _block(2 * w, 2 * w, 1),
            _block(2 * w, 2 * w, 2), nn.Conv2d(2 * w, c, 1),
        )  # fmt: skip
        self.decoder = nn.Sequential(
            nn.Conv2d(c, 2 * w, 3, 1, 1), nn.SiLU(),
            nn.Upsample(scale_factor=2), _block(2 * w, 2 * w, 1),
            nn.Upsample(scale_factor=2), _block(2 * w, w, 1),
            nn.Upsample(scale_factor=2), _block(w, w, 1), nn.Conv2d(w, 3, 3, 1, 1),
        )  # fmt: skip

    @property
    def tokens(self) -> tuple[int, int]:
        return self.config.tokens

    def _check(self, images: torch.Tensor) -> None:
        s = self.config.image_size
        if images.ndim != 4 or tuple(images.shape[1:]) != (s, s, 3):
            raise UsageError(f"images must be (B, {s}, {s}, 3), got shape {tuple(images.shape)}")

    def encode_pixels(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3, H, W) in [0, 1] → tokens (B, N, C)."""
        return self.encoder(x * 2 - 1).flatten(2).transpose(1, 2)

    def decode_pixels(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (B, N, C) → x̂ (B, 3, H, W) in [0, 1] (not clamped while training)."""
        b, n, c = tokens.shape
        side = math.isqrt(n)
        return (self.decoder(tokens.transpose(1, 2).reshape(b, c, side, side)) + 1) / 2

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 images (B, H, W, 3) → tokens (B, N, C)."""
        self._check(images)
        return self.encode_pixels(images.permute(0, 3, 1, 2).float() / 255.0)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens → uint8 images (B, H, W, 3)."""
        x = self.decode_pixels(tokens).clamp(0, 1)
        return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1)


def image_loss(pred: torch.Tensor, target: torch.Tensor, gradient_weight: float = 1.0) -> torch.Tensor:
    """L1 plus L1 between horizontal and vertical image gradients (edges and texture)."""

    def grads(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]

    (pgx, pgy), (tgx, tgy) = grads(pred), grads(target)
    return F.l1_loss(pred, target) + gradient_weight * (F.l1_loss(pgx, tgx) + F.l1_loss(pgy, tgy))


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    """Peak signal-to-noise ratio [dB] of uint8 images."""
    mse = float(np.mean((pred.astype(np.float64) - target.astype(np.float64)) ** 2))
    return float(10 * np.log10(255.0**2 / max(mse, 1e-10)))


def ssim(pred: np.ndarray, target: np.ndarray) -> float:
    """Structural similarity of uint8 images (…, H, W, 3): 7×7 uniform windows, averaged."""
    x = torch.from_numpy(pred.astype(np.float64) / 255).reshape(-1, *pred.shape[-3:]).permute(0, 3, 1, 2)
    y = torch.from_numpy(target.astype(np.float64) / 255).reshape(-1, *target.shape[-3:]).permute(0, 3, 1, 2)
    pool = lambda t: F.avg_pool2d(t, 7, 1)  # noqa: E731
    mx, my = pool(x), pool(y)
    vx, vy, cxy = pool(x * x) - mx**2, pool(y * y) - my**2, pool(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def load_backbone(directory: str | Path) -> ConvBackbone:
    config, weights, _ = checkpoint.load(directory, kind=checkpoint.BACKBONE_FORMAT)
    net = ConvBackbone(ConvConfig(**config["backbone"]))
    net.load_state_dict(weights)
    return net.eval()


def backbone_hash(directory: str | Path) -> str:
    return hashlib.sha256((Path(directory) / "model.safetensors").read_bytes()).hexdigest()[:16]
