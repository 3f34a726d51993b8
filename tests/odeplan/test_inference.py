"""The networks' inference forms (``odeplan.ptflow.inference``) compute what the modules do.

Each form is compared with the module's own forward pass, run with gradients enabled so that
the module path is taken, on weights made non-trivial (FiLM's and the heads' last layers
start at zero; the heads' standardisation is made non-unit), and again after the weights
change, since the forms keep transposed and folded copies of them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan.idm import IDMConfig, InverseDynamics
from odeplan.ptflow import ModelConfig, PTFlow, inference
from odeplan.solvers import integrate

TOL = {"rtol": 1e-5, "atol": 1e-6}


def close_at_scale(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """float32 agreement for sums of large terms: an element that cancels to a small value
    keeps the rounding of the terms, so the absolute tolerance follows the output's scale
    (one part in 10⁶ of its largest value; the field's outputs reach about 30 here)."""
    scale = max(1.0, float(expected.abs().max()))
    torch.testing.assert_close(actual, expected, rtol=TOL["rtol"], atol=TOL["atol"] * scale)


def scrambled(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, 0.3)
    return module.eval()


@pytest.mark.parametrize("decoupled", [True, False])
def test_the_encoders_inference_form_gives_its_latents(decoupled):
    model = scrambled(PTFlow(ModelConfig(tokens=(3, 5), latent_tokens=2, latent_dim=16, heads=4, depth=2,
                                         decoupled=decoupled)))  # fmt: skip
    s_t, s_0 = torch.randn(4, 3, 5), torch.randn(4, 3, 5)
    reference = model.encode(s_t, s_0).detach()  # gradients on: the module path
    with torch.inference_mode():
        fast = model.encode(s_t, s_0)
        z_0, c = model.encode_start(s_0, s_t)
    torch.testing.assert_close(fast, reference, **TOL)
    torch.testing.assert_close(z_0, model.encode(s_0, s_0).detach(), **TOL)
    torch.testing.assert_close(c, model.encode(s_t, s_0).detach(), **TOL)


def test_the_frozen_field_gives_the_velocity_field_and_follows_a_weight_change():
    model = scrambled(PTFlow(ModelConfig(tokens=(3, 5), latent_tokens=2, latent_dim=8, heads=2, depth=1,
                                         velocity_hidden=32)))  # fmt: skip
    s = torch.randn(3, 3, 5)
    z_0, c = (t.detach() for t in (model.encode(s, s), model.encode_goal(s.flip(0), s)))
    z = torch.randn(3, 16)

    def both(rows: slice, tau: float) -> tuple[torch.Tensor, torch.Tensor]:
        taus = torch.full((z[rows].shape[0],), tau)
        module = model.field(z_0[rows], c[rows])(z[rows], taus).detach()
        with torch.inference_mode():
            return inference.frozen_field(model.velocity, z_0[rows], c[rows])(z[rows], taus), module

    for rows in (slice(0, 1), slice(0, 3)):
        for tau in (0.0, 0.05, 0.125, 0.25):
            close_at_scale(*both(rows, tau))
    before, _ = both(slice(0, 3), 0.05)
    opt = torch.optim.SGD(model.velocity.parameters(), lr=0.5)
    model.velocity(z.view(3, 2, 8), torch.full((3,), 0.05), z_0, c).square().sum().backward()
    opt.step()  # changes every weight in place: the kept copies and FiLM terms must follow
    after, module = both(slice(0, 3), 0.05)
    assert not torch.allclose(after, before, atol=1e-3)
    close_at_scale(after, module)


def test_the_frozen_fields_store_of_film_terms_stays_bounded_under_many_taus():
    model = scrambled(PTFlow(ModelConfig(tokens=(1, 5), latent_dim=8, heads=2, depth=1, velocity_hidden=16)))
    s, z = torch.randn(1, 1, 5), torch.randn(1, 8)
    with torch.inference_mode():
        z_0, c = model.encode_start(s, s)
        field = inference.frozen_field(model.velocity, z_0, c)
        first = field(z, 0.3)
        for k in range(600):  # the τ an adaptive solver would visit over a few plans
            field(z, 1e-3 * k)
        assert 0 < len(field.folded) <= 256
        torch.testing.assert_close(field(z, 0.3), first, rtol=0, atol=0)  # recomputed, the same


def test_a_dense_rk4_plan_through_the_inference_forms_matches_the_modules():
    model = scrambled(PTFlow(ModelConfig(tokens=(1, 12), latent_dim=16, heads=2, depth=2, velocity_hidden=32)))
    s, goal = torch.randn(2, 1, 12), torch.randn(2, 1, 12)
    grid = [0.0, 0.05, 0.1, 0.15, 0.2, 0.25]
    z_0, c = model.encode(s, s), model.encode_goal(goal, s)
    reference = integrate(model.field(z_0, c), z_0.flatten(1), grid, "rk4", 0.125, grad=True, dense=True)
    with torch.inference_mode():
        z_0, c = model.encode_start(s, goal)
        fast = integrate(model.field(z_0, c, reuse=True), z_0.flatten(1), grid, "rk4", 0.125, dense=True)
    torch.testing.assert_close(fast, reference.detach(), **TOL)


@pytest.mark.parametrize(("members", "depth"), [(1, 3), (3, 3), (4, 1)])
def test_the_heads_inference_form_keeps_its_precision_and_follows_new_statistics(members, depth):
    """Inputs that barely vary around a large mean (a block's height, a finger) are where a
    standardisation folded into the first layer would cancel float32 digits. An ensemble's
    inference form stacks its members into one network (side by side, batched over members,
    one above the other) with the mean's shares folded in; a row alone gets what it gets in a
    batch."""
    rng = np.random.default_rng(0)
    config = IDMConfig(mode="sequential", hidden=32, depth=depth, members=members)
    in_dim, out = 20, (config.subgoals + 1, 8)

    def stats() -> dict[str, np.ndarray]:
        mean, std = rng.normal(size=in_dim), rng.uniform(0.1, 3.0, in_dim)
        mean[:4], std[:4] = 0.5, 1e-3
        return {
            "in_mean": mean, "in_std": std, "out_mean": rng.normal(size=out), "out_std": rng.uniform(0.01, 0.5, out),
            "proprio_mean": np.zeros(9), "proprio_std": np.ones(9),
        }  # fmt: skip

    head = scrambled(InverseDynamics(config, in_dim, stats()))
    x, reference = torch.randn(5, in_dim) * 2, torch.randn(5, 7)
    x[:, :4] = 0.5 + 1e-3 * torch.randn(5, 4)
    for _ in range(2):
        expected = head.targets(x, reference).detach()  # gradients on: the module path
        with torch.inference_mode():
            fast = head.targets(x, reference)
        torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-5)  # rad and m: far below 1e-4
        with torch.inference_mode():
            alone = head.targets(x[2:3], reference[2:3])
        torch.testing.assert_close(alone, fast[2:3], rtol=1e-5, atol=1e-5)  # batched products round differently
        other = InverseDynamics(config, in_dim, stats())
        head.load_state_dict({**head.state_dict(), **{k: v for k, v in other.state_dict().items() if "mean" in k
                                                     or "std" in k}})  # fmt: skip


def test_a_module_moved_to_another_dtype_gets_its_inference_form_rebuilt():
    model = scrambled(PTFlow(ModelConfig(tokens=(1, 6), latent_dim=8, heads=2, depth=1, velocity_hidden=16)))
    s = torch.randn(2, 1, 6)
    with torch.inference_mode():
        model.encode_start(s, s)  # builds the float32 form
    model.double()
    s = s.double()
    reference = model.encode(s, s).detach()
    with torch.inference_mode():
        fast, _ = model.encode_start(s, s)
    assert fast.dtype == torch.float64
    torch.testing.assert_close(fast, reference, rtol=1e-10, atol=1e-12)
