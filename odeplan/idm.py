"""The inverse-dynamics head: from a latent plan to proprioceptive targets.

It maps the current latent z_t, the plan and the measured proprioception to the
targets (7 joint positions [rad] and the gripper opening [m]) at the τ grid
``taus = [0, Δ, 2Δ, …, nΔ]`` ahead of the observation, which the planner serves
interpolated in time. The way the plan enters is the mode (the paper's three, and
the behaviour-cloning baseline that does without the world model):

- ``sequential``: the subgoal latents ẑ at τ_i = Δ·i, i = 1…n (n = 5, Δ = 0.05);
- ``single``: one subgoal latent at τ = 0.25;
- ``velocity``: v_θ(z_t, 0; z_t, c), the field at the current state;
- ``bc``: no world model: the observation's and the goal's feature tokens.

By default the plan-reading modes also see the observation's and the goal's feature tokens,
the behaviour-cloning head's whole input, so that a planner and its baseline differ by the
plan alone. The network is an MLP on the concatenated inputs; its labels are the recorded
targets at the grid's times (held after the episode's end), joint targets taken relative to
the current joint positions, all standardised on the training set. It is trained with the
world model frozen, on the plans the world model itself makes from every frame of the
demonstrations, so it learns to read the plans it will be given in closed loop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from odeplan import checkpoint
from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.ptflow import inference
from odeplan.world import ODEWorld

MODES = ("sequential", "single", "velocity", "bc")
IDM_FORMAT = "odeplan.idm"
PROPRIO_KEYS = ("joint_states", "gripper_states")
TARGET_DIM = 8  # the default layout: 7 joint positions [rad] and the gripper opening [m]


@dataclass(frozen=True)
class ActionLayout:
    """What the recorded targets are: ``dim`` values, the first ``relative_dims`` of which are
    learnt relative to the observation ``relative_to`` (its first ``relative_dims`` values).

    The default is the Panda tasks' joint targets relative to the joint positions; an
    environment that takes other targets (an end-effector position, say) records its own
    layout in the demonstration file's ``env_args['action_layout']``."""

    dim: int = TARGET_DIM
    relative_to: str = "joint_states"
    relative_dims: int = 7

    def __post_init__(self) -> None:
        if self.dim < 1 or not 0 <= self.relative_dims <= self.dim:
            raise UsageError(f"action layout needs dim ≥ 1 and 0 ≤ relative_dims ≤ dim, got {self}")

    @staticmethod
    def of_file(env_args: Mapping[str, object], dim: int | None = None, anchor: str = "joint_states") -> ActionLayout:
        """The layout a demonstration file records. One that records none: the Panda default for
        the project's own files (``type`` 'odeplan'); otherwise (a robomimic or LIBERO file,
        whose actions are commands of ``dim`` values) every value absolute, none relative
        (``anchor``: a key its observations have)."""
        raw = env_args.get("action_layout")
        if raw is None and env_args.get("type") not in (None, "odeplan") and dim is not None:
            return ActionLayout(dim=dim, relative_to=anchor, relative_dims=0)
        if raw is None:
            return ActionLayout()
        if not isinstance(raw, Mapping):
            raise UsageError(f"env_args['action_layout'] must be a mapping, got {raw!r}")
        return ActionLayout(**raw)

    def reference(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The values the relative targets are measured from: (..., relative_dims)."""
        if self.relative_to not in observation:
            raise UsageError(f"observation lacks {self.relative_to!r}, which this head's targets are relative to")
        return np.asarray(observation[self.relative_to], dtype=np.float32)[..., : self.relative_dims]


@dataclass(frozen=True)
class IDMConfig:
    """mode (see the module docstring); subgoals n and their spacing Δ in τ; single_tau
    for the single-subgoal mode; the MLP's hidden width and depth; observation: the
    plan-reading modes also see the observation's feature tokens s_t (as the behaviour-
    cloning head does), so a planner and its baseline differ only in plan against goal;
    goal: they see the goal's tokens too (then the plan is all a planner has over BC);
    method and step [τ]: the ODE solver the plans are made with, in training and in
    closed loop alike (2 RK4 steps over the 0.25 horizon by default); members: MLPs trained
    side by side on the same data from different initialisations and minibatches, whose
    targets are averaged (an ensemble: one head's seed-to-seed spread in closed loop is
    several points of success under the disturbances)."""

    mode: str = "sequential"
    subgoals: int = 5
    spacing: float = 0.05
    single_tau: float = 0.25
    hidden: int = 256
    depth: int = 3
    observation: bool = True
    goal: bool = True
    method: str = "rk4"
    step: float = 0.125
    proprio_keys: tuple[str, ...] = PROPRIO_KEYS
    members: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "proprio_keys", tuple(self.proprio_keys))  # JSON gives a list
        if not self.proprio_keys:
            raise UsageError("proprio_keys must name at least one observation key")
        if self.mode not in MODES:
            raise UsageError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.subgoals < 1 or self.spacing <= 0 or self.single_tau <= 0:
            raise UsageError("subgoals must be ≥ 1 and spacing, single_tau positive")
        if self.hidden < 1 or self.depth < 1:
            raise UsageError("hidden and depth must be ≥ 1")
        if not 1 <= self.members <= 32:
            raise UsageError(f"members must be in 1…32, got {self.members}")

    @property
    def taus(self) -> np.ndarray:
        """τ of the targets ahead of the observation: (n + 1,)."""
        return self.spacing * np.arange(self.subgoals + 1)


@dataclass(frozen=True)
class IDMTrainConfig:
    steps: int = 4000
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    proprio_noise: float = 0.02  # [std of the standardised proprioception] against closed-loop drift
    seed: int = 0
    # Observation noise in the data: ``obs_noise_copies`` extra copies of every frame, each
    # observation key of ``obs_noise`` perturbed by Gaussian noise of that std (its own units,
    # e.g. rad for joint_states, m for object positions), the labels kept as the clean targets
    # (relative ones measured from the noisy joint positions the head will see).
    obs_noise: tuple[tuple[str, float], ...] = ()
    obs_noise_copies: int = 0
    # The share of training samples whose world-model features (the plan) are replaced by their
    # mean, so the head cannot lean on the plan alone where the plan is off (states the world
    # model never saw); 0 for the behaviour-cloning head, which has no plan.
    plan_dropout: float = 0.0
    device: str = "cpu"  # where the head trains and the frozen world model makes its features

    def __post_init__(self) -> None:
        resolve_device(self.device)
        if self.steps < 10 or self.batch < 1 or self.lr <= 0 or self.proprio_noise < 0:
            raise UsageError(
                f"steps must be ≥ 10 and batch ≥ 1, lr positive, proprio_noise ≥ 0; got steps {self.steps}, "
                f"batch {self.batch}, lr {self.lr}, proprio_noise {self.proprio_noise}"
            )
        if not 0.0 <= self.plan_dropout < 1.0:
            raise UsageError(f"plan_dropout must be in [0, 1), got {self.plan_dropout}")
        object.__setattr__(self, "obs_noise", tuple((str(k), float(v)) for k, v in self.obs_noise))
        if self.obs_noise_copies < 0 or any(not (np.isfinite(v) and v >= 0) for _, v in self.obs_noise):
            raise UsageError(f"obs_noise stds must be finite and >= 0 and obs_noise_copies >= 0, got "
                             f"{self.obs_noise} and {self.obs_noise_copies}")  # fmt: skip
        if self.obs_noise_copies and not self.obs_noise:
            raise UsageError("obs_noise_copies needs obs_noise: which keys, how much (e.g. object_state=0.003)")


class InverseDynamics(nn.Module):
    """inputs (B, F) → standardised targets (B, n + 1, 8); ``targets`` undoes the scaling.
    ``net`` is the MLP (the first member of an ensemble, ``extra`` the others); with several
    members the output is their mean."""

    in_mean: torch.Tensor
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor
    proprio_mean: torch.Tensor
    proprio_std: torch.Tensor

    def __init__(
        self,
        config: IDMConfig,
        in_dim: int,
        stats: Mapping[str, np.ndarray | list[float]],
        layout: ActionLayout | None = None,
    ) -> None:
        super().__init__()
        self.config, self.in_dim = config, int(in_dim)
        self.layout = layout or ActionLayout()
        self.net = self._mlp()
        self.extra = nn.ModuleList(self._mlp() for _ in range(config.members - 1))
        for name in ("in_mean", "in_std", "out_mean", "out_std", "proprio_mean", "proprio_std"):
            self.register_buffer(name, torch.as_tensor(np.asarray(stats[name]), dtype=torch.float32))

    def _mlp(self) -> nn.Sequential:
        layers: list[nn.Module] = []
        width = self.in_dim
        for _ in range(self.config.depth):
            layers += [nn.Linear(width, self.config.hidden), nn.GELU()]
            width = self.config.hidden
        layers.append(nn.Linear(width, self.layout.dim * (self.config.subgoals + 1)))
        return nn.Sequential(*layers)

    @property
    def members(self) -> list[nn.Module]:
        """The MLPs whose outputs are averaged (one for a plain head)."""
        return [self.net, *self.extra]

    def member(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Member k's standardised targets (B, n + 1, dim) alone, as it is trained."""
        y = self.members[k]((x - self.in_mean) / self.in_std)
        return y.view(x.shape[0], self.config.subgoals + 1, self.layout.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xs = (x - self.in_mean) / self.in_std
        y = self.net(xs)
        if len(self.extra):
            for mlp in self.extra:
                y = y + mlp(xs)
            y = y / self.config.members
        return y.view(x.shape[0], self.config.subgoals + 1, self.layout.dim)

    def targets(self, x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """Targets in physical units (B, n + 1, dim); ``reference`` (B, relative_dims) what the
        relative part is measured from (the current joint positions for the default layout)."""
        if torch.is_inference_mode_enabled():  # the same targets in fewer operations
            return inference.head_targets(self, x, reference)
        k = self.layout.relative_dims
        y = self.forward(x) * self.out_std + self.out_mean
        return torch.cat([y[..., :k] + reference.unsqueeze(1), y[..., k:]], dim=-1)

    def stats(self) -> dict[str, list[float]]:
        names = ("in_mean", "in_std", "out_mean", "out_std", "proprio_mean", "proprio_std")
        return {n: getattr(self, n).tolist() for n in names}


def proprio(obs: Mapping[str, np.ndarray], keys: tuple[str, ...] = PROPRIO_KEYS) -> np.ndarray:
    """The proprioception the head sees, ``keys`` concatenated (by default the joint and finger
    positions, (..., 9))."""
    missing = [k for k in keys if k not in obs]
    if missing:
        raise UsageError(
            f"observation lacks {missing}; the inverse-dynamics head reads {list(keys)} (keys here: {sorted(obs)})"
        )
    return np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in keys], axis=-1)


