"""Training ODEWorld with PT-Flow (``odeplan train``).

AdamW; the dynamics encoder/decoder follow a linear warm-up then cosine decay; the
velocity field has its own schedule (the same warm-up, constant, then cosine decay
from ``velocity_decay_start`` of training); gradients are clipped. A checkpoint is
written every ``checkpoint_every`` steps and at the end, and training resumes from
one exactly (weights, optimiser moments, schedules and random state). Every loss
term goes to ``log.csv``.

Multi-process training goes through PyTorch's own engine: started by ``torchrun``,
each process draws its own samples and DDP averages the gradients (gloo on CPUs,
nccl on GPUs); only rank 0 writes.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from odeplan import checkpoint
from odeplan.backbones.state import STD_FLOOR, StateBackbone, recorded_goals, state_episodes
from odeplan.data import IMAGE_KEY
from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.ptflow import LossConfig, ModelConfig, PTFlow, Sample, TargetSampler
from odeplan.ptflow.loss import encoder_gradient_shares, objective_loss


@dataclass(frozen=True)
class TrainConfig:
    """steps; batch_episodes × windows samples per step; lr, weight_decay of AdamW;
    warmup steps; velocity_decay_start (share of training); clip (gradient norm);
    horizon_s [s], tau_max and inside_share of the targets; goal: each sample's condition, the
    episode's last frame ('last') or the goal it was recorded with ('recorded', TargetSampler);
    seed; log and checkpoint periods; device."""

    steps: int = 20000
    batch_episodes: int = 16
    windows: int = 4
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup: int = 2000
    velocity_decay_start: float = 0.8
    clip: float = 1.0
    horizon_s: float = 2.5
    tau_max: float = 1.5  # covers 64 frames at 20 Hz (τ = 1.28): the horizon that is evaluated
    inside_share: float = 0.0  # of samples whose anchor leaves room for the offset (TargetSampler)
    goal: str = "last"
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 1000
    device: str = "cpu"  # 'cpu', 'cuda' or 'auto' (odeplan.device); several processes: each its own GPU

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_episodes < 1 or self.windows < 1:
            raise UsageError("steps, batch_episodes and windows must be ≥ 1")
        if not 0 <= self.warmup < self.steps:
            raise UsageError(f"warmup must be in [0, steps={self.steps}), got {self.warmup}")
        if not 0 < self.velocity_decay_start <= 1:
            raise UsageError(f"velocity_decay_start must be in (0, 1], got {self.velocity_decay_start}")
        if self.lr <= 0 or self.clip <= 0:
            raise UsageError("lr and clip must be positive")
        if self.goal not in ("last", "recorded"):
            raise UsageError(f"goal must be 'last' or 'recorded', got {self.goal!r}")
        resolve_device(self.device)  # a GPU that is not there: said before any data loads


@dataclass(frozen=True)
class SizePreset:
    """A model and training budget by name (``--size``): latent_dim, depth and velocity_hidden
    of the networks; steps, batch_episodes and warmup of training (warm-up capped at a tenth
    of the steps)."""

    latent_dim: int
    depth: int
    velocity_hidden: int
    steps: int
    batch_episodes: int
    warmup: int

    def train_config(self, steps: int | None = None, **kw: Any) -> TrainConfig:
        """The training config of this preset (``steps`` overrides its own)."""
        steps = steps or self.steps
        return TrainConfig(steps=steps, batch_episodes=self.batch_episodes, warmup=min(self.warmup, steps // 10), **kw)

    def model_config(self, tokens: tuple[int, int], frame_tau: float | None = None, **kw: Any) -> ModelConfig:
        """The networks of this preset; with the frames' length in τ, v_θ's τ embedding stops
        at half their Nyquist limit (π / frame_tau)."""
        if frame_tau is not None:
            kw.setdefault("time_frequency_max", 0.5 * math.pi / frame_tau)
        return ModelConfig(tokens=tokens, latent_dim=self.latent_dim, depth=self.depth,
                           velocity_hidden=self.velocity_hidden, **kw)  # fmt: skip


SIZES = {
    "ci": SizePreset(latent_dim=32, depth=1, velocity_hidden=128, steps=600, batch_episodes=16, warmup=60),
    "default": SizePreset(latent_dim=64, depth=2, velocity_hidden=256, steps=6000, batch_episodes=16, warmup=500),
}


def size_preset(size: str) -> SizePreset:
    if size not in SIZES:
        raise UsageError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    return SIZES[size]


def sampler_for(
    config: TrainConfig, episodes: list[np.ndarray], timestamps: list[np.ndarray], noise: np.ndarray | None = None,
    goals: list[np.ndarray] | None = None,
) -> TargetSampler:  # fmt: skip
    """The target sampler that ``config`` describes (horizon, τ range, windows per episode),
    with ``noise`` (token units) on the observation each sample starts from and ``goals`` (one
    per episode) as the conditions when ``config.goal`` is 'recorded'."""
    c = config
    if (c.goal == "recorded") != (goals is not None):
        raise UsageError(f"goal {c.goal!r} with {'no' if goals is None else len(goals)} recorded goals")
    return TargetSampler(episodes, timestamps, c.horizon_s, tau_max=c.tau_max, windows=c.windows, input_noise=noise,
                         inside_share=c.inside_share, goals=goals)  # fmt: skip


def schedules(config: TrainConfig) -> tuple[Any, Any]:
    """Learning-rate multipliers by step: (encoder/decoder, velocity field)."""

    def warm(step: int) -> float:
        return (step + 1) / config.warmup if step < config.warmup else 1.0

    def cosine(step: int, start: int) -> float:
        span = max(1, config.steps - start)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, max(0, step - start) / span)))

    decay_at = max(config.warmup, int(config.velocity_decay_start * config.steps))

    def world(step: int) -> float:
        return warm(step) * cosine(step, config.warmup) if step >= config.warmup else warm(step)

    def velocity(step: int) -> float:
        return warm(step) * (cosine(step, decay_at) if step >= decay_at else 1.0)

    return world, velocity


class LossModule(nn.Module):
    """The loss as a module's forward, so that DDP sees every parameter's gradient."""

    def __init__(self, model: PTFlow, config: LossConfig) -> None:
        super().__init__()
        self.model, self.config = model, config

    def forward(self, batch: Sample) -> tuple[torch.Tensor, dict[str, float]]:
        return objective_loss(self.model, batch, self.config)


@dataclass
class Trainer:
    """Holds the model, optimiser and sampler; ``run`` trains to ``config.steps``."""

    model_config: ModelConfig
    loss_config: LossConfig
    config: TrainConfig
    backbone: Any  # StateBackbone or PixelBackboneRef: what the checkpoint records
    sampler: TargetSampler
    out: Path
    step: int = 0

    def __post_init__(self) -> None:
        self.rank, self.world_size = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
        torch.manual_seed(self.config.seed)  # the same initial weights on every rank
        self.rng = np.random.default_rng([self.config.seed, self.rank])  # its own samples per rank
        self.device = resolve_device(self.config.device)
        if self.device.type == "cuda" and self.world_size > 1:
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        self.model = PTFlow(self.model_config).to(self.device)
        world = [*self.model.encoder.parameters(), *self.model.decoder.parameters()]
        self.optimizer = torch.optim.AdamW(
            [{"params": world}, {"params": list(self.model.velocity.parameters())}],
            lr=self.config.lr,
            weight_decay=self.config.weight_decay,
        )
        self.lambdas = schedules(self.config)
        self.loss_module: nn.Module = LossModule(self.model, self.loss_config)
        if self.world_size > 1:
            import torch.distributed as dist
            from torch.nn.parallel import DistributedDataParallel

            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.loss_module = DistributedDataParallel(self.loss_module, device_ids=ids)

    # --- checkpoints --------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        return {
            "model": {**dataclasses.asdict(self.model_config), "tokens": list(self.model_config.tokens)},
            "loss": dataclasses.asdict(self.loss_config),
            "train": dataclasses.asdict(self.config),
            "backbone": {
                "kind": "state" if isinstance(self.backbone, StateBackbone) else self.backbone.kind,
                **self.backbone.state_dict(),
            },
            "frame_s": self.sampler.frame_tau[0] * self.sampler.horizon_s,
            "step": self.step,
        }

    def rank_states(self) -> list[dict[str, Any]]:
        """Every process's random state (its sample generator and torch's), gathered on all
        ranks: a collective under torchrun, so every rank calls it at the same step."""
        own = {"numpy": _rng_state(self.rng), "torch": torch.get_rng_state().tolist()}
        if self.world_size == 1:
            return [own]
        import torch.distributed as dist

        states: list[Any] = [None] * self.world_size
        dist.all_gather_object(states, own)
        return states

    def save(self, directory: Path | None = None, ranks: list[dict[str, Any]] | None = None) -> Path:
        """Weights, optimiser and schedules, and the random state of each process (``ranks``,
        from ``rank_states``; this process's own when None)."""
        tensors, groups = checkpoint.flatten_optimizer(self.optimizer)
        tensors["rng.torch"] = torch.get_rng_state()
        ranks = ranks or [{"numpy": _rng_state(self.rng), "torch": torch.get_rng_state().tolist()}]
        config = {**self.config_dict(), "optimizer_groups": groups, "numpy_rng": _rng_state(self.rng),
                  "rank_rng": ranks}  # fmt: skip
        return checkpoint.save(directory or self.out / "checkpoint", config, self.model.state_dict(), tensors)

    def resume(self, directory: Path) -> None:
        """Continue exactly where the checkpoint was written: each process takes back its own
        random state, so a resumed multi-process run draws the samples it would have drawn."""
        config, weights, state = checkpoint.load(directory, train_state=True)
        self.model.load_state_dict(weights)
        checkpoint.restore_optimizer(self.optimizer, state, config["optimizer_groups"])
        ranks = config.get("rank_rng") or [{"numpy": config["numpy_rng"], "torch": state["rng.torch"].tolist()}]
        if len(ranks) != self.world_size and self.world_size > 1:
            raise UsageError(
                f"{directory} was written by {len(ranks)} training process(es); resume it with "
                f"--nproc_per_node {len(ranks)} (this run has {self.world_size}), or start afresh"
            )
        own = ranks[self.rank] if self.rank < len(ranks) else ranks[0]
        torch.set_rng_state(torch.tensor(own["torch"], dtype=torch.uint8))
        self.rng.bit_generator.state = own["numpy"]
        self.step = int(config["step"])

    # --- training -----------------------------------------------------------------
    def set_lr(self) -> tuple[float, float]:
        lrs = tuple(self.config.lr * f(self.step) for f in self.lambdas)
        for group, lr in zip(self.optimizer.param_groups, lrs, strict=True):
            group["lr"] = lr
        return lrs[0], lrs[1]

    def train_step(self) -> dict[str, float]:
        lr_world, lr_velocity = self.set_lr()
        ahead, drawn = self.loss_config.frames_ahead()
        before = self.loss_config.rec_both_sides
        batch = self.sampler.sample(self.rng, self.config.batch_episodes, ahead, drawn, before).to(self.device)
        loss, terms = self.loss_module(batch)
        if (self.step + 1) % self.config.log_every == 0 and self.world_size == 1:  # how the terms share f_dyn
            terms.update(encoder_gradient_shares(self.model, batch, self.loss_config))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(nn.utils.clip_grad_norm_(self.model.parameters(), self.config.clip))
        self.optimizer.step()
        self.step += 1
        return {**terms, "grad_norm": grad_norm, "lr_world": lr_world, "lr_velocity": lr_velocity}

    def run(self, progress: bool = True) -> dict[str, float]:
        writer = self.rank == 0
        log_path = self.out / "log.csv"
        fields = ["step", "loss", "rec", "velocity", *(["rollout"] if self.loss_config.rollout_weight > 0 else []),
                  *(["rec_before"] if self.loss_config.rec_both_sides else []), "zdot_over_zvar", "grad_norm",
                  "grad_rec_encoder", "grad_velocity_encoder", "lr_world", "lr_velocity", "seconds"]  # fmt: skip
        if writer:
            self.out.mkdir(parents=True, exist_ok=True)
            checkpoint.truncate_log(log_path, self.step)  # rows logged after the checkpoint by a killed run
            new = not log_path.exists()
            if not new:  # a log from an older version keeps its own columns
                with log_path.open(newline="") as f:
                    fields = next(csv.reader(f), fields)
            log_file = log_path.open("a", newline="")
            log = csv.DictWriter(log_file, fieldnames=fields, extrasaction="ignore")
            if new:
                log.writeheader()
        start = time.perf_counter()
        terms: dict[str, float] = {}
        bar = tqdm(total=self.config.steps, initial=self.step, desc="train", disable=not (progress and writer))
        try:
            while self.step < self.config.steps:
                terms = self.train_step()
                bar.update(1)
                if self.step % self.config.log_every == 0 or self.step == self.config.steps:
                    bar.set_postfix(rec=f"{terms['rec']:.4f}", vel=f"{terms['velocity']:.4f}")
                    if writer:
                        row = {k: terms[k] for k in fields if k in terms}
                        log.writerow({**row, "step": self.step, "seconds": time.perf_counter() - start})
                        log_file.flush()
                if self.step % self.config.checkpoint_every == 0 or self.step == self.config.steps:
                    ranks = self.rank_states()  # every rank, at the same step
                    if writer:
                        self.save(ranks=ranks)
        finally:
            bar.close()
            if writer:
                if self.step > 0 and self.step < self.config.steps:  # interrupted: keep what was done
                    self.save()
                log_file.close()
        return terms


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    return json.loads(json.dumps(rng.bit_generator.state, default=int))


def held_out_count(n: int) -> int:
    """The last tenth of a file's n episodes (at least one), held out by ``odeplan train``."""
    return max(1, n // 10)


def train_world_model(
    data: str | Path, out: str | Path, size: str = "default", steps: int | None = None, lr: float = 1e-4,
    seed: int = 0, obs: str = "state", backbone_dir: str | Path | None = None, jvp: str = "autograd",
    stop_gradient: bool = True, resume: bool = False, progress: bool = True, normalise_velocity: bool = False,
    state_keys: tuple[str, ...] | None = None, image_key: str = IMAGE_KEY, std_floor: float | None = None,
    obs_noise: tuple[tuple[str, float], ...] = (), velocity_units: str = "frame", device: str = "cpu",
    rollout_weight: float = 0.0, rec_both_sides: bool = False, goal: str = "last", goal_keys: tuple[str, ...] = (),
) -> dict[str, float] | None:  # fmt: skip
    """``odeplan train``: PT-Flow on the demonstrations in ``data`` (the last tenth held out),
    checkpoint and log in ``out``; returns the held-out scores (None on ranks other than 0).
    ``state_keys``: the keys a state model reads (any file's own: robomimic, LIBERO);
    ``image_key``: the camera frames a pixel model reads; ``std_floor`` [m or rad]: the
    floor of a state model's normalisation (``STD_FLOOR`` unless given); ``obs_noise``
    ((key, std) pairs in each key's units): noise on the state each training sample starts
    from (state models); ``goal``: 'last' or 'recorded' (``TrainConfig``, state models); ``goal_keys``:
    the observation keys a goal condition keeps (``ModelConfig.goal_dims``; all when empty, state models);
    ``velocity_units``: 'frame' or 'tau', the units of L_v, ``rollout_weight`` λ_roll and
    ``rec_both_sides`` (``LossConfig``); ``device``: where the networks train ('cpu', 'cuda', 'auto'); the
    held-out scores are computed on the CPU. A state model's normalisation is fitted on the
    training episodes only."""
    from odeplan.evaluate import prediction_errors, reconstruction_error
    from odeplan.world import ODEWorld

    preset = size_preset(size)
    frames: list[np.ndarray] | None = None
    noise: np.ndarray | None = None
    backbone: Any
    if obs == "pixels":
        from odeplan.backbones.images import image_training_set

        if obs_noise or goal != "last" or goal_keys:
            raise UsageError("obs_noise, recorded goals and goal keys are for state models; a pixel model got them")
        if not backbone_dir:
            raise UsageError("--obs pixels needs --backbone DIR (from odeplan train-backbone, or a saved DINOv2 model)")
        backbone, episodes, stamps, frames = image_training_set(data, backbone_dir, progress, image_key)
    elif obs == "state":
        fit = lambda n: max(1, n - held_out_count(n))  # noqa: E731 (the training episodes of n)
        floor = STD_FLOOR if std_floor is None else std_floor  # an explicit 0 meets the backbone's check
        backbone, episodes, stamps, noise = state_episodes(data, state_keys, floor, dict(obs_noise), fit_first=fit)
    else:
        raise UsageError(f"obs must be 'state' or 'pixels', got {obs!r}")
    held_out = held_out_count(len(episodes))
    train_eps, test_eps = episodes[:-held_out], episodes[-held_out:]
    train_ts, test_ts = stamps[:-held_out], stamps[-held_out:]
    config = preset.train_config(steps, seed=seed, lr=lr, device=device, goal=goal)
    goals = recorded_goals(data, backbone)[:-held_out] if goal == "recorded" else None
    sampler = sampler_for(config, train_eps, train_ts, noise, goals)
    loss = LossConfig(jvp=jvp, stop_gradient=stop_gradient, normalise_velocity=normalise_velocity,
                      velocity_units=velocity_units, rollout_weight=rollout_weight,
                      rec_both_sides=rec_both_sides)  # fmt: skip
    dims = backbone.channels(goal_keys) if goal_keys else None
    model = preset.model_config(backbone.tokens, sampler.frame_tau[0], goal_dims=dims)
    trainer = Trainer(model, loss, config, backbone, sampler, Path(out))
    if resume:
        trainer.resume(Path(out) / "checkpoint")
    trainer.run(progress=progress)
    if trainer.rank != 0:
        return None
    world = ODEWorld.load(Path(out) / "checkpoint")
    result = prediction_errors(world, test_eps, test_ts)
    result["dyn_recon_mse"] = reconstruction_error(world, test_eps)
    if frames is not None:
        from odeplan.evaluate import pixel_scores

        result.update(pixel_scores(world, frames[-held_out:], test_eps, test_ts))
    result["held_out_episodes"] = float(len(test_eps))
    return result
