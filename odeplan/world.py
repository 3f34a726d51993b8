"""ODEWorld: a trained PT-Flow model with its observation backbone, for prediction.

``predict`` encodes z_0 = f_dyn(s_0; s_0) and the goal c = f_dyn(s_goal; s_0),
integrates dz/dτ = v_θ(z, τ; z_0, c) with an ODE solver to every τ of a grid
(decreasing grids integrate backward), and decodes ŝ_τ = g_dyn(z_τ; s_0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from odeplan import checkpoint
from odeplan.backbones.state import StateBackbone
from odeplan.exceptions import UsageError
from odeplan.ptflow import ModelConfig, PTFlow
from odeplan.solvers import integrate


@dataclass
class ODEWorld:
    model: PTFlow
    backbone: StateBackbone
    horizon_s: float = 2.5
    method: str = "rk4"
    step: float = 0.05

    @staticmethod
    def load(directory: str | Path, method: str = "rk4", step: float = 0.05) -> ODEWorld:
        config, weights, _ = checkpoint.load(directory)
        m = dict(config["model"])
        m["tokens"] = tuple(m["tokens"])
        model = PTFlow(ModelConfig(**m))
        model.load_state_dict(weights)
        model.eval()
        if config["backbone"].get("kind") != "state":
            raise UsageError(f"backbone kind {config['backbone'].get('kind')!r} is not supported by this loader")
        backbone = StateBackbone.from_state_dict(config["backbone"])
        return ODEWorld(model, backbone, float(config["train"]["horizon_s"]), method, step)

    def latents(self, s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """z at every τ: (T, B, K, D)."""
        self.model.check_tokens(s_0, "s_0")
        self.model.check_tokens(goal, "goal")
        with torch.inference_mode():
            z_0 = self.model.encode(s_0, s_0)
            c = self.model.encode(goal, s_0)
            z = integrate(self.model.field(z_0, c), z_0.flatten(1), taus, self.method, self.step)
        return z.view(z.shape[0], *z_0.shape)

    def predict(self, s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        """Predicted feature tokens at every τ of ``taus`` (taus[0] is s_0's time): (T, B, N, C)."""
        z = self.latents(s_0, goal, taus)
        with torch.inference_mode():
            return torch.stack([self.model.decode(zt, s_0) for zt in z])
