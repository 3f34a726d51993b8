"""A state model's tokens from a camera frame and proprioception (privileged distillation).

A state world model reads the arm's proprioception and the objects' poses. A robot with
a camera has the first and a frame, not the second. ``CameraStateBackbone`` gives the
state model its tokens from what the robot has: the proprioceptive dimensions normalised
as the state backbone normalises them, and the object dimensions estimated from the
frame by ``ObjectEstimator``. The estimator is a small CNN whose feature maps end in
spatial-softmax keypoints (the expected image position of each map's activation), read
together with the proprioception by an MLP. ``odeplan train-camera`` fits it on the
demonstrations, where the simulator recorded the frames and the poses together. The
state-trained field, heads and behaviour cloning then run from frames unchanged: the
estimator is the only part that sees pixels, and the object poses the environment
still reports are never read.

An angle with a symmetry (a square block's yaw repeats every 90°) is estimated as
(cos kψ, sin kψ) and read back in (−π/k, π/k]: the frame cannot tell the turns apart.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from odeplan import checkpoint
from odeplan.backbones.state import StateBackbone
from odeplan.data import IMAGE_KEY
from odeplan.exceptions import UsageError

CAMERA_FORMAT = "odeplan.camera"
ESTIMATOR_DIR = "camera"  # the estimator's folder inside a world-model checkpoint


@dataclass(frozen=True)
class CameraConfig:
    """image_size: square frames (H = W); width: channels of the convolutions; keypoints:
    feature maps read as image positions; hidden: the MLP's width; proprio_dims: how many
    proprioceptive token dimensions it reads; object_dims: the token dimensions it
    estimates (indices into the state token); periodic: (index into object_dims, k) for
    angles repeating every 2π/k; reads_proprio: whether the MLP reads the proprioception beside
    the keypoints (in demonstrations the hand is where the block is, a shortcut that does not
    hold once a policy drives)."""

    image_size: int = 96
    width: int = 16
    keypoints: int = 32
    hidden: int = 256
    proprio_dims: int = 9
    object_dims: tuple[int, ...] = ()
    periodic: tuple[tuple[int, int], ...] = ()
    reads_proprio: bool = True

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 512:
            raise UsageError(f"image_size must be in [16, 512], got {self.image_size}")
        if min(self.width, self.keypoints, self.hidden) < 1 or self.proprio_dims < 0:
            raise UsageError("width, keypoints and hidden must be ≥ 1, proprio_dims ≥ 0")
        if not self.object_dims:
            raise UsageError("object_dims must name the token dimensions the frame gives")
        for i, k in self.periodic:
            if not (0 <= i < len(self.object_dims)) or k < 1:
                raise UsageError(f"periodic entry ({i}, {k}): index must be in [0, {len(self.object_dims)}), k ≥ 1")

    @property
    def outputs(self) -> int:
        return len(self.object_dims) + len(self.periodic)


def _conv(cin: int, cout: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2), nn.GroupNorm(8, cout), nn.SiLU())


class ObjectEstimator(nn.Module):
    """(frames (B, H, W, 3) uint8, proprioceptive tokens (B, P)) → the object token
    dimensions (B, len(object_dims)), angles with a symmetry in radians then normalised."""

    angle_mean: torch.Tensor
    angle_std: torch.Tensor

    def __init__(self, config: CameraConfig, angle_mean: np.ndarray | None = None,
                 angle_std: np.ndarray | None = None) -> None:  # fmt: skip
        super().__init__()
        self.config = config
        w = config.width
        self.features = nn.Sequential(
            _conv(3, w, 5, 2), _conv(w, w, 3, 1), _conv(w, 2 * w, 3, 2), _conv(2 * w, 2 * w, 3, 1),
            nn.Conv2d(2 * w, config.keypoints, 1),
        )  # fmt: skip
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.mlp = nn.Sequential(
            nn.Linear(2 * config.keypoints + config.proprio_dims * config.reads_proprio, config.hidden), nn.SiLU(),
            nn.Linear(config.hidden, config.hidden), nn.SiLU(), nn.Linear(config.hidden, config.outputs),
        )  # fmt: skip
        n = len(config.periodic)
        # the periodic dimensions' normalisation in the state token (mean, std), to map radians there
        self.register_buffer("angle_mean", torch.as_tensor(angle_mean if angle_mean is not None else np.zeros(n),
                                                            dtype=torch.float32))  # fmt: skip
        self.register_buffer("angle_std", torch.as_tensor(angle_std if angle_std is not None else np.ones(n),
                                                           dtype=torch.float32))  # fmt: skip

    def keypoints(self, x: torch.Tensor) -> torch.Tensor:
        """Frames (B, 3, H, W) in [-1, 1] → expected (x, y) of each feature map, (B, 2K) in [-1, 1]."""
        maps = self.features(x)
        b, k, h, w = maps.shape
        weights = torch.softmax(maps.flatten(2) * self.log_temperature.exp(), dim=-1).view(b, k, h, w)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        return torch.cat([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=1)

    def raw(self, frames: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The network's outputs (B, outputs): the object dimensions, each periodic one's slot
        holding cos kψ, then sin kψ of each periodic one (the training loss compares these)."""
        s = self.config.image_size
        if frames.ndim != 4 or tuple(frames.shape[1:]) != (s, s, 3):
            raise UsageError(f"frames must be (B, {s}, {s}, 3) uint8, got shape {tuple(frames.shape)}")
        x = frames.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        points = self.keypoints(x)
        return self.mlp(torch.cat([points, proprio.float()], dim=1) if self.config.reads_proprio else points)

    def forward(self, frames: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.decode_raw(self.raw(frames, proprio))

    def decode_raw(self, out: torch.Tensor) -> torch.Tensor:
        """``raw``'s outputs → the object token dimensions (each angle read back in (−π/k, π/k])."""
        n = len(self.config.object_dims)
        est = out[:, :n].clone()
        for j, (i, k) in enumerate(self.config.periodic):
            angle = torch.atan2(out[:, n + j], out[:, i]) / k
            est[:, i] = (angle - self.angle_mean[j]) / self.angle_std[j]
        return est

    def raw_targets(self, objects: torch.Tensor) -> torch.Tensor:
        """What ``raw`` should give for object token dimensions ``objects`` (B, n): each periodic
        one's slot holds cos kψ and sin kψ is appended (ψ in radians, from the token)."""
        out = [objects.clone()]
        for j, (i, k) in enumerate(self.config.periodic):
            angle = objects[:, i] * self.angle_std[j] + self.angle_mean[j]
            out[0][:, i] = torch.cos(k * angle)
            out.append(torch.sin(k * angle)[:, None])
        return torch.cat(out, dim=1)


class CameraStateBackbone(StateBackbone):
    """The state backbone's tokens with its object dimensions read off a camera frame.

    ``encode`` takes the observation dict: the frame under ``image_key`` and the
    proprioceptive keys of the state backbone; any object pose in it is ignored."""

    def __init__(self, state: StateBackbone, estimator: ObjectEstimator, image_key: str = IMAGE_KEY,
                 estimator_hash: str = "") -> None:  # fmt: skip
        super().__init__(state.keys, state.mean, state.std, state.sizes)
        self.state = state
        self.estimator = estimator.eval()
        self.image_key = image_key
        self.estimator_hash = estimator_hash
        dims = np.asarray(estimator.config.object_dims)
        self.object_dims = dims
        self.proprio_dims = np.setdiff1d(np.arange(self.mean.shape[0]), dims)
        if len(self.proprio_dims) != estimator.config.proprio_dims:
            raise UsageError(
                f"the estimator reads {estimator.config.proprio_dims} proprioceptive dimensions, the state "
                f"token leaves {len(self.proprio_dims)} beside the object ones"
            )
        self.observed_keys = tuple(
            k for k, sl in self.groups().items() if not set(range(sl.start, sl.stop)) & set(dims)
        )

    @property
    def image_size(self) -> int:
        return self.estimator.config.image_size

    def to(self, device: str | torch.device) -> CameraStateBackbone:
        self.estimator.to(device)
        return self

    def proprio_tokens(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The proprioceptive dimensions of the state token (..., P), normalised."""
        parts = []
        lead: tuple[int, ...] = ()
        for key, sl in self.groups().items():
            if key in self.observed_keys:
                if key not in obs:
                    raise UsageError(f"observation lacks {key!r}; this camera model reads {list(self.observed_keys)}")
                x = np.asarray(obs[key], dtype=np.float32)
                lead = x.shape[:-1]
                parts.append((x - self.mean[sl]) / self.std[sl])
        return np.concatenate(parts, axis=-1).reshape(*lead, -1)

    def encode(self, obs: Mapping[str, np.ndarray]) -> torch.Tensor:
        """Observation arrays with leading dims (B) or none → tokens (B, 1, C) or (1, C)."""
        if self.image_key not in obs:
            raise UsageError(f"this world model reads camera frames: the observation lacks {self.image_key!r} "
                             f"(keys: {sorted(obs)})")  # fmt: skip
        frames = np.asarray(obs[self.image_key])
        single = frames.ndim == 3
        p = self.proprio_tokens(obs)
        if single:
            frames, p = frames[None], p[None]
        device = next(self.estimator.parameters()).device
        with torch.inference_mode():
            est = self.estimator(torch.from_numpy(np.ascontiguousarray(frames)).to(device),
                                 torch.from_numpy(p).to(device))  # fmt: skip
            tokens = torch.empty(frames.shape[0], self.mean.shape[0], device=device)
            tokens[:, self.proprio_dims] = torch.from_numpy(p).to(device)
            tokens[:, self.object_dims] = est
        return tokens.unsqueeze(-2) if not single else tokens

    def state_dict(self) -> dict[str, object]:
        return {"kind": "camera_state", "state": self.state.state_dict(), "image_key": self.image_key,
                "estimator": ESTIMATOR_DIR, "hash": self.estimator_hash}  # fmt: skip


def estimator_hash(directory: str | Path) -> str:
    return hashlib.sha256((Path(directory) / "model.safetensors").read_bytes()).hexdigest()[:16]


def save_estimator(directory: str | Path, net: ObjectEstimator, extra: dict[str, Any] | None = None) -> str:
    """Write the estimator (atomically) and return its hash."""
    config = {"camera": {**net.config.__dict__, "object_dims": list(net.config.object_dims),
                         "periodic": [list(p) for p in net.config.periodic]}, **(extra or {})}  # fmt: skip
    checkpoint.save(directory, config, dict(net.state_dict()), kind=CAMERA_FORMAT)
    return estimator_hash(directory)


def load_estimator(directory: str | Path) -> ObjectEstimator:
    config, weights, _ = checkpoint.load(directory, kind=CAMERA_FORMAT)
    c = dict(config["camera"])
    c["object_dims"] = tuple(c["object_dims"])
    c["periodic"] = tuple(tuple(p) for p in c["periodic"])
    net = ObjectEstimator(CameraConfig(**c))
    net.load_state_dict(weights)
    return net.eval()


def load_camera_backbone(recorded: Mapping[str, Any], world_dir: str | Path) -> CameraStateBackbone:
    """The backbone a world-model checkpoint records (kind 'camera_state'), its estimator in
    ``world_dir/<estimator>``, checked against the hash it recorded."""
    where = Path(world_dir) / str(recorded.get("estimator", ESTIMATOR_DIR))
    if not (where / "model.safetensors").exists():
        raise UsageError(f"the camera estimator of this world model is missing: expected it in {where}")
    digest = estimator_hash(where)
    if recorded.get("hash") and digest != recorded["hash"]:
        raise UsageError(f"the camera estimator at {where} is not the one this world model records")
    state = StateBackbone.from_state_dict(recorded["state"])
    return CameraStateBackbone(state, load_estimator(where), str(recorded.get("image_key", IMAGE_KEY)), digest)


def rebase_estimator(net: ObjectEstimator, old: StateBackbone, new: StateBackbone) -> ObjectEstimator:
    """A copy of ``net``, fitted to ``old``'s normalised tokens, that gives ``new``'s for the same
    frames (a teacher retrained on other data normalises by other means and stds): the same
    physical estimates, exactly, with no refitting. Both backbones must read the same keys."""
    if list(old.keys) != list(new.keys) or old.mean.shape != new.mean.shape:
        raise UsageError(f"the teachers read different states: {list(old.keys)} against {list(new.keys)}")
    c = net.config
    dims = np.asarray(c.object_dims)
    periodic = {i for i, _ in c.periodic}
    angles = dims[[i for i, _ in c.periodic]]
    out = ObjectEstimator(c, new.mean[angles], new.std[angles])
    out.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("angle_")}, strict=False)
    with torch.no_grad():
        last, first = out.mlp[-1], out.mlp[0]
        assert isinstance(last, nn.Linear) and isinstance(first, nn.Linear)
        for j, d in enumerate(dims):  # out_new = (out_old · σ_old + μ_old − μ_new) / σ_new
            if j in periodic:  # cos kψ in radians: the same under any normalisation
                continue
            scale = float(old.std[d] / new.std[d])
            last.weight[j] *= scale
            last.bias[j] = last.bias[j] * scale + float((old.mean[d] - new.mean[d]) / new.std[d])
        if c.reads_proprio:  # its proprioceptive inputs, read in the new normalisation
            p = np.setdiff1d(np.arange(old.mean.shape[0]), dims)
            k = 2 * c.keypoints
            ratio = torch.as_tensor(new.std[p] / old.std[p], dtype=torch.float32)
            shift = torch.as_tensor((new.mean[p] - old.mean[p]) / old.std[p], dtype=torch.float32)
            first.bias.add_(first.weight[:, k:] @ shift)  # x_old = x_new · σ_new / σ_old + (μ_new − μ_old) / σ_old
            first.weight[:, k:] *= ratio
    return out.eval()


def object_dims_of(state: StateBackbone, object_keys: Sequence[str]) -> tuple[int, ...]:
    """The token dimensions of ``object_keys`` in a state backbone."""
    groups = state.groups()
    missing = [k for k in object_keys if k not in groups]
    if missing:
        raise UsageError(f"the state model reads no {missing} (it reads {list(groups) or list(state.keys)})")
    return tuple(i for k in object_keys for i in range(groups[k].start, groups[k].stop))
