"""ODE solvers for the latent velocity field: explicit Runge–Kutta methods as data.

A method is a Butcher tableau (c, a, b) in the ``TABLEAUS`` registry; ``integrate``
runs any of them on a batch, reporting the state on any grid of normalised times τ
(any temporal resolution). A decreasing grid integrates backward in time, which is
integrating −v from the later time. ``dopri5`` (adaptive) goes through torchdiffeq
when it is installed (the ``ode`` extra).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from odeplan.exceptions import UsageError

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""v(z, τ): z (B, D), τ (B,) → dz/dτ (B, D). The fixed-step solvers pass τ as (1,), one time
for every row, which a field broadcasts (and an exported graph then holds as a constant). A
field with the attribute ``float_time`` true is given τ as a Python float instead, so that no
tensor is made per stage (``inference.frozen_field``)."""


@dataclass(frozen=True)
class Tableau:
    """An explicit Runge–Kutta method: nodes c (s,), strictly lower-triangular a (s, s),
    weights b (s,), and its order of accuracy."""

    name: str
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    order: int

    @property
    def stages(self) -> int:
        return len(self.b)

    @functools.cached_property
    def nonzero(self) -> tuple[tuple[tuple[float, tuple[tuple[int, float], ...]], ...], tuple[tuple[int, float], ...]]:
        """The nonzero entries: per stage (c_i, ((j, a_ij), …)), then ((i, b_i), …)."""
        stages = tuple((c, tuple((j, a) for j, a in enumerate(row[:i]) if a)) for i, (c, row) in enumerate(
            zip(self.c, self.a, strict=True)))  # fmt: skip
        return stages, tuple((i, b) for i, b in enumerate(self.b) if b)


TABLEAUS: dict[str, Tableau] = {
    t.name: t
    for t in (
        Tableau("euler", (0.0,), ((0.0,),), (1.0,), 1),
        Tableau("midpoint", (0.0, 0.5), ((0.0, 0.0), (0.5, 0.0)), (0.0, 1.0), 2),
        Tableau(
            "rk4",
            (0.0, 0.5, 0.5, 1.0),
            ((0.0, 0.0, 0.0, 0.0), (0.5, 0.0, 0.0, 0.0), (0.0, 0.5, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)),
            (1 / 6, 1 / 3, 1 / 3, 1 / 6),
            4,
        ),
    )
}
ADAPTIVE = ("dopri5",)
METHODS = (*TABLEAUS, *ADAPTIVE)


