"""Inference forms of the networks a plan runs: the same functions in fewer tensor operations.

A plan at batch 1 is a few hundred tiny tensor operations, and in eager torch each costs
microseconds whatever its size, so a replan's time is mostly how many operations it runs and
what each one drags along (a module call, a transposed weight, a bias copied into the output).
The forms here compute what the modules' ``forward`` computes, to float rounding, in inference
mode only (no gradients; the training path and the exported graph keep the modules):

- the weights are kept transposed and contiguous, and the layers are called as functions;
- the exact GELU, 0.5·x·(1 + erf(x/√2)), is two operations, ``_gelu``: u + u·erf(u) with
  u = x/√2, its two constant factors folded into the layers before and after it (a fused
  GELU costs several times an erf at these sizes);
- what depends on the weights alone is computed once: f_dyn's position and frame embeddings
  summed, its first block's query projection (its queries are parameters), the head's output
  scaling folded into its last layer;
- what depends on one plan alone is computed once per plan (v_θ's first layer on z_0 and c,
  in ``frozen_field``), and what depends on τ alone once per τ (the FiLM terms).

``Prepared`` keeps what is derived from a module's weights and rebuilds it when one of them
has changed in place (an optimiser step, ``load_state_dict``) or moved (``.to(device)``),
as its tensors' version counters and storage tell.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn


class Prepared:
    """``build(module)`` kept while the module's parameters and buffers are unchanged."""

    def __init__(self, module: nn.Module, build: Callable[[nn.Module], Any]) -> None:
        self.module, self.build = module, build
        self.tensors = [*module.parameters(), *module.buffers()]
        self.key: tuple[int, ...] | None = None
        self.value: Any = None

    def get(self) -> Any:
        # every in-place write bumps its tensor's version; a move (``.to``) gives every tensor new
        # storage, so the first one's address tells it (read per plan: kept to one pass)
        tensors = self.tensors
        key = (tensors[0].data_ptr() if tensors else 0, *[t._version for t in tensors])
        if key != self.key:
            with torch.inference_mode():
                self.value = self.build(self.module)
            self.key = key
        return self.value


def prepared(module: nn.Module, build: Callable[[nn.Module], Any]) -> Any:
    """``build(module)``, kept on the module (``Prepared``) for the next call."""
    keeper: Prepared | None = module.__dict__.get("_prepared")
    if keeper is None or keeper.build is not build:
        keeper = Prepared(module, build)
        module.__dict__["_prepared"] = keeper
    return keeper.get()


