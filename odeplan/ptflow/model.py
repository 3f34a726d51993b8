"""The PT-Flow networks: dynamics encoder f_dyn, decoder g_dyn and velocity field v_θ.

Shapes: feature tokens s (B, N, C); latent z (B, K, D) with K query tokens; the
goal condition c (B, K, D) (the goal encoded like a state); τ (B,) normalised time.

- ``f_dyn(s_t; s_0)``: K learnable queries cross-attend to the tokens of s_t and s_0
  (projected to D, with a learned embedding saying which frame each token is from
  and where in the frame it sits); the result is normalised by a LayerNorm without
  affine parameters, so z has zero mean and unit variance over D whatever f_dyn's
  weights do. That bounds z, not its rate: ż can still grow with f_dyn's Jacobian, so
  training logs E‖ż‖² / Var(z) (``zdot_over_zvar``) rather than assume it bounded.
- ``g_dyn(z; s_0)``: the tokens of s_0 are the queries and attend to z; a head maps them
  to a change of the features, added to s_0 (static content passes straight through).
- ``v_θ(z_t, τ; z_0, c)``: a 3-layer MLP over the concatenation [z_t, z_0, c] with τ
  entering every hidden layer by FiLM (a scale and a shift computed from a sinusoidal
  embedding of τ). The embedding's frequencies stop at ``time_frequency_max``, kept below
  the Nyquist limit π / (frame length in τ) of the training frames: above it, supervision
  on the frame grid cannot constrain v between frames.

Attention is written with plain tensor operations so that ``torch.func.jvp`` and
double backward go through it. In inference mode f_dyn and the planner's field run their
inference forms (``odeplan.ptflow.inference``): the same values in fewer operations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from odeplan.exceptions import UsageError
from odeplan.ptflow import inference


@dataclass(frozen=True)
class ModelConfig:
    """tokens (N, C) of the features; latent_tokens K and latent_dim D of z; heads and
    depth of the attention blocks; velocity_hidden of v_θ; decoupled: condition f_dyn and
    g_dyn on s_0 (False is the paper's ablation: f_dyn(s_t), g_dyn(z)); time_frequency_max
    [rad per unit τ]: the top frequency of v_θ's τ embedding (the lowest is π); the default
    is half the Nyquist limit of 20 Hz frames over a 2.5 s horizon (τ-frames of 0.02);
    goal_dims: the feature channels a goal condition keeps (None: all), the others set to 0
    before f_dyn encodes the goal (for a state backbone, the demonstrations' mean: a goal
    that names where the object should end, not where the arm happened to stop)."""

    tokens: tuple[int, int]
    latent_tokens: int = 1
    latent_dim: int = 64
    heads: int = 4
    depth: int = 2
    velocity_hidden: int = 256
    decoupled: bool = True
    time_frequency_max: float = 25 * math.pi
    goal_dims: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        n, c = self.tokens
        if self.goal_dims is not None:
            dims = tuple(int(d) for d in self.goal_dims)
            if not dims or len(set(dims)) != len(dims) or not all(0 <= d < c for d in dims):
                raise UsageError(f"goal_dims must be distinct channels in 0…{c - 1}, got {self.goal_dims}")
            object.__setattr__(self, "goal_dims", dims)
        if not self.time_frequency_max > math.pi:
            raise UsageError(f"time_frequency_max must exceed π rad per unit τ, got {self.time_frequency_max}")
        if n < 1 or c < 1:
            raise UsageError(f"tokens must be (N ≥ 1, C ≥ 1), got {self.tokens}")
        for name in ("latent_tokens", "latent_dim", "heads", "depth", "velocity_hidden"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.latent_dim % self.heads:
            raise UsageError(f"latent_dim {self.latent_dim} must be divisible by heads {self.heads}")


class CrossAttentionBlock(nn.Module):
    """queries ← queries + attn(LN(queries), context); then + MLP(LN(·))."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, queries: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, nq, d = queries.shape
        h = self.heads
        q = self.q(self.norm_q(queries)).view(b, nq, h, d // h).transpose(1, 2)
        k, v = self.kv(self.norm_kv(context)).view(b, -1, 2, h, d // h).permute(2, 0, 3, 1, 4)
        weights = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        attended = (weights @ v).transpose(1, 2).reshape(b, nq, d)
        x = queries + self.out(attended)
        return x + self.mlp(self.norm_mlp(x))


class DynamicsEncoder(nn.Module):
    """f_dyn(s_t; s_0) → z (B, K, D)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        n, c = config.tokens
        d, k = config.latent_dim, config.latent_tokens
        self.decoupled = config.decoupled
        self.embed = nn.Linear(c, d)
        self.position = nn.Parameter(torch.zeros(1, n, d))
        self.frame = nn.Parameter(torch.zeros(2, 1, d))  # which frame a token comes from: s_t, s_0
        self.queries = nn.Parameter(torch.randn(1, k, d) * 0.02)
        self.blocks = nn.ModuleList(CrossAttentionBlock(d, config.heads) for _ in range(config.depth))
        self.norm = nn.LayerNorm(d, elementwise_affine=False)

    def forward(self, s_t: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
        if torch.is_inference_mode_enabled():  # the same z in fewer operations
            return inference.encode(self, s_t, s_0)
        context = self.embed(s_t) + self.position + self.frame[0]
        if self.decoupled:
            context = torch.cat([context, self.embed(s_0) + self.position + self.frame[1]], dim=1)
        z = self.queries.expand(s_t.shape[0], -1, -1)
        for block in self.blocks:
            z = block(z, context)
        return self.norm(z)


class DynamicsDecoder(nn.Module):
    """g_dyn(z; s_0) → ŝ (B, N, C); without decoupling the queries are learned, not s_0."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        n, c = config.tokens
        d = config.latent_dim
        self.decoupled = config.decoupled
        self.embed = nn.Linear(c, d)
        self.position = nn.Parameter(torch.randn(1, n, d) * 0.02)
        self.latent_position = nn.Parameter(torch.zeros(1, config.latent_tokens, d))
        self.blocks = nn.ModuleList(CrossAttentionBlock(d, config.heads) for _ in range(config.depth))
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, c))

    def forward(self, z: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
        b = z.shape[0]
        context = z + self.latent_position
        x = self.embed(s_0) + self.position if self.decoupled else self.position.expand(b, -1, -1)
        for block in self.blocks:
            x = block(x, context)
        delta = self.head(x)
        return s_0 + delta if self.decoupled else delta


class FiLM(nn.Module):
    """x · (1 + γ(τ)) + β(τ) from a sinusoidal embedding of τ."""

    def __init__(self, width: int, top: float, frequencies: int = 16) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.exp(torch.linspace(math.log(math.pi), math.log(top), frequencies)))
        last = nn.Linear(width, 2 * width)
        nn.init.zeros_(last.weight)  # starts as the identity: no modulation
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(nn.Linear(2 * frequencies, width), nn.SiLU(), last)

    def coefficients(self, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """γ(τ), β(τ): (B, width) each."""
        freqs: torch.Tensor = self.freqs  # type: ignore[assignment]
        angles = tau[:, None] * freqs
        gamma, beta = self.net(torch.cat([angles.sin(), angles.cos()], dim=-1)).chunk(2, dim=-1)
        return gamma, beta

    def forward(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.coefficients(tau)
        return x * (1 + gamma) + beta


class VelocityField(nn.Module):
    """v_θ(z_t, τ; z_0, c) → dz/dτ (B, K, D): 3 linear layers, FiLM on τ after the first two."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        flat = config.latent_tokens * config.latent_dim
        w = config.velocity_hidden
        self.shape = (config.latent_tokens, config.latent_dim)
        top = config.time_frequency_max
        self.fc1, self.film1 = nn.Linear(3 * flat, w), FiLM(w, top)
        self.fc2, self.film2 = nn.Linear(w, w), FiLM(w, top)
        self.fc3 = nn.Linear(w, flat)
        self.act = nn.SiLU()

    def modulation(self, tau: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Both FiLM layers' scale 1 + γ and shift β at τ (B,): (1 + γ₁, β₁, 1 + γ₂, β₂). They
        depend on τ alone, so a solver that meets the same τ again (RK4's two mid-step stages,
        the grid's knots, every plan's grid) can reuse them (``inference.frozen_field``)."""
        g1, b1 = self.film1.coefficients(tau)
        g2, b2 = self.film2.coefficients(tau)
        return 1 + g1, b1, 1 + g2, b2

    def forward(self, z_t: torch.Tensor, tau: torch.Tensor, z_0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """dz/dτ (B, K, D); τ (B,), or (1,) for all rows. ``inference.frozen_field`` is the same
        field with z_0 and c fixed, for the planner."""
        b = z_t.shape[0]
        s1, h1, s2, h2 = self.modulation(tau)
        x = torch.cat([z_t.reshape(b, -1), z_0.reshape(b, -1), c.reshape(b, -1)], dim=-1)
        x = self.act(self.fc1(x) * s1 + h1)
        x = self.act(self.fc2(x) * s2 + h2)
        return self.fc3(x).view(b, *self.shape)


class PTFlow(nn.Module):
    """The three networks together, with the small pure methods the planner composes."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DynamicsEncoder(config)
        self.decoder = DynamicsDecoder(config)
        self.velocity = VelocityField(config)
        keep = None
        if config.goal_dims is not None:
            keep = torch.zeros(config.tokens[1])
            keep[list(config.goal_dims)] = 1.0
        self.goal_keep: torch.Tensor | None
        self.register_buffer("goal_keep", keep, persistent=False)  # fixed by the config, not learnt

    def masked_goal(self, goal: torch.Tensor) -> torch.Tensor:
        """The goal tokens with the channels outside ``goal_dims`` set to 0."""
        return goal if self.goal_keep is None else goal * self.goal_keep

    def check_tokens(self, s: torch.Tensor, name: str = "s") -> None:
        n, c = self.config.tokens
        if s.ndim != 3 or tuple(s.shape[1:]) != (n, c):
            raise UsageError(f"{name} must be feature tokens (B, {n}, {c}), got shape {tuple(s.shape)}")
        # one reduction on the way that always succeeds: the sum is finite unless an element is
        # NaN or infinite or the sum overflows, which the element-wise test then tells apart
        if not math.isfinite(float(s.sum())) and not torch.isfinite(s).all():
            raise UsageError(f"{name} holds NaN or inf")

    def encode(self, s_t: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
        """z = f_dyn(s_t; s_0): (B, K, D)."""
        return self.encoder(s_t, s_0)

    def encode_goal(self, goal: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
        """The goal condition c (B, K, D). A goal observation is encoded like a state,
        f_dyn(s_goal; s_0); other goal kinds (a language instruction, say) plug in by
        overriding this method with an encoder that returns the same shape."""
        return self.encoder(self.masked_goal(goal), s_0)

    def encode_start(self, s_0: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z_0 = f_dyn(s_0; s_0) and the goal condition c, in one pass of the encoder over both
        when the goal is encoded like a state (a planner's every plan starts here)."""
        if type(self).encode_goal is not PTFlow.encode_goal:  # an overriding goal encoder
            return self.encode(s_0, s_0), self.encode_goal(goal, s_0)
        z = self.encoder(torch.cat([s_0, self.masked_goal(goal)]), torch.cat([s_0, s_0]))
        return z[: s_0.shape[0]], z[s_0.shape[0] :]

    def decode(self, z: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
        """ŝ = g_dyn(z; s_0): (B, N, C)."""
        return self.decoder(z, s_0)

    def field(
        self, z_0: torch.Tensor, c: torch.Tensor, reuse: bool = False
    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """v(z, τ) for the ODE solvers, with z_0 and c fixed; z flat (B, K·D). ``reuse``: the
        inference form (``inference.frozen_field``: what depends on z_0, c or τ alone computed
        once), without gradients; not for graphs being traced or exported (it reads τ's value)."""
        if reuse:
            return inference.frozen_field(self.velocity, z_0, c)
        shape = z_0.shape

        def v(z: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
            return self.velocity(z.view(shape), tau, z_0, c).reshape(shape[0], -1)

        return v
