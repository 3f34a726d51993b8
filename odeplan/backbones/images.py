"""Image backbones by folder, and their features cached next to the episode file.

An image backbone is a folder: either a convolutional autoencoder written by
``odeplan train-backbone`` or a saved DINOv2 model (``odeplan.backbones.dinov2``);
``load_image_backbone`` tells them apart by their config. ``pixel_episodes`` encodes
each episode once and caches the tokens (``<file>.features/<backbone hash>.npz``), so
PT-Flow training never re-encodes a frame. ``PixelBackboneRef`` is what a world-model
checkpoint records of the backbone it was trained on.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from odeplan.backbones.conv import backbone_hash as conv_hash
from odeplan.backbones.conv import load_backbone
from odeplan.backbones.dinov2 import Dinov2Backbone, is_dinov2_dir
from odeplan.data import IMAGE_KEY, episode_frames
from odeplan.exceptions import UsageError


def backbone_kind(directory: str | Path) -> str:
    """'dinov2' or 'conv' for a backbone folder; a clear error for anything else."""
    directory = Path(directory)
    if is_dinov2_dir(directory):
        return "dinov2"
    if (directory / "model.safetensors").is_file() and (directory / "config.json").is_file():
        return "conv"
    raise UsageError(
        f"{directory} is not an image backbone: expected a folder from `odeplan train-backbone` "
        "or a saved DINOv2 model (config.json with model_type dinov2 and its weights)"
    )


def load_image_backbone(directory: str | Path, kind: str | None = None) -> Any:
    """The backbone in ``directory``: a ``ConvBackbone`` or a ``Dinov2Backbone``."""
    kind = kind or backbone_kind(directory)
    if kind == "dinov2":
        return Dinov2Backbone(directory)
    if kind == "conv":
        return load_backbone(directory)
    raise UsageError(f"unknown image backbone kind {kind!r}; expected 'conv' or 'dinov2'")


def backbone_hash(net: Any, directory: str | Path) -> str:
    if isinstance(net, Dinov2Backbone):
        return f"{net.hash}-g{net.grid}"
    return conv_hash(directory)


def pixel_episodes(
    data: str | Path, backbone_dir: str | Path, progress: bool = False, image_key: str = IMAGE_KEY
) -> tuple[Any, list[np.ndarray], list[np.ndarray]]:
    """(backbone, tokens per episode (T, N, C) float32, timestamps), cached next to ``data``;
    ``image_key``: the observation key of the frames."""
    net = load_image_backbone(backbone_dir)
    suffix = "" if image_key == IMAGE_KEY else f"-{image_key}"
    cache = Path(str(data) + ".features") / f"{backbone_hash(net, backbone_dir)}{suffix}.npz"
    frames, stamps = episode_frames(data, image_key)
    if cache.exists():
        with np.load(cache) as f:
            if len(f.files) == len(frames):
                return net, [f[f"ep_{i}"] for i in range(len(frames))], stamps
    tokens = []
    with torch.inference_mode():
        for ep in tqdm(frames, desc="encode frames", unit="episode", disable=not progress):
            chunks = np.array_split(ep, max(1, len(ep) // 64))
            tokens.append(torch.cat([net.encode(torch.from_numpy(c)) for c in chunks]).float().numpy())
    cache.parent.mkdir(exist_ok=True)
    tmp = cache.with_name(cache.stem + ".tmp.npz")
    arrays: dict[str, np.ndarray] = {f"ep_{i}": t for i, t in enumerate(tokens)}
    np.savez(tmp, **arrays)  # type: ignore[arg-type]
    os.replace(tmp, cache)
    return net, tokens, stamps


def image_training_set(
    data: str | Path, backbone_dir: str | Path, progress: bool = False, image_key: str = IMAGE_KEY
) -> tuple[PixelBackboneRef, list[np.ndarray], list[np.ndarray], list[np.ndarray] | None]:
    """What training on image features needs: the checkpoint's record of the backbone, the
    cached tokens and timestamps per episode, and the frames themselves when the backbone
    can decode (for PSNR and SSIM; None for DINOv2, scored in feature space only)."""
    net, tokens, stamps = pixel_episodes(data, backbone_dir, progress=progress, image_key=image_key)
    frames = episode_frames(data, image_key)[0] if net.has_decoder else None
    return PixelBackboneRef(backbone_dir, net, image_key), tokens, stamps, frames


class PixelBackboneRef:
    """What a PT-Flow checkpoint records of its frozen image backbone: its kind, where it is
    and which weights (a hash), so that loading finds the same one."""

    def __init__(self, directory: str | Path, net: Any | None = None, image_key: str = IMAGE_KEY) -> None:
        self.directory = Path(directory)
        self.image_key = image_key
        self.kind = backbone_kind(directory)
        self.net = net if net is not None else load_image_backbone(directory, self.kind)
        self.hash = backbone_hash(self.net, directory)

    @property
    def tokens(self) -> tuple[int, int]:
        return tuple(self.net.tokens)

    def state_dict(self) -> dict[str, object]:
        return {"directory": str(self.directory.resolve()), "hash": self.hash, "image_key": self.image_key}


def load_recorded_backbone(recorded: dict[str, Any]) -> Any:
    """The image backbone a world-model checkpoint names, checked against the hash it recorded."""
    where = recorded["directory"]
    if not Path(where).exists():
        raise UsageError(f"the image backbone this model was trained with is missing: {where}")
    net = load_image_backbone(where, recorded.get("kind"))
    if backbone_hash(net, where) != recorded["hash"]:
        raise UsageError(f"the image backbone at {where} is not the one this model was trained with")
    return net
