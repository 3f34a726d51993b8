"""ODEWorld: a trained PT-Flow model with its observation backbone, for prediction.

``predict`` encodes z_0 = f_dyn(s_0; s_0) and the goal c = f_dyn(s_goal; s_0),
integrates dz/dτ = v_θ(z, τ; z_0, c) with an ODE solver to every τ of a grid
(decreasing grids integrate backward), and decodes ŝ_τ = g_dyn(z_τ; s_0).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odeplan import checkpoint
from odeplan.backbones.state import StateBackbone
from odeplan.data import IMAGE_KEY
from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.ptflow import ModelConfig, PTFlow
from odeplan.ptflow.loss import STEP_OBJECTIVES, next_latent
from odeplan.solvers import Field, integrate


def _signed(field: Field, sign: float) -> Field:
    """v, or −v for backward prediction."""
    if sign > 0:
        return field
    return lambda z, t: -field(z, t)


@dataclass
class ODEWorld:
    """model, backbone; horizon_s [s] (τ = t / horizon_s); the ODE method and step;
    objective: the discrete ones ('discrete', 'discrete_residual') step frame by frame
    (``frame_tau`` long) instead;
    image_key: the observation key of the camera frames an image backbone reads."""

    model: PTFlow
    backbone: Any  # StateBackbone, ConvBackbone or Dinov2Backbone
    horizon_s: float = 2.5
    method: str = "rk4"
    step: float = 0.05
    objective: str = "first_order"
    frame_tau: float = 0.02
    image_key: str = IMAGE_KEY
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))

    def to(self, device: str | torch.device) -> ODEWorld:
        """The networks (model and an image backbone) moved to ``device`` ('cpu', 'cuda',
        'auto'); ``tokens`` then gives tensors there."""
        self.device = resolve_device(device)
        self.model.to(self.device)
        if hasattr(self.backbone, "to"):
            self.backbone.to(self.device)
        return self

    @staticmethod
    def load(directory: str | Path, method: str = "rk4", step: float = 0.05) -> ODEWorld:
        config, weights, _ = checkpoint.load(directory)
        m = dict(config["model"])
        m["tokens"] = tuple(m["tokens"])
        model = PTFlow(ModelConfig(**m))
        model.load_state_dict(weights)
        model.eval()
        kind = config["backbone"].get("kind")
        backbone: Any
        if kind == "state":
            backbone = StateBackbone.from_state_dict(config["backbone"])
        elif kind in ("conv", "dinov2"):
            from odeplan.backbones.images import load_recorded_backbone

            backbone = load_recorded_backbone(config["backbone"])
        elif kind == "camera_state":
            from odeplan.backbones.camera import load_camera_backbone

            backbone = load_camera_backbone(config["backbone"], directory)
        else:
            raise UsageError(f"unknown backbone kind {kind!r}; expected 'state', 'camera_state', 'conv' or 'dinov2'")
        horizon = float(config["train"]["horizon_s"])
        objective = config["loss"].get("objective", "first_order")
        frame_tau = float(config.get("frame_s", 0.05)) / horizon
        image_key = str(config["backbone"].get("image_key", IMAGE_KEY))
        return ODEWorld(model, backbone, horizon, method, step, objective, frame_tau, image_key)

    @property
    def stepwise(self) -> bool:
        """A discrete next-frame predictor rather than a velocity field."""
        return self.objective in STEP_OBJECTIVES

    def tokens(self, observation: Mapping[str, np.ndarray]) -> torch.Tensor:
        """Feature tokens (B, N, C) of observations with a leading batch (or time) axis, or of
        a single observation (B = 1)."""
        if isinstance(self.backbone, StateBackbone):
            s = self.backbone.encode(observation).to(self.device)
            return s.unsqueeze(0) if s.ndim == 2 else s
        key = self.image_key
        if key not in observation:
            raise UsageError(
                f"this world model reads images: the observation lacks {key!r} (keys: {sorted(observation)})"
            )
        images = torch.from_numpy(np.ascontiguousarray(observation[key])).to(self.device)
        if images.ndim == 3:
            images = images.unsqueeze(0)
        with torch.inference_mode():
            return self.backbone.encode(images)

    def latents(self, s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """z at every τ: (T, B, K, D)."""
        self.model.check_tokens(s_0, "s_0")
        self.model.check_tokens(goal, "goal")
        with torch.inference_mode():
            z_0, c = self.model.encode_start(s_0, goal)
            if self.stepwise:
                return self._discrete(z_0, c, taus)
            dense = self.method in ("euler", "midpoint", "rk4")
            field = self.model.field(z_0, c, reuse=True)
            # z_0 is f_dyn's layer norm of the finite tokens checked above: no need to check it
            z = integrate(field, z_0.flatten(1), taus, self.method, self.step, dense=dense, check_values=False)
        return z.view(z.shape[0], *z_0.shape)

    def _discrete(self, z_0: torch.Tensor, c: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """Autoregressive next-frame steps; reports the step nearest each τ (forward only)."""
        frames = torch.round((taus - taus[0]) / self.frame_tau).long()
        if (frames < 0).any():
            raise UsageError("the discrete predictor cannot predict backward in time")
        z, out, k = z_0, [], 0
        for f in frames.tolist():
            while k < f:
                z = next_latent(self.model, z, z_0, c, self.objective)
                k += 1
            out.append(z)
        return torch.stack(out)

    def receding(
        self, s_0: torch.Tensor, goal: torch.Tensor, steps: int, dtau: float = 0.05, backward: bool = False
    ) -> torch.Tensor:
        """Receding-horizon rollout: every ``dtau`` re-anchor at the newest (decoded) state, as in
        closed-loop planning; ``backward`` integrates −v. Returns the states after each step
        (steps, B, N, C)."""
        if self.stepwise and backward:
            raise UsageError("the discrete predictor cannot predict backward in time")
        sign = -1.0 if backward else 1.0
        s, out = s_0, []
        with torch.inference_mode():
            for _ in range(steps):
                z_0 = self.model.encode(s, s)
                c = self.model.encode_goal(goal, s)
                if self.stepwise:
                    z = self._discrete(z_0, c, torch.tensor([0.0, dtau]))[-1]
                else:
                    field = _signed(self.model.field(z_0, c), sign)
                    z = integrate(field, z_0.flatten(1), [0.0, dtau], self.method, self.step)
                    z = z[-1].view_as(z_0)
                s = self.model.decode(z, s)
                out.append(s)
        return torch.stack(out)

    def predict(self, s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """Predicted feature tokens at every τ of ``taus`` (taus[0] is s_0's time): (T, B, N, C)."""
        z = self.latents(s_0, goal, taus)
        t, b = z.shape[:2]
        with torch.inference_mode():  # every time step decoded in one batch
            anchors = s_0.unsqueeze(0).expand(t, *s_0.shape).reshape(t * b, *s_0.shape[1:])
            return self.model.decode(z.reshape(t * b, *z.shape[2:]), anchors).view(t, b, *s_0.shape[1:])