def context_features(config: IDMConfig, s: torch.Tensor, goal: torch.Tensor) -> list[torch.Tensor]:
    """The observation's and the goal's tokens, flat, as far as a plan-reading head sees them."""
    return [t.flatten(1) for t, used in ((s, config.observation), (goal, config.goal)) if used]


def plan_features(
    world: ODEWorld, config: IDMConfig, s: torch.Tensor, goal: torch.Tensor, shift: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """(world-model features (B, F), the latents used (B, L, K, D)) for anchors ``s`` (B, N, C).

    ``shift`` [τ] moves the whole grid ahead (latency compensation): the "current"
    latent is then the one integrated to τ = shift. The head sees the goal as f_dyn does
    (``PTFlow.masked_goal``: without the channels a goal does not keep)."""
    model = world.model
    goal = model.masked_goal(goal)

    def with_observation(feats: torch.Tensor) -> torch.Tensor:
        return torch.cat([*context_features(config, s, goal), feats], dim=1)

    with torch.inference_mode():
        if config.mode == "bc":
            feats = torch.cat([s.flatten(1), goal.flatten(1)], dim=1)
            return feats, torch.empty(s.shape[0], 0, 1, 1, device=s.device)
        if config.mode == "velocity":
            z_0, c = model.encode_start(s, goal)
            z = world.latents(s, goal, torch.tensor([0.0, shift]))[-1] if shift > 0 else z_0
            v = inference.frozen_field(model.velocity, z_0, c)(z.flatten(1), float(shift))  # one τ, every row
            return with_observation(torch.cat([z.flatten(1), v], dim=1)), z.unsqueeze(1)
        taus = config.taus[1:] if config.mode == "sequential" else np.array([config.single_tau])
        points = [0.0, shift, *(shift + taus)] if shift > 0 else [0.0, *taus]
        z = world.latents(s, goal, torch.tensor(points, dtype=torch.float32))  # (L, B, K, D)
        if shift > 0:
            z = z[1:]
        z = z.transpose(0, 1)
        return with_observation(z.flatten(1)), z


def save_idm(net: InverseDynamics, directory: Path, world_dir: str | Path, train: IDMTrainConfig) -> Path:
    config = {
        "idm": dataclasses.asdict(net.config),
        "in_dim": net.in_dim,
        "layout": dataclasses.asdict(net.layout),
        "stats": net.stats(),
        "train": dataclasses.asdict(train),
        "world_hash": world_hash(world_dir),
    }
    weights = dict(net.state_dict())
    return checkpoint.save(directory, config, weights, kind=IDM_FORMAT)


def load_idm(directory: str | Path, world_dir: str | Path | None = None) -> InverseDynamics:
    """A trained head; with ``world_dir`` it must have been trained on that world model."""
    config, weights, _ = checkpoint.load(directory, kind=IDM_FORMAT)
    idm_config = IDMConfig(**config["idm"])
    if world_dir is not None and idm_config.mode != "bc" and config["world_hash"] != world_hash(world_dir):
        raise checkpoint.CheckpointError(
            f"the inverse-dynamics head at {directory} was trained on another world model than {world_dir}"
        )
    layout = ActionLayout(**config["layout"]) if "layout" in config else ActionLayout()
    net = InverseDynamics(idm_config, config["in_dim"], config["stats"], layout)
    net.load_state_dict(weights)
    net.eval()
    return net


def world_hash(world_dir: str | Path) -> str:
    import hashlib

    return hashlib.sha256((Path(world_dir) / "model.safetensors").read_bytes()).hexdigest()[:16]
