"""Training the convolutional backbone on episode frames.

``train_backbone`` fits the autoencoder on every frame of a demonstration file
(AdamW, cosine decay, progress bar) and writes a checkpoint; ``conv.load_backbone`` reads
it back. Encoding episodes with it (or with DINOv2) and caching the tokens is
``odeplan.backbones.images``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from odeplan import checkpoint
from odeplan.backbones.conv import ConvBackbone, ConvConfig, image_loss, psnr
from odeplan.data import IMAGE_KEY, episode_frames


def train_backbone(
    data: str | Path, out: str | Path, config: ConvConfig | None = None, steps: int = 3000, batch: int = 32,
    lr: float = 1e-3, seed: int = 0, progress: bool = True, image_key: str = IMAGE_KEY,
) -> dict[str, float]:  # fmt: skip
    """Train on the frames of ``data`` (the last tenth of the episodes held out); returns the
    held-out PSNR [dB] and writes the checkpoint to ``out``."""
    frames, _ = episode_frames(data, image_key)
    config = config or ConvConfig(image_size=int(frames[0].shape[1]))
    held = max(1, len(frames) // 10)
    train = np.concatenate(frames[:-held])
    test = np.concatenate(frames[-held:])
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = ConvBackbone(config)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    bar = tqdm(range(steps), desc="train backbone", disable=not progress)
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * step / steps))
        x = torch.from_numpy(train[rng.integers(0, len(train), batch)]).permute(0, 3, 1, 2).float() / 255
        loss = image_loss(net.decode_pixels(net.encode_pixels(x)), x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
    net.eval()
    with torch.inference_mode():
        recon = np.concatenate([net.decode(net.encode(torch.from_numpy(c))).numpy() for c in np.array_split(test, 8)])
    result = {"ae_psnr": psnr(recon, test), "steps": float(steps)}
    checkpoint.save(out, {"backbone": dataclasses.asdict(config), "result": result}, net.state_dict(),
                    kind=checkpoint.BACKBONE_FORMAT)  # fmt: skip
    return result