def _t(layer: nn.Linear) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A linear layer as (Wᵀ contiguous, b), for ``_linear``."""
    return layer.weight.detach().t().contiguous(), None if layer.bias is None else layer.bias.detach()


def _linear(x: torch.Tensor, wt: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """x Wᵀ + b over the last axis of x (any leading axes)."""
    flat = x.reshape(-1, x.shape[-1])
    y = torch.mm(flat, wt) if b is None else torch.addmm(b, flat, wt)
    return y.view(*x.shape[:-1], wt.shape[1])


_SQRT1_2 = 0.7071067811865476


def _gelu(u: torch.Tensor) -> torch.Tensor:
    """√2·GELU(√2·u) = u·(1 + erf(u)): a GELU whose input layer was scaled by 1/√2 and whose
    output layer is scaled by 1/√2 (``_scaled``)."""
    return torch.addcmul(u, u, torch.erf(u))


def _scaled(weights: tuple[torch.Tensor, torch.Tensor | None], into: float, out: float) -> tuple[torch.Tensor, Any]:
    """A transposed layer (Wᵀ, b) that reads ``into``·x and returns ``out``·y."""
    wt, b = weights
    return (wt * (into * out)).contiguous(), None if b is None else b * out


def _norm(layer: nn.LayerNorm) -> tuple[tuple[int, ...], torch.Tensor | None, torch.Tensor | None, float]:
    w = None if layer.weight is None else layer.weight.detach()
    b = None if layer.bias is None else layer.bias.detach()
    return tuple(layer.normalized_shape), w, b, layer.eps


def _block_weights(block: Any) -> dict[str, Any]:
    mlp = block.mlp
    return {
        "heads": block.heads, "norm_q": _norm(block.norm_q), "q": _t(block.q), "norm_kv": _norm(block.norm_kv),
        "kv": _t(block.kv), "out": _t(block.out), "norm_mlp": _norm(block.norm_mlp),
        "fc1": _scaled(_t(mlp[0]), 1.0, _SQRT1_2), "fc2": _scaled(_t(mlp[2]), _SQRT1_2, 1.0),  # around _gelu
    }  # fmt: skip


def _encoder_weights(encoder: Any) -> dict[str, Any]:
    first = encoder.blocks[0]
    queries = encoder.queries.detach()
    offset = encoder.position + encoder.frame[0]
    if encoder.decoupled:
        offset = torch.cat([offset, encoder.position + encoder.frame[1]], dim=1)
    return {
        "embed": _t(encoder.embed),
        "offset": offset.detach(),  # (1, N or 2N, D): which token, from which frame
        "queries": queries,
        "first_q": _linear(F.layer_norm(queries, *_norm(first.norm_q)), *_t(first.q)),
        "blocks": [_block_weights(b) for b in encoder.blocks],
    }


def _attend(w: dict[str, Any], x: torch.Tensor, context: torch.Tensor, b: int, q: torch.Tensor | None) -> torch.Tensor:
    """One ``CrossAttentionBlock`` on rows: x (B·K, D) queries, context (B·M, D); ``q`` the
    query projection when known already ((1, K, D), the same for every batch row)."""
    d, h = x.shape[1], w["heads"]
    nq = x.shape[0] // b
    if q is None:
        q = torch.addmm(w["q"][1], F.layer_norm(x, *w["norm_q"]), w["q"][0])
    q = (q.expand(b, nq, d) if q.ndim == 3 else q.view(b, nq, d)).reshape(b, nq, h, d // h).transpose(1, 2)
    kv = torch.addmm(w["kv"][1], F.layer_norm(context, *w["norm_kv"]), w["kv"][0])
    k, v = kv.view(b, -1, 2, h, d // h).permute(2, 0, 3, 1, 4)
    attended = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(x.shape)
    x = torch.addmm(x, attended, w["out"][0]).add_(w["out"][1])
    hidden = _gelu(torch.addmm(w["fc1"][1], F.layer_norm(x, *w["norm_mlp"]), w["fc1"][0]))
    return torch.addmm(x, hidden, w["fc2"][0]).add_(w["fc2"][1])


def encode(encoder: Any, s_t: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
    """``DynamicsEncoder.forward``'s z (B, K, D) in its inference form, on rows of tokens."""
    w = prepared(encoder, _encoder_weights)
    b = s_t.shape[0]
    tokens = torch.cat([s_t, s_0], dim=1) if encoder.decoupled else s_t
    context = (_linear(tokens, *w["embed"]) + w["offset"]).flatten(0, 1)  # (B·M, D)
    queries = w["queries"][0]  # (K, D)
    z = queries.expand(b, *queries.shape).reshape(-1, queries.shape[1])
    for i, block in enumerate(w["blocks"]):
        z = _attend(block, z, context, b, w["first_q"] if i == 0 else None)
    return F.layer_norm(z, z.shape[-1:]).view(b, -1, z.shape[-1])


def _head_weights(head: Any) -> dict[str, Any]:
    """The head's MLPs, each with the output scaling and its share 1/members of the mean
    folded into its last layer and the GELUs' factors into the layers around them
    (``_gelu``), then stacked into one network (``_stacked``). The input standardisation
    stays a subtraction and a division: folded into the first layer, x (W₁ / σ)ᵀ + (b₁ − W₁ μ / σ)
    cancels large terms where σ is small against μ and loses float32 digits (1e-5 rad)."""
    shape = (head.config.subgoals + 1, head.layout.dim)
    share = 1.0 / len(head.members)
    out_std = torch.broadcast_to(head.out_std.detach(), shape).reshape(-1) * share
    out_mean = torch.broadcast_to(head.out_mean.detach(), shape).reshape(-1) * share
    members = []
    for mlp in head.members:
        layers = [m for m in mlp if isinstance(m, nn.Linear)]
        acts = [m for m in mlp if not isinstance(m, nn.Linear)]
        if not all(isinstance(a, nn.GELU) and a.approximate == "none" for a in acts) or len(acts) != len(layers) - 1:
            raise TypeError("the head's inference form expects Linear layers with exact GELUs between them")
        weights = [_t(m) for m in layers]
        wt, b = weights[-1]
        assert b is not None
        weights[-1] = (wt * out_std, b * out_std + out_mean)
        last = len(weights) - 1
        members.append([_scaled(w, 1.0 if i == 0 else _SQRT1_2, 1.0 if i == last else _SQRT1_2)
                        for i, w in enumerate(weights)])  # fmt: skip
    return {"mean": head.in_mean.detach(), "std": head.in_std.detach(), **_stacked(members)}


def _stacked(members: list[list[tuple[torch.Tensor, torch.Tensor]]]) -> dict[str, Any]:
    """M same-shaped MLPs (each a list of two or more transposed layers) as one, whose output is the sum of
    theirs: the first layers side by side (one product of width M·H), the hidden layers as
    one batched product over the members ((M, H, H)), the last layers one above the other
    (the sum over members is then the product's own sum). An ensemble of four costs about
    what one member costs in operations (a plan at batch 1 is mostly per-operation cost)."""
    first = (torch.cat([m[0][0] for m in members], dim=1).contiguous(), torch.cat([m[0][1] for m in members]))
    if len(members) == 1:  # one member: its hidden layers as they are
        hidden = members[0][1:-1]
    else:
        hidden = [
            (torch.stack([m[i][0] for m in members]).contiguous(), torch.stack([m[i][1] for m in members]).unsqueeze(1))
            for i in range(1, len(members[0]) - 1)
        ]
    last = (torch.cat([m[-1][0] for m in members], dim=0).contiguous(), sum(m[-1][1] for m in members))
    return {"first": first, "hidden": hidden, "last": last, "members": len(members)}


