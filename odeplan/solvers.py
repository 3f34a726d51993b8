"""ODE solvers for the latent velocity field: explicit Runge–Kutta methods as data.

A method is a Butcher tableau (c, a, b) in the ``TABLEAUS`` registry; ``integrate``
runs any of them on a batch, reporting the state on any grid of normalised times τ
(any temporal resolution). A decreasing grid integrates backward in time, which is
integrating −v from the later time. ``dopri5`` (adaptive) goes through torchdiffeq
when it is installed (the ``ode`` extra).
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from odeplan.exceptions import UsageError

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""v(z, τ): z (B, D), τ (B,) → dz/dτ (B, D)."""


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
    field: Field, z: torch.Tensor, tau: torch.Tensor, h: float, tableau: Tableau, k1: torch.Tensor | None = None
) -> torch.Tensor:
    """One step of size h (may be negative) from (z, τ); z (B, D), τ (B,). ``k1``: the field at
    (z, τ) when the caller has it already (its first stage)."""
    ks: list[torch.Tensor] = [] if k1 is None else [k1]
    for i in range(len(ks), tableau.stages):
        zi = z
        for j in range(i):
            if tableau.a[i][j] != 0.0:
                zi = zi + (h * tableau.a[i][j]) * ks[j]
        ks.append(field(zi, tau + tableau.c[i] * h))
    out = z
    for bi, k in zip(tableau.b, ks, strict=True):
        if bi != 0.0:
            out = out + (h * bi) * k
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
        batch = z0.shape[0]
        out = [z0]
        z = z0
        for t0, t1 in itertools.pairwise(grid):
            n = max(1, math.ceil(abs(t1 - t0) / step - 1e-9))
            h = (t1 - t0) / n
            for k in range(n):
                tau = torch.full((batch,), t0 + k * h, dtype=z0.dtype, device=z0.device)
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
    batch = z0.shape[0]
    span = grid[-1] - grid[0]
    n = max(1, math.ceil(abs(span) / step - 1e-9))
    h = span / n
    knots = [grid[0] + k * h for k in range(n + 1)]
    zs, fs = [z0], []
    z = z0
    for k in range(n):
        tau = torch.full((batch,), knots[k], dtype=z0.dtype, device=z0.device)
        fs.append(field(z, tau))
        z = rk_step(field, z, tau, h, tableau, k1=fs[-1])  # the Hermite derivative is RK's first stage
        zs.append(z)
    fs.append(field(z, torch.full((batch,), knots[-1], dtype=z0.dtype, device=z0.device)))
    out = []
    for t in grid:
        k = min(n - 1, max(0, int((t - grid[0]) / h))) if h != 0 else 0
        u = (t - knots[k]) / h if h != 0 else 0.0
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        out.append(h00 * zs[k] + h10 * h * fs[k] + h01 * zs[k + 1] + h11 * h * fs[k + 1])
    return torch.stack(out)
