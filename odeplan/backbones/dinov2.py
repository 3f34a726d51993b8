"""Frozen DINOv2 patch tokens as the observation backbone (the paper's f_obs).

The weights come from a local directory only — a folder written by
``save_pretrained`` of a ``Dinov2Model`` or ``Dinov2WithRegistersModel`` (for instance
``facebook/dinov2-with-registers-small``, saved on a machine with network and copied
here). Nothing is fetched at run time: loading uses ``local_files_only``.

Frames (B, H, W, 3) uint8 are resized to a grid of 16×16 patches (224×224 for the
14-pixel patches of the released models), normalised with the ImageNet statistics the
model was trained with, and encoded; the class token and the register tokens are
dropped, so the tokens are (B, 256, hidden size) — 16×16×768 for ViT-B as in the paper.
There is no pixel decoder: PT-Flow trains and predicts in this feature space, and the
scores of such a model are feature-space errors (PSNR and SSIM need a decoder).

Needs the optional extra: ``pip install -e ".[dinov2]"`` (transformers).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from odeplan.exceptions import UsageError

# The statistics of the images DINOv2 was trained on (its image processor's defaults).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH_GRID = 16  # patches per side: N = 256 tokens, as in the paper
MODEL_TYPES = ("dinov2", "dinov2_with_registers")

HOW_TO_PROVIDE = (
    'save one where there is network, e.g. `python -c "from transformers import AutoModel; '
    "AutoModel.from_pretrained('facebook/dinov2-with-registers-small').save_pretrained('dinov2-s')\"`, "
    "copy the folder here and pass it as --backbone"
)


def is_dinov2_dir(directory: str | Path) -> bool:
    """Whether ``directory`` holds a saved DINOv2 model (its config names a DINOv2 type)."""
    config = Path(directory) / "config.json"
    if not config.is_file():
        return False
    try:
        return json.loads(config.read_text()).get("model_type") in MODEL_TYPES
    except (json.JSONDecodeError, AttributeError):
        return False


def weights_hash(directory: str | Path) -> str:
    """A hash of every weight file of the saved model (sharded or not)."""
    files = sorted(Path(directory).glob("*.safetensors")) or sorted(Path(directory).glob("*.bin"))
    if not files:
        raise UsageError(f"{directory} holds no weight files (*.safetensors or *.bin)")
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()[:16]


class Dinov2Backbone:
    """f_obs = frozen DINOv2: uint8 frames (B, H, W, 3) → patch tokens (B, 256, C)."""

    has_decoder = False

    def __init__(self, directory: str | Path, patch_grid: int = PATCH_GRID) -> None:
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise UsageError(f"no DINOv2 model at {self.directory}: {HOW_TO_PROVIDE}")
        if not is_dinov2_dir(self.directory):
            raise UsageError(
                f"{self.directory} is not a saved DINOv2 model (its config.json must name model_type "
                f"{' or '.join(MODEL_TYPES)}): {HOW_TO_PROVIDE}"
            )
        if patch_grid < 1:
            raise UsageError(f"patch_grid must be ≥ 1, got {patch_grid}")
        try:
            from transformers import AutoModel
        except ImportError as e:
            raise UsageError('the DINOv2 backbone needs transformers: pip install -e ".[dinov2]"') from e
        self.model = AutoModel.from_pretrained(self.directory, local_files_only=True).eval()
        self.model.requires_grad_(False)
        cfg = self.model.config
        self.patch = int(cfg.patch_size)
        self.skip = 1 + int(getattr(cfg, "num_register_tokens", 0))  # class token, then registers
        self.grid = patch_grid
        self.resolution = patch_grid * self.patch
        self.channels = int(cfg.hidden_size)
        self.hash = weights_hash(self.directory)
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    @property
    def tokens(self) -> tuple[int, int]:
        """(N, C) of the feature tokens."""
        return self.grid * self.grid, self.channels

    def to(self, device: torch.device) -> Dinov2Backbone:
        """The model and the pixel statistics on ``device``."""
        self.model.to(device)
        self._mean, self._std = self._mean.to(device), self._std.to(device)
        return self

    def pixels(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) → the normalised model input (B, 3, R, R)."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise UsageError(f"images must be (B, H, W, 3) uint8, got shape {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-2:] != (self.resolution, self.resolution):
            x = F.interpolate(x, size=(self.resolution, self.resolution), mode="bilinear", align_corners=False)
        return (x - self._mean) / self._std

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 images (B, H, W, 3) → patch tokens (B, N, C), class and register tokens dropped."""
        with torch.inference_mode():
            hidden = self.model(pixel_values=self.pixels(images)).last_hidden_state
        return hidden[:, self.skip :].clone()

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        raise UsageError("the DINOv2 backbone has no pixel decoder; its predictions are scored in feature space")
