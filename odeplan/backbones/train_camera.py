"""``odeplan train-camera``: a state checkpoint made to run from camera frames.

The estimator (``odeplan.backbones.camera``) is fitted on demonstration frames to the
object dimensions of the state tokens the teacher's state backbone gives for the same
instant (and on each episode's goal image to the goal's). The output folder is a whole
checkpoint: the teacher's world model with the camera backbone in place of its state
one, its heads and behaviour cloning copied (the inputs that never varied in their
demonstrations given unit std, ``unamplify_constant_inputs``), and ``camera_report.json`` with
the held-out errors (every tenth episode is held out, the last when there are fewer than ten).
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from odeplan.backbones.camera import (
    ESTIMATOR_DIR,
    CameraConfig,
    CameraStateBackbone,
    ObjectEstimator,
    load_camera_backbone,
    object_dims_of,
    rebase_estimator,
    save_estimator,
)  # fmt: skip
from odeplan.backbones.camera_errors import situation_errors, wrapped_error
from odeplan.backbones.state import StateBackbone
from odeplan.data import IMAGE_KEY, EpisodeReader
from odeplan.device import resolve_device
from odeplan.exceptions import UsageError


def _teacher_state(teacher: Path) -> tuple[dict[str, Any], StateBackbone]:
    config_file = teacher / "world" / "config.json"
    if not config_file.exists():
        raise UsageError(f"no world model at {teacher / 'world'}: the teacher is a state checkpoint folder")
    config = json.loads(config_file.read_text())
    if config["backbone"].get("kind") != "state":
        raise UsageError(f"the teacher at {teacher} must read the state; it reads {config['backbone'].get('kind')!r}")
    return config, StateBackbone.from_state_dict(config["backbone"])


def camera_samples(
    files: Sequence[str | Path], state: StateBackbone, image_key: str = IMAGE_KEY
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frames (F, H, W, 3) uint8, tokens (F, C), episode index (F,), first-frame index (F,),
    goal-image mask (F,)) of every frame of every episode, each episode's goal image appended
    to it (its last row)."""
    frames: list[np.ndarray] = []
    tokens: list[np.ndarray] = []
    episode: list[np.ndarray] = []
    first: list[np.ndarray] = []
    goal: list[np.ndarray] = []
    count = 0
    for path in files:
        for ep in EpisodeReader(path).episodes():
            if image_key not in ep.obs:
                raise UsageError(f"{path} has no {image_key!r} frames; collect with --image-size 96")
            views = [(ep.obs[image_key], state.encode(ep.obs).squeeze(-2).numpy())]
            if image_key in ep.goal:
                views.append((ep.goal[image_key][None], state.encode(ep.goal).reshape(1, -1).numpy()))
            start = int(sum(len(f) for f in frames))
            for view, (f, t) in enumerate(views):
                frames.append(f)
                tokens.append(t)
                episode.append(np.full(len(f), count))
                first.append(np.full(len(f), start))
                goal.append(np.full(len(f), view == 1))
            count += 1
    if not frames:
        raise UsageError(f"no episodes in {list(map(str, files))}")
    sizes = {f.shape[1:] for f in frames}
    if len(sizes) != 1 or next(iter(sizes))[0] != next(iter(sizes))[1]:
        raise UsageError(f"frames must be square and of one size across the files, got {sorted(sizes)}")
    return np.concatenate(frames), np.concatenate(tokens).astype(np.float32), np.concatenate(episode), \
        np.concatenate(first), np.concatenate(goal)  # fmt: skip


def _augment(frames: torch.Tensor, rng: np.random.Generator, shift: int, brightness: float) -> torch.Tensor:
    """Random shifts of up to ``shift`` pixels (edge pixels repeated) and a brightness offset of
    up to ``brightness`` of full scale, per frame."""
    x = frames
    if shift:
        b, h, w, _ = x.shape
        padded = torch.nn.functional.pad(x.permute(0, 3, 1, 2).float(), (shift,) * 4, mode="replicate")
        dx, dy = rng.integers(0, 2 * shift + 1, size=(2, b))
        x = torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])
        x = x.permute(0, 2, 3, 1)
    if brightness:
        offset = torch.from_numpy(rng.uniform(-brightness, brightness, size=(x.shape[0], 1, 1, 1)) * 255)
        x = (x.float() + offset.float()).clamp(0, 255)
    return x.round().to(torch.uint8) if x.dtype != torch.uint8 else x


