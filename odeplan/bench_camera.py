"""``odeplan bench camera``: where a camera checkpoint's estimator puts the objects, and where it errs.

A camera checkpoint plans with the state teacher's world model and heads, the object poses
read off the frame (``odeplan.backbones.camera``). Its closed-loop failures follow the
estimator's errors, and those are not spread evenly: a frame in which the hand is beside
the object, or holds it, is where an estimator fitted on demonstrations puts the object in
the hand. This benchmark gives, on recorded episodes (the simulator's poses are the truth),
the error of each object dimension in the observation's own units, with its bias (mean
error), per situation (the hand beside the object, the object lifted, the object clear of
the hand, the goal images; ``odeplan.backbones.camera_errors``), against holding the
episode's first frame's pose (a model that never looks again). The same frames are then
scored brighter and darker and shifted by whole pixels (what a knocked camera does, to
first order), and the teacher's world model predicts 16 frames ahead from the camera's
tokens, from the true state's, and by copying the start.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from odeplan.backbones.camera import CameraStateBackbone, load_camera_backbone
from odeplan.backbones.camera_errors import error_summary, situation_errors, wrapped_error
from odeplan.backbones.train_camera import camera_samples, camera_tokens, prediction_errors
from odeplan.exceptions import UsageError


def load_camera_checkpoint(checkpoint: str | Path) -> CameraStateBackbone:
    """The camera backbone of the checkpoint folder ``checkpoint`` (``odeplan train-camera``'s --out)."""
    world_dir = Path(checkpoint) / "world"
    config_file = world_dir / "config.json"
    if not config_file.exists():
        raise UsageError(f"no world model at {world_dir}: --checkpoint must be a checkpoint folder")
    recorded = json.loads(config_file.read_text())["backbone"]
    if recorded.get("kind") != "camera_state":
        raise UsageError(f"{checkpoint} reads {recorded.get('kind')!r}, not camera frames: bench camera takes a camera "
                         "checkpoint (odeplan train-camera's --out)")  # fmt: skip
    return load_camera_backbone(recorded, world_dir)


def shifted(frames: np.ndarray, pixels: int, rng: np.random.Generator) -> np.ndarray:
    """Each frame moved by ``pixels`` in a random direction (rounded to whole pixels), the
    edge pixels repeated into what it uncovers."""
    if pixels == 0:
        return frames
    n, h, w, _ = frames.shape
    angle = rng.uniform(0, 2 * np.pi, size=n)
    dx, dy = np.rint(pixels * np.cos(angle)).astype(int), np.rint(pixels * np.sin(angle)).astype(int)
    padded = np.pad(frames, ((0, 0), (pixels, pixels), (pixels, pixels), (0, 0)), mode="edge")
    out = np.empty_like(frames)
    for i in range(n):
        out[i] = padded[i, pixels - dy[i] : pixels - dy[i] + h, pixels - dx[i] : pixels - dx[i] + w]
    return out


def brightened(frames: np.ndarray, share: float) -> np.ndarray:
    """Frames offset by ``share`` of full scale (as the ``brightness`` disturbance does)."""
    return np.clip(frames.astype(np.float64) + 255.0 * share, 0, 255).astype(np.uint8)


def bench_camera(
    checkpoint: str | Path, data: Sequence[str | Path], brightness: Sequence[float] = (-0.2, 0.2),
    shifts: Sequence[int] = (2, 4), seed: int = 0, progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """The estimator of camera checkpoint ``checkpoint`` on the episodes of ``data`` (HDF5 files
    with frames of its size): per situation, per brightness offset and per pixel shift, the RMS
    error and bias of each object dimension in physical units, and the teacher's 16-frame
    prediction from the camera's tokens (see the module's docstring)."""
    backbone = load_camera_checkpoint(checkpoint)
    net, state = backbone.estimator, backbone.state
    frames, tokens, episode, first, goal = camera_samples(data, state, backbone.image_key)
    if frames.shape[1] != backbone.image_size:
        raise UsageError(f"the episodes' frames are {frames.shape[1]}×{frames.shape[2]}; this checkpoint reads "
                         f"{backbone.image_size}×{backbone.image_size} (collect with --image-size "
                         f"{backbone.image_size})")  # fmt: skip
    dims = [int(d) for d in backbone.object_dims]
    periodic = net.config.periodic
    groups = backbone.groups()
    names = [next(f"{k}[{d - sl.start}]" for k, sl in groups.items() if sl.start <= d < sl.stop) for d in dims]
    rows = np.arange(len(tokens))
    truth = tokens[:, dims] * state.std[dims] + state.mean[dims]

    def error(images: np.ndarray) -> np.ndarray:
        cam = camera_tokens(net, images, tokens, rows)
        return wrapped_error(cam[:, dims] * state.std[dims] + state.mean[dims], truth, periodic)

    rng = np.random.default_rng(seed)
    variants = [("brightness", b) for b in brightness] + [("shift_px", s) for s in shifts]
    bar = tqdm(total=1 + len(variants), desc="bench camera", disable=not progress)
    cam = camera_tokens(net, frames, tokens, rows)  # the situations score it; perturbed frames below
    bar.update()
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint), "data": [str(d) for d in data], "episodes": int(episode.max()) + 1,
        "frames": len(tokens), "image_size": backbone.image_size, "object_dims": names,
        "units": "the observation's own (m; rad for angles, wrapped by their symmetry)",
        "situations": situation_errors(state, dims, periodic, cam, tokens, first, goal),
    }  # fmt: skip
    result["perturbed"] = []
    for kind, amount in variants:
        images = brightened(frames, float(amount)) if kind == "brightness" else shifted(frames, int(amount), rng)
        result["perturbed"].append({"kind": kind, "amount": amount, **error_summary(error(images))})
        bar.update()
    bar.close()
    if goal.sum() == episode.max() + 1:  # every episode has its goal image, the prediction's goal
        result["prediction_16"] = prediction_errors(Path(checkpoint) / "world", cam, tokens, episode, rows)
    return result
