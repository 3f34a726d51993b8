"""ODE solvers: measured orders of convergence, time reversal, grids, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from odeplan import UsageError
from odeplan.solvers import TABLEAUS, integrate

# dz/dτ = A z, a damped rotation: z(τ) = exp(A τ) z0 in closed form.
A = torch.tensor([[-0.3, 2.0], [-2.0, -0.3]], dtype=torch.float64)


def linear(z: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    return z @ A.T


def exact(z0: torch.Tensor, tau: float) -> torch.Tensor:
    return z0 @ torch.linalg.matrix_exp(A * tau).T


Z0 = torch.tensor([[1.0, 0.0], [0.3, -0.7]], dtype=torch.float64)


@pytest.mark.parametrize("method", ["euler", "midpoint", "rk4"])
def test_measured_order_of_convergence(method):
    steps = [1 / 16, 1 / 32, 1 / 64, 1 / 128]
    errors = [
        float((integrate(linear, Z0, [0.0, 1.0], method, step=h)[-1] - exact(Z0, 1.0)).abs().max()) for h in steps
    ]
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(len(errors) - 1)]
    assert abs(np.mean(orders) - TABLEAUS[method].order) < 0.15, orders


def test_time_dependent_field_uses_stage_times():
    """dz/dτ = 3τ² gives z = τ³: RK4 is exact for it (the quadrature is Simpson's)."""
    z = integrate(lambda z, t: 3 * t[:, None] ** 2 * torch.ones_like(z), torch.zeros(1, 1, dtype=torch.float64), [0, 1])
    assert abs(float(z[-1, 0, 0]) - 1.0) < 1e-12


@pytest.mark.parametrize("method", ["midpoint", "rk4", "dopri5"])
def test_forward_then_backward_returns_to_the_start(method):
    taus = torch.linspace(0, 1, 11, dtype=torch.float64)
    forward = integrate(linear, Z0, taus, method, step=0.01)
    backward = integrate(linear, forward[-1], taus.flip(0), method, step=0.01)
    tol = {"midpoint": 1e-4, "rk4": 1e-8, "dopri5": 1e-4}[method]
    assert float((backward[-1] - Z0).abs().max()) < tol
    # the backward pass visits the forward states in reverse
    assert float((backward.flip(0) - forward).abs().max()) < 10 * tol


def test_any_output_grid_and_batch():
    taus = torch.tensor([0.0, 0.013, 0.2, 0.21, 0.9], dtype=torch.float64)
    z = integrate(linear, Z0, taus, "rk4", step=0.01)
    assert z.shape == (5, 2, 2)
    for i, t in enumerate(taus.tolist()):
        np.testing.assert_allclose(z[i].numpy(), exact(Z0, t).numpy(), atol=1e-9)
    assert not z.requires_grad


def test_gradients_flow_when_asked():
    z0 = Z0.clone().requires_grad_(True)
    z = integrate(linear, z0, [0.0, 0.5], "rk4", grad=True)
    z[-1].sum().backward()
    assert z0.grad is not None and torch.isfinite(z0.grad).all()


def test_bad_arguments_are_named():
    with pytest.raises(UsageError, match=r"unknown ODE method 'rk45'; expected one of \['euler'"):
        integrate(linear, Z0, [0, 1], "rk45")
    with pytest.raises(UsageError, match="strictly increasing"):
        integrate(linear, Z0, [0.0, 0.5, 0.2])
    with pytest.raises(UsageError, match=r"z0 must be \(B, D\)"):
        integrate(linear, Z0[0], [0, 1])
    with pytest.raises(UsageError, match="step must be"):
        integrate(linear, Z0, [0, 1], step=0.0)
    with pytest.raises(UsageError, match="NaN"):
        integrate(linear, torch.full((1, 2), float("nan"), dtype=torch.float64), [0, 1])


def test_dense_output_matches_the_solution_between_steps_at_no_extra_cost():
    calls = []

    def counted(z, tau):
        calls.append(1)
        return linear(z, tau)

    fine = torch.linspace(0, 1, 101, dtype=torch.float64)
    z = integrate(counted, Z0, fine, "rk4", step=0.05, dense=True)
    assert len(calls) == 20 * 3 + 21  # the derivative at each knot, and 3 more stages per RK4 step
    for i in (0, 7, 50, 63, 100):
        np.testing.assert_allclose(z[i].numpy(), exact(Z0, float(fine[i])).numpy(), atol=2e-5)