def train_camera(
    teacher: str | Path, data: Sequence[str | Path], out: str | Path, object_keys: Sequence[str] = ("object_state",),
    periodic: Sequence[tuple[int, int]] = (), steps: int = 4000, batch: int = 64, lr: float = 1e-3, seed: int = 0,
    shift: int = 0, brightness: float = 0.0, width: int = 16, keypoints: int = 32, reads_proprio: bool = True,
    image_key: str = IMAGE_KEY, init: str | Path | None = None,
    device: str = "cpu", progress: bool = True,
) -> dict[str, Any]:  # fmt: skip
    """Fit the estimator and write the camera checkpoint folder ``out``; returns the report.
    ``periodic``: (index into the object dimensions, k) for angles that repeat every 2π/k.
    ``init``: a camera checkpoint folder whose estimator starts the fit, rebased onto this
    teacher's normalisation (``rebase_estimator``; its architecture and periodic dimensions
    are kept, ``width``, ``keypoints``, ``reads_proprio`` and ``periodic`` are not read);
    ``steps`` 0 then only rebases it, for a teacher retrained on other data."""
    teacher, out = Path(teacher), Path(out)
    world_config, state = _teacher_state(teacher)
    if state.sizes is None:  # a backbone saved before the widths were recorded: read them off the data
        obs = EpisodeReader(data[0]).episode(0).obs
        state = StateBackbone(state.keys, state.mean, state.std, [int(np.prod(obs[k].shape[1:])) for k in state.keys])
    dims = object_dims_of(state, object_keys)
    for i, _ in periodic:
        if not 0 <= i < len(dims):
            raise UsageError(f"periodic index {i} is outside the {len(dims)} object dimensions")
    start_from = _init_estimator(Path(init), state) if init is not None else None
    if start_from is not None:
        periodic = start_from.config.periodic
    if steps < 0 or (steps == 0 and start_from is None):
        raise UsageError(f"steps must be ≥ 1 (0 only with --init, which then just rebases), got {steps}")
    frames, tokens, episode, first, goal = camera_samples(data, state, image_key)
    held = episode % 10 == 9 if episode.max() >= 9 else episode == episode.max()  # every tenth, at least one
    train_idx, test_idx = np.flatnonzero(~held), np.flatnonzero(held)
    proprio = np.setdiff1d(np.arange(tokens.shape[1]), dims)
    config = CameraConfig(image_size=int(frames.shape[1]), width=width, keypoints=keypoints, proprio_dims=len(proprio),
                          object_dims=dims, periodic=tuple((int(i), int(k)) for i, k in periodic),
                          reads_proprio=reads_proprio)  # fmt: skip
    angles = np.array([dims[i] for i, _ in periodic], dtype=int)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if start_from is not None:
        wanted = (config.image_size, config.object_dims, config.proprio_dims)
        have = (start_from.config.image_size, start_from.config.object_dims, start_from.config.proprio_dims)
        if wanted != have:
            raise UsageError(f"the estimator at {init} reads {have[0]}-pixel frames for token dimensions {have[1]} "
                             f"({have[2]} proprioceptive); this teacher and data need {wanted}")  # fmt: skip
        net, config = start_from, start_from.config
        width, keypoints, reads_proprio = config.width, config.keypoints, config.reads_proprio
    else:
        net = ObjectEstimator(config, state.mean[angles], state.std[angles])
    dev = resolve_device(device)
    net.to(dev).train()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1), pct_start=0.05)
    frames_t, tokens_t = torch.from_numpy(frames), torch.from_numpy(tokens)
    (out / "camera_train").mkdir(parents=True, exist_ok=True)
    log_file = (out / "camera_train" / "log.csv").open("w", newline="")
    log = csv.writer(log_file)
    log.writerow(["step", "loss", "seconds"])
    start = time.perf_counter()
    bar = tqdm(range(1, steps + 1), desc="train camera", unit="step", disable=not progress)
    try:
        for step in bar:
            idx = torch.from_numpy(rng.choice(train_idx, size=batch))
            x = _augment(frames_t[idx], rng, shift, brightness).to(dev)
            t = tokens_t[idx].to(dev)
            raw = net.raw(x, t[:, proprio])
            loss = torch.nn.functional.mse_loss(raw, net.raw_targets(t[:, dims]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step % 100 == 0 or step == steps:
                bar.set_postfix(loss=f"{loss.item():.4f}")
                log.writerow([step, f"{loss.item():.6f}", f"{time.perf_counter() - start:.1f}"])
                log_file.flush()
    finally:
        bar.close()
        log_file.close()
    net.eval().cpu()
    cam = camera_tokens(net, frames, tokens, test_idx)
    report = held_out_errors(list(dims), state, cam, tokens, first, test_idx, periodic)
    report["situations"] = situation_errors(state, dims, periodic, cam, tokens, first, goal, test_idx)
    report["prediction_16_frames"] = prediction_errors(teacher / "world", cam, tokens, episode, test_idx)
    report.update(steps=steps, batch=batch, lr=lr, seed=seed, shift=shift, brightness=brightness, width=width,
                  keypoints=keypoints, reads_proprio=reads_proprio, frames_train=len(train_idx),
                  frames_held_out=len(test_idx),
                  train_seconds=round(time.perf_counter() - start, 1), data=[str(d) for d in data],
                  teacher=str(teacher), init=str(init) if init is not None else None)  # fmt: skip
    _write_checkpoint(teacher, out, world_config, state, net, image_key, report)
    return report


def _init_estimator(init: Path, state: StateBackbone) -> ObjectEstimator:
    """The estimator of the camera checkpoint ``init``, rebased onto ``state``'s normalisation."""
    config_file = init / "world" / "config.json"
    recorded = json.loads(config_file.read_text())["backbone"] if config_file.exists() else {}
    if recorded.get("kind") != "camera_state":
        raise UsageError(f"--init must be a camera checkpoint folder (odeplan train-camera's --out); {init} is not")
    old = load_camera_backbone(recorded, init / "world")
    return rebase_estimator(old.estimator, old.state, state)


def camera_tokens(net: ObjectEstimator, frames: np.ndarray, tokens: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``tokens`` with the object dimensions of rows ``idx`` estimated from their frames."""
    dims = list(net.config.object_dims)
    proprio = np.setdiff1d(np.arange(tokens.shape[1]), dims)
    cam = tokens.copy()
    with torch.inference_mode():
        for chunk in np.array_split(idx, max(1, len(idx) // 256)):
            est = net(torch.from_numpy(frames[chunk]), torch.from_numpy(tokens[chunk][:, proprio]))
            cam[chunk[:, None], dims] = est.numpy()
    return cam


def held_out_errors(
    dims: list[int], state: StateBackbone, cam: np.ndarray, tokens: np.ndarray, first: np.ndarray, idx: np.ndarray,
    periodic: Sequence[tuple[int, int]],
) -> dict[str, Any]:  # fmt: skip
    """RMS error per object dimension ``dims`` of the camera's tokens ``cam`` in its own units
    (angles modulo their symmetry), against holding the episode's first frame (what a model
    that never looks again would use)."""
    phys = lambda t: t * state.std[dims] + state.mean[dims]  # noqa: E731
    truth, guess, copy = phys(tokens[idx][:, dims]), phys(cam[idx][:, dims]), phys(tokens[first[idx]][:, dims])

    def rms(a: np.ndarray) -> list[float]:
        return [float(v) for v in np.sqrt(np.mean(wrapped_error(a, truth, periodic) ** 2, axis=0))]

    return {"object_dims": dims, "rms_error": rms(guess), "rms_error_copy_first_frame": rms(copy),
            "token_mse": float(np.mean((cam[idx][:, dims] - tokens[idx][:, dims]) ** 2))}  # fmt: skip


def prediction_errors(
    world_dir: Path, cam: np.ndarray, tokens: np.ndarray, episode: np.ndarray, idx: np.ndarray, ahead: int = 16,
    every: int = 8,
) -> dict[str, float]:  # fmt: skip
    """The teacher's world model predicting ``ahead`` frames from held-out starts (every
    ``every`` frames) toward the episode's goal, from the camera's tokens ``cam`` and from the true
    state's: normalised state MSE of the decoded prediction against the true state then, and
    of holding the start (copying)."""
    from odeplan.solvers import integrate
    from odeplan.world import ODEWorld

    world = ODEWorld.load(world_dir)
    model = world.model
    starts, goals = [], []
    for e in np.unique(episode[idx]):
        rows = idx[episode[idx] == e]
        steps, goal = rows[:-1], rows[-1]
        for k in range(0, len(steps) - ahead, every):
            starts.append(steps[k])
            goals.append(goal)
    if not starts:
        return {}
    s, g = np.array(starts), np.array(goals)
    dtau = ahead * world.frame_tau
    truth = torch.from_numpy(tokens[s + ahead])

    def predict(src: np.ndarray) -> torch.Tensor:
        s0, goal = torch.from_numpy(src[s])[:, None], torch.from_numpy(src[g])[:, None]
        with torch.inference_mode():
            z_0, c = model.encode_start(s0, goal)
            z = integrate(model.field(z_0, c), z_0.flatten(1), torch.tensor([0.0, dtau]), "rk4", 0.05)[-1]
            return model.decode(z.view(z_0.shape), s0)[:, 0]

    mse = lambda a: float(torch.mean((a - truth) ** 2))  # noqa: E731
    return {"camera": mse(predict(cam)), "state": mse(predict(tokens)),
            "copy_camera": mse(torch.from_numpy(cam[s])), "copy_state": mse(torch.from_numpy(tokens[s])),
            "starts": len(s)}  # fmt: skip


CONSTANT_STD = 1e-3  # the floor of a head's input std: an input at it never varied in the demonstrations


def unamplify_constant_inputs(head_dir: Path) -> list[int]:
    """Give a head's inputs that never varied in its demonstrations (std at the 1e-3 floor)
    unit std; returns their indices.

    Such an input is, in every training sample, its mean: the goal's block height, or a
    goal's fingers. Standardised by 1e-3, a 0.2 mm error in an estimated goal height is 20
    standard deviations, and the shipped Push heads then fail 17 of 20 choice seeds. With
    unit std (the state tokens are already normalised) the head computes the same targets
    where such an input equals its mean (nearly the same where it varied below the floor, as
    the goal's hand height does within the goal IK's tolerance), and barely moves off it.
    ``train-idm`` now gives such inputs unit std itself; this mends heads trained before."""
    from safetensors.torch import load_file, save_file

    config_file, weights_file = head_dir / "config.json", head_dir / "model.safetensors"
    config = json.loads(config_file.read_text())
    weights = load_file(str(weights_file))
    std = weights["in_std"]
    constant = std <= CONSTANT_STD * (1 + 1e-4)
    if not bool(constant.any()):
        return []
    std[constant] = 1.0
    config["stats"]["in_std"] = std.tolist()
    config["constant_inputs_unit_std"] = torch.nonzero(constant).flatten().tolist()
    save_file(weights, str(weights_file.with_name("model.safetensors.tmp")))
    weights_file.with_name("model.safetensors.tmp").replace(weights_file)
    config_file.with_name("config.json.tmp").write_text(json.dumps(config, indent=2) + "\n")
    config_file.with_name("config.json.tmp").replace(config_file)
    return list(config["constant_inputs_unit_std"])


def _write_checkpoint(
    teacher: Path, out: Path, world_config: dict[str, Any], state: StateBackbone, net: ObjectEstimator,
    image_key: str, report: dict[str, Any],
) -> None:  # fmt: skip
    """``out``: the teacher's folder with the camera backbone in its world model's config."""
    for head in sorted(p for p in teacher.iterdir() if p.is_dir() and p.name != "world"):
        shutil.rmtree(out / head.name, ignore_errors=True)
        shutil.copytree(head, out / head.name)
        report.setdefault("constant_head_inputs", {})[head.name] = unamplify_constant_inputs(out / head.name)
    world = out / "world"
    world.mkdir(parents=True, exist_ok=True)
    shutil.copy2(teacher / "world" / "model.safetensors", world / "model.safetensors")
    digest = save_estimator(world / ESTIMATOR_DIR, net, {"report": report})
    backbone = CameraStateBackbone(state, net, image_key, digest)
    config = {**world_config, "backbone": backbone.state_dict()}
    tmp = world / "config.json.tmp"
    tmp.write_text(json.dumps(config, indent=2) + "\n")
    tmp.replace(world / "config.json")
    (out / "camera_report.json").write_text(json.dumps(report, indent=2) + "\n")