def rk_step(
    field: Field, z: torch.Tensor, tau: torch.Tensor | float, h: float, tableau: Tableau,
    k1: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """One step of size h (may be negative) from (z, τ); z (B, D), τ (B,), (1,) or a float the
    field takes (``float_time``). ``k1``: the field at (z, τ) when the caller has it already
    (its first stage)."""
    ks: list[torch.Tensor] = [] if k1 is None else [k1]
    stages, weights = tableau.nonzero
    times = {0.0: tau}  # each stage's τ, once per node (RK4's two mid-step stages share theirs)
    for c, row in stages[len(ks) :]:
        zi = z
        for j, a in row:
            zi = torch.add(zi, ks[j], alpha=h * a)  # one operation: z + (h a_ij) k_j
        if c not in times:
            times[c] = tau + c * h
        ks.append(field(zi, times[c]))  # type: ignore[arg-type]  # a float for a float_time field
    out = z
    for i, b in weights:
        out = torch.add(out, ks[i], alpha=h * b)
    return out


def _check(z0: torch.Tensor, taus: list[float], method: str, step: float, values: bool = True) -> None:
    if method not in METHODS:
        raise UsageError(f"unknown ODE method {method!r}; expected one of {list(METHODS)}")
    if z0.ndim != 2:
        raise UsageError(f"z0 must be (B, D), got shape {tuple(z0.shape)}")
    if values and not torch.isfinite(z0).all():
        raise UsageError("z0 holds NaN or inf")
    if not taus or any(isinstance(t, list) for t in taus):
        raise UsageError(f"taus must be a 1-D grid of normalised times, got {taus!r}")
    if len(taus) > 1:
        d = [b - a for a, b in itertools.pairwise(taus)]
        if not (all(x > 0 for x in d) or all(x < 0 for x in d)):
            raise UsageError("taus must be strictly increasing (forward) or strictly decreasing (backward)")
    if not (math.isfinite(step) and step > 0):
        raise UsageError(f"step must be a positive normalised time, got {step}")


def integrate(
    field: Field,
    z0: torch.Tensor,
    taus: torch.Tensor | list[float],
    method: str = "rk4",
    step: float = 0.05,
    grad: bool = False,
    rtol: float = 1e-5,
    atol: float = 1e-6,
    dense: bool = False,
    check_values: bool = True,
) -> torch.Tensor:
    """z at every τ of ``taus`` starting from z0 at taus[0]: (T, B, D).

    Fixed-step methods split each interval of the grid into equal steps no longer
    than ``step``; with ``dense`` they step across the whole span instead and
    interpolate the outputs (cubic Hermite), so a fine output grid costs no more
    evaluations than a coarse one. ``dopri5`` adapts its steps to ``rtol``/``atol``.
    Without ``grad`` the integration runs under ``torch.inference_mode``. ``check_values``
    False skips the check of z0 for NaN (a graph being exported cannot branch on its data)."""
    grid = taus.tolist() if isinstance(taus, torch.Tensor) else [float(t) for t in taus]
    _check(z0, grid, method, step, check_values)
    context = contextlib.nullcontext() if grad else torch.inference_mode()
    with context:
        if method in ADAPTIVE:
            return _adaptive(field, z0, torch.tensor(grid, dtype=z0.dtype, device=z0.device), method, rtol, atol)
        tableau = TABLEAUS[method]
        if dense:
            return _dense(field, z0, grid, tableau, step)
        out = [z0]
        z = z0
        for t0, t1 in itertools.pairwise(grid):
            n = max(1, math.ceil(abs(t1 - t0) / step - 1e-9))
            h = (t1 - t0) / n
            for k in range(n):
                tau = torch.full((1,), t0 + k * h, dtype=z0.dtype, device=z0.device)
                z = rk_step(field, z, tau, h, tableau)
            out.append(z)
        return torch.stack(out)


def _adaptive(
    field: Field, z0: torch.Tensor, taus: torch.Tensor, method: str, rtol: float, atol: float
) -> torch.Tensor:
    try:
        from torchdiffeq import odeint
    except ImportError:
        raise UsageError(f"method {method!r} needs torchdiffeq: pip install 'odeplan[ode]'") from None
    batch = z0.shape[0]

    def f(t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return field(z, t.expand(batch))

    return odeint(f, z0, taus, method=method, rtol=rtol, atol=atol)


def _dense(field: Field, z0: torch.Tensor, grid: list[float], tableau: Tableau, step: float) -> torch.Tensor:
    """Steps of ``step`` across the whole grid, and every output between two steps by cubic
    Hermite interpolation of the states and their derivatives at the step ends (third-order
    accurate between steps, exact at them): many output times cost no extra evaluations."""
    span = grid[-1] - grid[0]
    n = max(1, math.ceil(abs(span) / step - 1e-9))
    h = span / n
    knots: list[Any] = [grid[0] + k * h for k in range(n + 1)]
    if not getattr(field, "float_time", False):
        knots = list(torch.tensor(knots, dtype=z0.dtype, device=z0.device).split(1))
    zs, fs = [z0], []
    z = z0
    for k in range(n):
        fs.append(field(z, knots[k]))
        z = rk_step(field, z, knots[k], h, tableau, k1=fs[-1])  # the Hermite derivative is RK's first stage
        zs.append(z)
    fs.append(field(z, knots[n]))
    # every output is a fixed combination of the knots' states and derivatives: one product
    weights = torch.from_numpy(_hermite_weights(tuple(grid), n, h)).to(dtype=z0.dtype, device=z0.device)
    ends = torch.cat([torch.stack(zs), torch.stack(fs)]).flatten(1)  # (2(n + 1), B·D)
    return (weights @ ends).view(len(grid), *z0.shape)


@functools.lru_cache(maxsize=64)
def _hermite_weights(grid: tuple[float, ...], n: int, h: float) -> np.ndarray:
    """(T, 2(n + 1)): output t of the grid as weights on the n + 1 knots' states, then on
    their derivatives, of the cubic Hermite interpolant between its two knots (a planner
    asks for the same grid at every plan, so these are computed once; kept as numpy, since a
    tensor kept across calls could be a graph tracer's placeholder; read, never written)."""
    w = np.zeros((len(grid), 2 * (n + 1)))
    for i, t in enumerate(grid):
        k = min(n - 1, max(0, int((t - grid[0]) / h))) if h != 0 else 0
        u = (t - (grid[0] + k * h)) / h if h != 0 else 0.0
        w[i, k], w[i, k + 1] = 2 * u**3 - 3 * u**2 + 1, -2 * u**3 + 3 * u**2
        w[i, n + 1 + k], w[i, n + 2 + k] = (u**3 - 2 * u**2 + u) * h, (u**3 - u**2) * h
    return w
