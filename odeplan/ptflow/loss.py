"""The PT-Flow objective: λ_rec ‖g_dyn(f_dyn(s_t; s_0); s_0) − s_t‖² + λ_v ‖v_θ(z_t, τ; z_0, c) − sg(ż_t)‖².

ż_t = ∂f_dyn(s_t; s_0)/∂s_t · ṡ_t, a Jacobian-vector product with s_0 held fixed:
by forward-mode autodiff (``torch.func.jvp``) or by a central finite difference
(two more encoder passes); both are selectable, and the benchmark picks by measurement.
The goal condition c is the goal's tokens encoded like a state, f_dyn(s_goal; s_0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812

from odeplan.exceptions import UsageError
from odeplan.ptflow.model import PTFlow
from odeplan.ptflow.targets import Sample

JVP_MODES = ("autograd", "finite_difference")


@dataclass(frozen=True)
class LossConfig:
    """rec_weight λ_rec, velocity_weight λ_v; stop_gradient on the velocity target;
    jvp: 'autograd' or 'finite_difference'; fd_step: the finite-difference step, in the
    units of the normalised features, along ṡ."""

    rec_weight: float = 1.0
    velocity_weight: float = 1.0
    stop_gradient: bool = True
    jvp: str = "autograd"
    fd_step: float = 1e-3

    def __post_init__(self) -> None:
        if self.jvp not in JVP_MODES:
            raise UsageError(f"jvp must be one of {list(JVP_MODES)}, got {self.jvp!r}")
        if self.rec_weight < 0 or self.velocity_weight < 0 or self.fd_step <= 0:
            raise UsageError("loss weights must be ≥ 0 and fd_step > 0")


def latent_velocity(
    model: PTFlow, s_t: torch.Tensor, s_dot: torch.Tensor, s_0: torch.Tensor, config: LossConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(z_t, ż_t), each (B, K, D), the derivative of f_dyn(·; s_0) along ṡ at s_t."""
    if config.jvp == "autograd":
        out = torch.func.jvp(lambda s: model.encode(s, s_0), (s_t,), (s_dot,))
        return out[0], out[1]
    z_t = model.encode(s_t, s_0)
    scale = s_dot.flatten(1).norm(dim=1).clamp_min(1e-8)  # step along the unit direction of ṡ
    h = (config.fd_step / scale).view(-1, 1, 1)
    plus = model.encode(s_t + h * s_dot, s_0)
    minus = model.encode(s_t - h * s_dot, s_0)
    return z_t, (plus - minus) / (2 * h)


def ptflow_loss(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss and its terms: rec, velocity, and the scale ratio E‖ż‖² / Var(z)."""
    for name in ("s_0", "s_t", "s_dot", "goal"):
        model.check_tokens(getattr(batch, name), name)
    z_t, z_dot = latent_velocity(model, batch.s_t, batch.s_dot, batch.s_0, config)
    target = z_dot.detach() if config.stop_gradient else z_dot
    z_0 = model.encode(batch.s_0, batch.s_0)
    c = model.encode(batch.goal, batch.s_0)
    rec = F.mse_loss(model.decode(z_t, batch.s_0), batch.s_t)
    vel = F.mse_loss(model.velocity(z_t, batch.tau, z_0, c), target)
    loss = config.rec_weight * rec + config.velocity_weight * vel
    with torch.no_grad():
        ratio = float(z_dot.pow(2).mean() / z_t.var().clamp_min(1e-12))
    terms = {"loss": float(loss.detach()), "rec": float(rec.detach()), "velocity": float(vel.detach())}
    return loss, {**terms, "zdot_over_zvar": ratio}
