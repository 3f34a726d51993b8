"""The PT-Flow objective: λ_rec ‖g_dyn(f_dyn(s_t; s_0); s_0) − s_t‖² + λ_v ‖v_θ(z_t, τ; z_0, c) − sg(ż_t)‖².

ż_t = ∂f_dyn(s_t; s_0)/∂s_t · ṡ_t, a Jacobian-vector product with s_0 held fixed:
by forward-mode autodiff (``torch.func.jvp``) or by a central finite difference
(two more encoder passes); both are selectable, and the benchmark picks by measurement.
The goal condition c is the goal's tokens encoded like a state, f_dyn(s_goal; s_0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F  # noqa: N812

from odeplan.exceptions import UsageError
from odeplan.ptflow.model import PTFlow
from odeplan.ptflow.targets import Sample
from odeplan.solvers import TABLEAUS, Tableau

Parts = dict[str, torch.Tensor]

JVP_MODES = ("autograd", "finite_difference")
VELOCITY_UNITS = ("frame", "tau")
OBJECTIVES = ("first_order", "consistency", "consistency_latent", "discrete", "discrete_residual")
STEP_OBJECTIVES = ("discrete", "discrete_residual")  # frame-by-frame predictors, not fields


@dataclass(frozen=True)
class LossConfig:
    """rec_weight λ_rec, velocity_weight λ_v; stop_gradient on the velocity target;
    jvp: 'autograd' or 'finite_difference'; fd_step: the finite-difference step, in the
    units of the normalised features, along ṡ.

    objective, the training signal of the dynamics:
    - 'first_order': PT-Flow, v_θ matched to ż;
    - 'consistency': the paper's ablation, in place of both L_rec and L_v:
      ‖g_dyn(z_t + ∫ v_θ over k frames; s_0) − s_{t+k}‖², k drawn from 1…``ahead``;
    - 'consistency_latent': L_rec plus the integrated latent matched to sg(f_dyn(s_{t+ahead}; s_0));
    - 'discrete': the paper's next-step predictor z_{t+1} = p_θ(z_t; c) (v_θ's network fed
      z_t and c, its z_0 input zero), matched to sg(f_dyn(s_{t+1})), plus L_rec;
    - 'discrete_residual': a stronger one, z_{t+1} = z_t + p_θ(z_t; z_0, c), conditioned on z_0.

    normalise_velocity: divide the first-order velocity loss by the batch's mean square
    target sg(E‖ż‖²), so it measures the unexplained share of the target however large
    f_dyn's Jacobian grows (the scale pitfall); off by default, as in the paper.

    velocity_units: the units L_v compares v and ż in. 'frame' (the default): the change of
    z over one frame of the sample's episode, v·Δτ against ż·Δτ, so that λ_v = λ_rec = 1
    weigh the two terms as the paper does. 'tau': dz/dτ itself, 1/Δτ (50 at 20 Hz over 2.5 s)
    times larger, so L_v is 2500 times heavier. On 400 Push episodes (validation, 2 seeds)
    'tau' sent L_v 180–550 times the gradient of L_rec into f_dyn, and frame units cut the
    64-frame error from 0.083–0.094 to 0.034–0.041 and the reconstruction 15–30 times. On
    400 PickPlace episodes (one seed) they were 2.6 times better at 16 frames but 2.5 times
    worse at 64 (docs/world-model.md).

    rollout_weight λ_roll (first-order only; 0, the paper's PT-Flow, by default): adds
    ‖z_t + ∫ v_θ over ``ahead`` frames − sg(f_dyn(s_{t+ahead}; s_0))‖², one RK4 step with
    gradients, so the field is also trained where its own integration takes z, a little
    off the encoded frames (``rollout`` in the log). L_v alone supervises v only at encoded
    frames: on 400 PickPlace episodes it fits ż better than the latent-matching baseline
    does (held-out ‖v − ż‖²/‖ż‖² 0.091 against 0.24, three seeds), yet its integrated latent
    leaves f_dyn's LayerNorm sphere (|RMS(z) − 1| 0.22 at 64 frames, 0.015 for the baseline)
    and the 64-frame error is 0.44–0.95 against 0.0116; with λ_roll = 1 it is 0.0101
    (docs/world-model.md, bench world-model).
    Off by default: in closed loop on Push (600 episodes, three sequential heads per world
    model, choice seeds, seven disturbance families) heads on a λ_roll = 1 model scored
    294–302 of 350 against 306–309 on the plain one (docs/world-model.md).

    rec_both_sides (first-order only; off, the paper's, by default): L_rec also on a frame
    drawn as far before s_0 as s_t lies after it (``rec_before`` in the log), so that the
    decoupled autoencoder covers the states backward prediction reaches. Trained on s_t
    after s_0 alone, g_dyn(f_dyn(s_{a−16}; s_a); s_a) erred 0.31–0.43 on door-open-v3
    against 0.0003 for the frame 16 after (docs/world-model.md)."""

    rec_weight: float = 1.0
    velocity_weight: float = 1.0
    stop_gradient: bool = True
    jvp: str = "autograd"
    fd_step: float = 1e-3
    objective: str = "first_order"
    ahead: int = 4  # frames, for the consistency objectives (the discrete ones use 1)
    normalise_velocity: bool = False
    velocity_units: str = "frame"
    rollout_weight: float = 0.0
    rec_both_sides: bool = False

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise UsageError(f"objective must be one of {list(OBJECTIVES)}, got {self.objective!r}")
        if self.ahead < 1:
            raise UsageError(f"ahead must be ≥ 1 frame, got {self.ahead}")
        if self.jvp not in JVP_MODES:
            raise UsageError(f"jvp must be one of {list(JVP_MODES)}, got {self.jvp!r}")
        if self.velocity_units not in VELOCITY_UNITS:
            raise UsageError(f"velocity_units must be one of {list(VELOCITY_UNITS)}, got {self.velocity_units!r}")
        if self.rollout_weight < 0 or (self.rollout_weight > 0 and self.objective != "first_order"):
            raise UsageError(f"rollout_weight must be ≥ 0, and > 0 only with PT-Flow, got {self.rollout_weight}")
        if self.rec_both_sides and self.objective != "first_order":
            raise UsageError(f"rec_both_sides is a PT-Flow option, not for the {self.objective!r} objective")
        if self.rec_weight < 0 or self.velocity_weight < 0 or self.fd_step <= 0:
            raise UsageError("loss weights must be ≥ 0 and fd_step > 0")

    def frames_ahead(self) -> tuple[int, bool]:
        """(frames, drawn): how far ahead the sampler must look (0: not at all), and whether
        each sample draws its own number of frames from 1…frames."""
        if self.objective == "first_order":
            return (self.ahead if self.rollout_weight > 0 else 0), False
        if self.objective in STEP_OBJECTIVES:
            return 1, False
        return self.ahead, self.objective == "consistency"


def next_latent(model: PTFlow, z: torch.Tensor, z_0: torch.Tensor, c: torch.Tensor, objective: str) -> torch.Tensor:
    """One frame of a discrete predictor: p_θ(z; c) ('discrete') or z + p_θ(z; z_0, c)
    ('discrete_residual')."""
    zero_tau = torch.zeros(z.shape[0], device=z.device)
    if objective == "discrete":
        return model.velocity(z, zero_tau, torch.zeros_like(z_0), c)
    if objective == "discrete_residual":
        return z + model.velocity(z, zero_tau, z_0, c)
    raise UsageError(f"next_latent is for the discrete objectives {list(STEP_OBJECTIVES)}, got {objective!r}")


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


def first_order_parts(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[Parts, dict[str, float]]:
    """PT-Flow's two terms (rec, velocity), unweighted, and the scale ratio E‖ż‖² / Var(z)."""
    for name in ("s_0", "s_t", "s_dot", "goal"):
        model.check_tokens(getattr(batch, name), name)
    z_t, z_dot = latent_velocity(model, batch.s_t, batch.s_dot, batch.s_0, config)
    target = z_dot.detach() if config.stop_gradient else z_dot
    z_0 = model.encode(batch.s_0, batch.s_0)
    c = model.encode_goal(batch.goal, batch.s_0)
    rec = F.mse_loss(model.decode(z_t, batch.s_0), batch.s_t)
    v = model.velocity(z_t, batch.tau, z_0, c)
    if config.velocity_units == "frame":  # the change over one frame, not the rate per unit τ
        if batch.frame_tau is None:
            raise UsageError("velocity_units 'frame' needs each sample's frame length (Sample.frame_tau)")
        frame = batch.frame_tau.view(-1, *([1] * (v.ndim - 1)))
        v, target = v * frame, target * frame
    vel = F.mse_loss(v, target)
    if config.normalise_velocity:
        vel = vel / target.detach().pow(2).mean().clamp_min(1e-8)
    with torch.no_grad():
        ratio = float(z_dot.pow(2).mean() / z_t.var().clamp_min(1e-12))
    parts = {"rec": rec, "velocity": vel}
    if config.rollout_weight > 0:
        parts["rollout"] = _rollout_error(model, z_t, z_0, c, batch)
    if config.rec_both_sides:
        if batch.s_before is None:
            raise UsageError("rec_both_sides needs samples drawn with before=True")
        model.check_tokens(batch.s_before, "s_before")
        earlier = model.decode(model.encode(batch.s_before, batch.s_0), batch.s_0)
        parts["rec_before"] = F.mse_loss(earlier, batch.s_before)
    return parts, {"zdot_over_zvar": ratio}


def integrated_ahead(
    model: PTFlow, z_t: torch.Tensor, z_0: torch.Tensor, c: torch.Tensor, batch: Sample
) -> torch.Tensor:
    """z_t carried by v to the sample's look-ahead frame: one RK4 step over the interval,
    with gradients (the consistency baselines and the rollout term)."""
    assert batch.tau_ahead is not None
    h = (batch.tau_ahead - batch.tau).view(-1, 1)
    return _rk4_batched(model.field(z_0, c), z_t.flatten(1), batch.tau, h, TABLEAUS["rk4"]).view_as(z_t)


def _rollout_error(model: PTFlow, z_t: torch.Tensor, z_0: torch.Tensor, c: torch.Tensor, batch: Sample) -> torch.Tensor:
    """‖RK4 step of v from z_t to the frame ``ahead`` − sg(its encoding)‖²."""
    if batch.s_ahead is None or batch.tau_ahead is None:
        raise UsageError("rollout_weight > 0 needs samples drawn with ahead > 0")
    model.check_tokens(batch.s_ahead, "s_ahead")
    predicted = integrated_ahead(model, z_t, z_0, c, batch)
    return F.mse_loss(predicted, model.encode(batch.s_ahead, batch.s_0).detach())


def matching_parts(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[Parts, dict[str, float]]:
    """The baselines' terms. 'velocity' holds the dynamics term: the decoded consistency error
    ('consistency', whose reconstruction is then only watched, not trained) or the latent match."""
    if batch.s_ahead is None or batch.tau_ahead is None:
        raise UsageError(f"the {config.objective!r} objective needs samples drawn with ahead > 0")
    for name in ("s_0", "s_t", "goal", "s_ahead"):
        model.check_tokens(getattr(batch, name), name)
    z_t = model.encode(batch.s_t, batch.s_0)
    z_0 = model.encode(batch.s_0, batch.s_0)
    c = model.encode_goal(batch.goal, batch.s_0)
    if config.objective in STEP_OBJECTIVES:
        predicted = next_latent(model, z_t, z_0, c, config.objective)
    else:
        predicted = integrated_ahead(model, z_t, z_0, c, batch)
    rec = F.mse_loss(model.decode(z_t, batch.s_0), batch.s_t)
    if config.objective == "consistency":
        dynamics = F.mse_loss(model.decode(predicted, batch.s_0), batch.s_ahead)
        target = model.encode(batch.s_ahead, batch.s_0).detach()
        parts, watched = {"velocity": dynamics}, {"rec": float(rec.detach())}
    else:
        target = model.encode(batch.s_ahead, batch.s_0)
        target = target.detach() if config.stop_gradient else target
        parts, watched = {"rec": rec, "velocity": F.mse_loss(predicted, target)}, {}
    with torch.no_grad():
        ratio = float((target - z_t).pow(2).mean() / z_t.var().clamp_min(1e-12))
    return parts, {**watched, "zdot_over_zvar": ratio}


def objective_parts(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[Parts, dict[str, float]]:
    """The unweighted terms of the configured objective and what is watched besides."""
    if config.objective == "first_order":
        return first_order_parts(model, batch, config)
    return matching_parts(model, batch, config)


def weighted(parts: Parts, config: LossConfig) -> torch.Tensor:
    """λ_rec · rec + λ_v · velocity (+ λ_roll · rollout, + λ_rec · rec_before); the paper's
    consistency objective has no rec term."""
    loss = config.velocity_weight * parts["velocity"]
    if "rollout" in parts:
        loss = loss + config.rollout_weight * parts["rollout"]
    if "rec_before" in parts:
        loss = loss + config.rec_weight * parts["rec_before"]
    return loss + config.rec_weight * parts["rec"] if "rec" in parts else loss


def objective_loss(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The loss of the configured objective and its terms as numbers (loss, rec, velocity, ...)."""
    parts, watched = objective_parts(model, batch, config)
    loss = weighted(parts, config)
    terms = {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in parts.items()}}
    return loss, {**terms, **watched}


def ptflow_loss(model: PTFlow, batch: Sample, config: LossConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The PT-Flow loss and its terms: rec, velocity, and the scale ratio E‖ż‖² / Var(z)."""
    return objective_loss(model, batch, replace(config, objective="first_order"))


def encoder_gradient_shares(model: PTFlow, batch: Sample, config: LossConfig) -> dict[str, float]:
    """The gradient norm each weighted term sends into the shared dynamics encoder f_dyn
    (``grad_rec_encoder``, ``grad_velocity_encoder``): how the two terms divide its training."""
    parts, _ = objective_parts(model, batch, config)
    params = [p for p in model.encoder.parameters() if p.requires_grad]
    out = {}
    for name, weight in (("rec", config.rec_weight), ("velocity", config.velocity_weight)):
        term = parts.get(name)
        if term is None or not term.requires_grad or weight == 0:
            out[f"grad_{name}_encoder"] = 0.0
            continue
        grads = torch.autograd.grad(weight * term, params, retain_graph=True, allow_unused=True)
        out[f"grad_{name}_encoder"] = float(torch.sqrt(sum((g.pow(2).sum() for g in grads if g is not None),
                                                           torch.zeros((), device=term.device))))  # fmt: skip
    return out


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