def head_targets(head: Any, x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``InverseDynamics.targets`` (B, n + 1, dim) in its inference form: the members' MLPs as
    one stacked network in physical units (``_stacked``; each member carries its share of the
    mean), the first ``relative_dims`` values then measured from ``reference``
    (B, relative_dims)."""
    w = prepared(head, _head_weights)
    xs = (x - w["mean"]) / w["std"]
    h = _gelu(torch.addmm(w["first"][1], xs, w["first"][0]))  # (B, M·H)
    if w["members"] == 1:
        for wt, b in w["hidden"]:
            h = _gelu(torch.addmm(b, h, wt))
    elif w["hidden"]:
        batch, members = h.shape[0], w["members"]
        h = h.view(batch, members, -1).transpose(0, 1)  # (M, B, H): one member per batched product
        for wt, b in w["hidden"]:
            h = _gelu(torch.baddbmm(b, h, wt))
        h = h.transpose(0, 1).reshape(batch, -1)
    y = torch.addmm(w["last"][1], h, w["last"][0])
    y = y.view(x.shape[0], head.config.subgoals + 1, head.layout.dim)
    y[..., : head.layout.relative_dims] += reference.unsqueeze(1)
    return y


def _velocity_weights(velocity: Any) -> dict[str, Any]:
    """v_θ's layers transposed, the first split into its z_t rows and its [z_0, c] rows; and the
    store of FiLM terms by τ (emptied with the rest when a weight changes)."""
    flat = velocity.fc1.in_features // 3
    wt, b = _t(velocity.fc1)
    return {
        "z": wt[:flat].contiguous(), "z0c": wt[flat:].contiguous(), "b1": b, "fc2": _t(velocity.fc2),
        "fc3": _t(velocity.fc3), "folded": {},
    }  # fmt: skip


class _FrozenField:
    """``frozen_field``'s v(z, τ)."""

    def __init__(self, velocity: Any, z_0: torch.Tensor, c: torch.Tensor, keep: bool) -> None:
        w = prepared(velocity, _velocity_weights) if keep else _velocity_weights(velocity)
        b = z_0.shape[0]
        self.fixed = torch.addmm(w["b1"], torch.cat([z_0.reshape(b, -1), c.reshape(b, -1)], dim=-1), w["z0c"])
        self.velocity, self.keep, self.float_time = velocity, keep, keep
        self.w_z, self.folded = w["z"], w["folded"]
        (self.w2, self.b2), (self.w3, self.b3) = w["fc2"], w["fc3"]

    def terms(self, tau: torch.Tensor) -> tuple[torch.Tensor, ...]:
        s1, h1, s2, h2 = self.velocity.modulation(tau)
        return s1, h1, s2, torch.addcmul(h2, self.b2, s2)

    def __call__(self, z: torch.Tensor, tau: torch.Tensor | float) -> torch.Tensor:
        if self.keep:
            key = tau if isinstance(tau, float) else float(tau[0])
            terms = self.folded.get(key)
            if terms is None:
                if len(self.folded) >= 256:  # an adaptive solver's τ are many: keep the store bounded
                    self.folded.clear()
                terms = self.folded[key] = self.terms(torch.full((1,), key, dtype=z.dtype, device=z.device))
        else:
            assert isinstance(tau, torch.Tensor)
            terms = self.terms(tau)
        s1, h1, s2, h2 = terms
        x = F.silu(torch.addcmul(h1, torch.addmm(self.fixed, z, self.w_z), s1))
        x = F.silu(torch.addcmul(h2, torch.mm(x, self.w2), s2))
        return torch.addmm(self.b3, x, self.w3)


def frozen_field(velocity: Any, z_0: torch.Tensor, c: torch.Tensor, keep: bool = True) -> Callable[..., torch.Tensor]:
    """v(z, τ) of ``VelocityField`` with z_0 and c fixed: z flat (B, K·D) → (B, K·D). The first
    layer's [z_0, c] part is computed here once; at each τ met, the FiLM terms once, the second
    layer's bias folded into the shift ((x + b₂)·s₂ + h₂ = x·s₂ + (b₂·s₂ + h₂)); an evaluation
    is then seven operations. Every row shares one τ, which the solvers give as a float
    (``float_time``).

    ``keep`` False: nothing kept across calls and τ's value never read (τ a tensor), for a graph
    being exported (a τ the graph holds as a constant gives FiLM terms the exporter folds)."""
    return _FrozenField(velocity, z_0, c, keep)
