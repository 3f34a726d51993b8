"""The PT-Flow objective: λ_rec ‖g_dyn(f_dyn(s_t; s_0); s_0) − s_t‖² + λ_v ‖v_θ(z_t, τ; z_0, c) − sg(ż_t)‖².

ż_t = ∂f_dyn(s_t; s_0)/∂s_t · ṡ_t, a Jacobian-vector product with s_0 held fixed:
by forward-mode autodiff (``torch.func.jvp``) or by a central finite difference
(two more encoder passes); both are selectable, and the benchmark picks by measurement.
The goal condition c is the goal's tokens encoded like a state, f_dyn(s_goal; s_0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812

from odeplan.exceptions import UsageError
from odeplan.ptflow.model import PTFlow
from odeplan.ptflow.targets import Sample
from odeplan.solvers import TABLEAUS, Tableau

JVP_MODES = ("autograd", "finite_difference")
OBJECTIVES = ("first_order", "consistency", "discrete")


@dataclass(frozen=True)
class LossConfig:
    """rec_weight λ_rec, velocity_weight λ_v; stop_gradient on the velocity target;
    jvp: 'autograd' or 'finite_difference'; fd_step: the finite-difference step, in the
    units of the normalised features, along ṡ. objective: 'first_order' (PT-Flow),
    'consistency' (the paper's ablation: integrate v over ``ahead`` frames and match the
    encoding of the state there) or 'discrete' (the JEPA-style next-step predictor
    z_{t+1} = z_t + v(z_t, 0; z_0, c), matched to the encoding of the next frame).
    normalise_velocity: divide the first-order velocity loss by the batch's mean square
    target sg(E‖ż‖²), so it measures the unexplained share of the target however large
    f_dyn's Jacobian grows (the scale pitfall); off by default, as in the paper."""

    rec_weight: float = 1.0
    velocity_weight: float = 1.0
    stop_gradient: bool = True
    jvp: str = "autograd"
    fd_step: float = 1e-3
    objective: str = "first_order"
    ahead: int = 4  # frames, for the consistency and discrete objectives (discrete uses 1)
    normalise_velocity: bool = False

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise UsageError(f"objective must be one of {list(OBJECTIVES)}, got {self.objective!r}")
        if self.ahead < 1:
            raise UsageError(f"ahead must be ≥ 1 frame, got {self.ahead}")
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
    c = model.encode_goal(batch.goal, batch.s_0)
    rec = F.mse_loss(model.decode(z_t, batch.s_0), batch.s_t)
    vel = F.mse_loss(model.velocity(z_t, batch.tau, z_0, c), target)
    if config.normalise_velocity:
        vel = vel / z_dot.detach().pow(2).mean().clamp_min(1e-8)
    loss = config.rec_weight * rec + config.velocity_weight * vel
    with torch.no_grad():
        ratio = float(z_dot.pow(2).mean() / z_t.var().clamp_min(1e-12))
    terms = {"loss": float(loss.detach()), "rec": float(rec.detach()), "velocity": float(vel.detach())}
    return loss, {**terms, "zdot_over_zvar": ratio}


def latent_matching_loss(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The consistency and discrete baselines: reconstruction plus ‖ẑ_ahead − sg(f_dyn(s_ahead; s_0))‖²."""
    if batch.s_ahead is None or batch.tau_ahead is None:
        raise UsageError(f"the {config.objective!r} objective needs samples drawn with ahead > 0")
    for name in ("s_0", "s_t", "goal", "s_ahead"):
        model.check_tokens(getattr(batch, name), name)
    z_t = model.encode(batch.s_t, batch.s_0)
    z_0 = model.encode(batch.s_0, batch.s_0)
    c = model.encode_goal(batch.goal, batch.s_0)
    target = model.encode(batch.s_ahead, batch.s_0)
    target = target.detach() if config.stop_gradient else target
    if config.objective == "discrete":
        predicted = z_t + model.velocity(z_t, torch.zeros_like(batch.tau), z_0, c)
    else:  # one RK4 step over the interval, with gradients
        h = (batch.tau_ahead - batch.tau).view(-1, 1)
        field = model.field(z_0, c)
        predicted = _rk4_batched(field, z_t.flatten(1), batch.tau, h, TABLEAUS["rk4"]).view_as(z_t)
    rec = F.mse_loss(model.decode(z_t, batch.s_0), batch.s_t)
    match = F.mse_loss(predicted, target)
    loss = config.rec_weight * rec + config.velocity_weight * match
    with torch.no_grad():
        ratio = float((target - z_t).pow(2).mean() / z_t.var().clamp_min(1e-12))
    terms = {"loss": float(loss.detach()), "rec": float(rec.detach()), "velocity": float(match.detach())}
    return loss, {**terms, "zdot_over_zvar": ratio}


def _rk4_batched(
    field: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    z: torch.Tensor,
    tau: torch.Tensor,
    h: torch.Tensor,
    tableau: Tableau,
) -> torch.Tensor:
    """An explicit Runge–Kutta step with a step size per sample (h: (B, 1)), with gradients."""
    ks: list[torch.Tensor] = []
    for i in range(tableau.stages):
        zi = z
        for j in range(i):
            if tableau.a[i][j] != 0.0:
                zi = zi + h * tableau.a[i][j] * ks[j]
        ks.append(field(zi, tau + tableau.c[i] * h[:, 0]))
    out = z
    for bi, k in zip(tableau.b, ks, strict=True):
        out = out + h * bi * k
    return out


def objective_loss(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of the configured objective."""
    if config.objective == "first_order":
        return ptflow_loss(model, batch, config)
    return latent_matching_loss(model, batch, config)
