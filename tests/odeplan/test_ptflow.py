"""PT-Flow targets, networks and loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan import UsageError
from odeplan.ptflow import LossConfig, ModelConfig, PTFlow, Sample, TargetSampler, latent_velocity, ptflow_loss
from odeplan.ptflow.targets import sg_derivative

torch.manual_seed(0)


def small_model(tokens=(3, 5), **kw) -> PTFlow:
    return PTFlow(ModelConfig(tokens=tokens, latent_dim=16, heads=2, depth=1, velocity_hidden=32, **kw))


def test_savitzky_golay_is_exact_on_linear_and_quadratic_signals():
    t = np.arange(20.0)
    for a, b, c in ((1.0, 0.5, 0.0), (-2.0, 0.3, 0.07)):
        s = (a + b * t + c * t**2)[:, None]
        idx = np.arange(2, 18)
        np.testing.assert_allclose(sg_derivative(s, idx)[:, 0], b + 2 * c * t[idx], atol=1e-12)


def test_stationary_extension_holds_the_state_and_zeroes_the_target():
    states = np.zeros((10, 1, 1), dtype=np.float32)
    states[:, 0, 0] = np.arange(10)  # feature = frame index: ṡ = 1 per frame
    assert np.all(sg_derivative(states, np.array([10, 11, 40])) == 0)
    sampler = TargetSampler([states], [np.arange(10) * 0.05], horizon_s=0.5, tau_max=3.0, windows=400)
    batch = sampler.sample(np.random.default_rng(0), 1)
    i0 = batch.s_0[:, 0, 0].round().long()
    i = i0 + (batch.tau / 0.1).round().long()  # a frame is 0.05 s / 0.5 s = 0.1 τ long
    past = i > 9
    assert past.any() and (~past).any()
    assert torch.all(batch.s_t[past, 0, 0] == 9) and torch.all(batch.s_dot[past] == 0)
    interior = (i >= 2) & (i <= 7)
    assert torch.allclose(batch.s_t[~past, 0, 0], i[~past].float())
    assert torch.allclose(batch.s_dot[interior], torch.full_like(batch.s_dot[interior], 10.0))  # 1 / 0.1 τ


def test_tau_comes_from_the_timestamps():
    states = np.zeros((30, 1, 2), dtype=np.float32)
    states[:, 0, 0] = np.arange(30)
    every_third = TargetSampler([states[::3]], [np.arange(0, 30, 3) * 0.05], horizon_s=2.5, windows=50)
    batch = every_third.sample(np.random.default_rng(1), 2)
    inside = batch.s_t[:, 0, 0] < 27
    frame_gap = batch.s_t[:, 0, 0] - batch.s_0[:, 0, 0]  # in original frames
    assert torch.allclose(batch.tau[inside], frame_gap[inside] * 0.05 / 2.5, atol=1e-6)


def test_input_noise_perturbs_only_the_state_a_sample_starts_from():
    t = np.linspace(0.0, 5.0, 101)
    episode = np.stack([np.sin(t), np.cos(t), t / 5], axis=-1)[:, None, :].astype(np.float32)
    sigma = np.array([0.1, 0.0, 0.3], dtype=np.float32)
    clean = TargetSampler([episode], [t], horizon_s=2.5, windows=400)
    noisy = TargetSampler([episode], [t], horizon_s=2.5, windows=400, input_noise=sigma)
    a, b = clean.sample(np.random.default_rng(1), 2), noisy.sample(np.random.default_rng(1), 2)
    for name in ("s_t", "s_dot", "goal", "tau"):  # the targets stay the clean ones
        torch.testing.assert_close(getattr(a, name), getattr(b, name))
    spread = (b.s_0 - a.s_0).reshape(-1, 3).std(0).numpy()
    np.testing.assert_allclose(spread, sigma, atol=0.02)
    with pytest.raises(UsageError, match="input_noise"):
        TargetSampler([episode], [t], input_noise=np.ones(2))


def test_jvp_target_equals_the_derivative_of_the_encoder_along_the_data_path():
    model = small_model().double()
    s0 = torch.randn(2, 3, 5, dtype=torch.float64)
    a, b = torch.randn(2, 3, 5, dtype=torch.float64), torch.randn(2, 3, 5, dtype=torch.float64)

    def path(t: float) -> torch.Tensor:  # a smooth trajectory of features
        return s0 + a * np.sin(t) + b * t**2

    t, dt = 0.7, 1e-5
    s_dot = a * np.cos(t) + 2 * b * t
    fd = (model.encode(path(t + dt), s0) - model.encode(path(t - dt), s0)) / (2 * dt)
    for mode in ("autograd", "finite_difference"):
        _, z_dot = latent_velocity(model, path(t), s_dot, s0, LossConfig(jvp=mode, fd_step=1e-6))
        torch.testing.assert_close(z_dot, fd, atol=1e-6, rtol=1e-5)


def batch_for(model: PTFlow, b: int = 4) -> Sample:
    n, c = model.config.tokens
    x = [torch.randn(b, n, c) for _ in range(4)]
    return Sample(*x, torch.rand(b), frame_tau=torch.full((b,), 0.02))


@pytest.mark.parametrize("jvp", ["autograd", "finite_difference"])
def test_stop_gradient_blocks_the_gradient_of_the_target(jvp):
    """With v_θ's output fixed at zero, the velocity loss reaches the encoder only through the
    target: stop-gradient must leave the encoder without gradient, and without it there is one."""
    model = small_model()
    torch.nn.init.zeros_(model.velocity.fc3.weight)
    torch.nn.init.zeros_(model.velocity.fc3.bias)
    batch = batch_for(model)
    grads = {}
    for stop in (True, False):
        model.zero_grad()
        loss, _ = ptflow_loss(model, batch, LossConfig(rec_weight=0.0, stop_gradient=stop, jvp=jvp))
        loss.backward()
        grads[stop] = sum(float(p.grad.abs().sum()) for p in model.encoder.parameters() if p.grad is not None)
    assert grads[True] == 0.0
    assert grads[False] > 0.0


def test_normalised_velocity_loss_is_the_unexplained_share_of_the_target():
    """A field that predicts nothing leaves all of the target unexplained: the normalised
    velocity loss is then 1 however fast the features move, the plain one grows with ṡ²."""
    model = small_model()
    torch.nn.init.zeros_(model.velocity.fc3.weight)
    torch.nn.init.zeros_(model.velocity.fc3.bias)
    batch = batch_for(model)
    plain, scaled = [], []
    for speed in (1.0, 10.0):
        fast = Sample(batch.s_0, batch.s_t, speed * batch.s_dot, batch.goal, batch.tau, frame_tau=batch.frame_tau)
        plain.append(ptflow_loss(model, fast, LossConfig(rec_weight=0.0))[1]["velocity"])
        scaled.append(ptflow_loss(model, fast, LossConfig(rec_weight=0.0, normalise_velocity=True))[1]["velocity"])
    assert scaled == pytest.approx([1.0, 1.0], rel=1e-5)
    assert plain[1] == pytest.approx(100 * plain[0], rel=1e-4)


def test_latent_is_normalised_and_shapes_hold():
    model = small_model(latent_tokens=2)
    batch = batch_for(model, 5)
    z = model.encode(batch.s_t, batch.s_0)
    assert z.shape == (5, 2, 16) and z.dtype == torch.float32
    torch.testing.assert_close(z.mean(-1), torch.zeros(5, 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.var(-1, unbiased=False), torch.ones(5, 2), atol=1e-3, rtol=0)
    assert model.decode(z, batch.s_0).shape == (5, 3, 5)
    assert model.velocity(z, batch.tau, z, z).shape == (5, 2, 16)


def test_bad_inputs_raise_typed_errors():
    model = small_model()
    batch = batch_for(model)
    with pytest.raises(UsageError, match=r"s_t must be feature tokens \(B, 3, 5\), got shape \(4, 3, 4\)"):
        ptflow_loss(model, Sample(batch.s_0, batch.s_t[..., :4], batch.s_dot, batch.goal, batch.tau), LossConfig())
    with pytest.raises(UsageError, match="frame length"):
        ptflow_loss(model, Sample(batch.s_0, batch.s_t, batch.s_dot, batch.goal, batch.tau), LossConfig())
    with pytest.raises(UsageError, match="velocity_units"):
        LossConfig(velocity_units="seconds")
    bad = batch.s_0.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(UsageError, match="s_0 holds NaN"):
        ptflow_loss(model, Sample(bad, batch.s_t, batch.s_dot, batch.goal, batch.tau), LossConfig())
    bad[0, 0, 0], bad[1, 0, 0] = float("inf"), float("-inf")  # their sum is NaN, each alone infinite
    with pytest.raises(UsageError, match="goal holds NaN or inf"):
        model.check_tokens(bad, "goal")
    huge = torch.full_like(batch.s_0, 3e38)  # finite, though their float32 sum overflows
    model.check_tokens(huge, "goal")
    with pytest.raises(UsageError, match="jvp must be one of"):
        LossConfig(jvp="reverse")
    with pytest.raises(UsageError, match="divisible by heads"):
        ModelConfig(tokens=(1, 4), latent_dim=10, heads=4)


def test_inside_share_keeps_targets_inside_their_episode_and_every_horizon_covered():
    states = np.zeros((80, 1, 1), dtype=np.float32)
    states[:, 0, 0] = np.arange(80)
    stamps = [np.arange(80) * 0.05]
    frames = {}
    for share in (0.0, 1.0):
        sampler = TargetSampler([states], stamps, horizon_s=2.5, tau_max=1.5, windows=2000, inside_share=share)
        batch = sampler.sample(np.random.default_rng(0), 1)
        frames[share] = (batch.s_0[:, 0, 0] + (batch.tau / 0.02).round()).numpy()  # the target's frame
        assert (batch.tau / 0.02).round().max() == 75  # offsets still reach τ_max = 1.5 (75 frames)
    assert np.mean(frames[0.0] > 79) > 0.3  # the uniform default: many targets on the held last frame
    assert np.all(frames[1.0] <= 79)
    with pytest.raises(UsageError, match="inside_share"):
        TargetSampler([states], stamps, inside_share=1.5)


def test_drawn_look_ahead_spans_one_to_ahead_frames():
    states = np.zeros((200, 1, 1), dtype=np.float32)
    states[:, 0, 0] = np.arange(200)
    sampler = TargetSampler([states], [np.arange(200) * 0.05], horizon_s=2.5, tau_max=0.5, windows=500)
    fixed = sampler.sample(np.random.default_rng(0), 1, ahead=4)
    drawn = sampler.sample(np.random.default_rng(0), 1, ahead=4, draw_ahead=True)
    inside, kept = drawn.s_ahead[:, 0, 0] < 199, fixed.s_ahead[:, 0, 0] < 199  # not held at the last frame
    assert set((fixed.s_ahead - fixed.s_t)[kept, 0, 0].tolist()) == {4.0}
    assert set((drawn.s_ahead - drawn.s_t)[inside, 0, 0].tolist()) == {1.0, 2.0, 3.0, 4.0}
    assert LossConfig(objective="consistency").frames_ahead() == (4, True)
    assert LossConfig(objective="consistency_latent").frames_ahead() == (4, False)
    assert LossConfig(objective="discrete").frames_ahead() == (1, False)


def ahead_batch(model: PTFlow, b: int = 4) -> Sample:
    base = batch_for(model, b)
    return Sample(base.s_0, base.s_t, base.s_dot, base.goal, base.tau, torch.randn_like(base.s_t), base.tau + 0.04,
                  base.frame_tau)  # fmt: skip


def test_the_papers_consistency_loss_trains_only_the_decoded_prediction():
    """L = ‖g_dyn(z_t + ∫v; s_0) − s_{t+k}‖², in place of both L_rec and L_v: its value is that
    error and nothing else (the reconstruction is watched, not trained)."""
    from odeplan.ptflow.loss import TABLEAUS, _rk4_batched, objective_loss, objective_parts

    model = small_model()
    batch = ahead_batch(model)
    loss, terms = objective_loss(model, batch, LossConfig(objective="consistency"))
    with torch.no_grad():
        z_t, z_0 = model.encode(batch.s_t, batch.s_0), model.encode(batch.s_0, batch.s_0)
        c = model.encode_goal(batch.goal, batch.s_0)
        h = (batch.tau_ahead - batch.tau).view(-1, 1)
        z = _rk4_batched(model.field(z_0, c), z_t.flatten(1), batch.tau, h, TABLEAUS["rk4"]).view_as(z_t)
        expected = torch.nn.functional.mse_loss(model.decode(z, batch.s_0), batch.s_ahead)
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-5)
    assert set(objective_parts(model, batch, LossConfig(objective="consistency"))[0]) == {"velocity"}
    assert terms["rec"] > 0 and terms["velocity"] == pytest.approx(float(expected), rel=1e-5)  # rec: watched only


def test_the_papers_next_step_predictor_ignores_z0_and_the_residual_one_uses_it():
    from odeplan.ptflow.loss import next_latent

    model = small_model()
    z, c = torch.randn(3, 1, 16), torch.randn(3, 1, 16)
    z0a, z0b = torch.randn(3, 1, 16), torch.randn(3, 1, 16)
    with torch.no_grad():
        torch.testing.assert_close(next_latent(model, z, z0a, c, "discrete"), next_latent(model, z, z0b, c, "discrete"))
        residual = next_latent(model, z, z0a, c, "discrete_residual")
        assert not torch.allclose(residual, next_latent(model, z, z0b, c, "discrete_residual"))
        torch.testing.assert_close(residual - z, model.velocity(z, torch.zeros(3), z0a, c))
    with pytest.raises(UsageError, match="discrete objectives"):
        next_latent(model, z, z0a, c, "first_order")


def test_time_embedding_stays_below_the_frames_nyquist_limit():
    from odeplan.train import size_preset

    for frame_tau in (0.02, 0.06):  # 20 Hz frames, and every third of them, over 2.5 s
        config = size_preset("ci").model_config((1, 4), frame_tau=frame_tau)
        top = float(PTFlow(config).velocity.film1.freqs.max())
        assert top == pytest.approx(0.5 * np.pi / frame_tau, rel=1e-5) and top < np.pi / frame_tau
    with pytest.raises(UsageError, match="time_frequency_max"):
        ModelConfig(tokens=(1, 4), time_frequency_max=1.0)


def test_encoder_gradient_shares_measure_each_term():
    from odeplan.ptflow.loss import encoder_gradient_shares

    model = small_model()
    batch = batch_for(model)
    shares = encoder_gradient_shares(model, batch, LossConfig())
    assert shares["grad_rec_encoder"] > 0 and shares["grad_velocity_encoder"] > 0
    half = encoder_gradient_shares(model, batch, LossConfig(velocity_weight=0.5))
    assert half["grad_velocity_encoder"] == pytest.approx(0.5 * shares["grad_velocity_encoder"], rel=1e-4)
    assert encoder_gradient_shares(model, batch, LossConfig(rec_weight=0.0))["grad_rec_encoder"] == 0.0


def test_frame_units_weigh_the_velocity_loss_by_the_square_of_each_samples_frame():
    """L_v in frame units is the τ-unit loss times Δτ², sample by sample: a file at another
    frame rate weighs its samples by its own frame length."""
    model = small_model()
    batch = batch_for(model, 6)
    tau_units = ptflow_loss(model, batch, LossConfig(rec_weight=0.0, velocity_units="tau"))[1]["velocity"]
    frame = ptflow_loss(model, batch, LossConfig(rec_weight=0.0))[1]["velocity"]
    assert frame == pytest.approx(0.02**2 * tau_units, rel=1e-5)
    mixed = Sample(batch.s_0, batch.s_t, batch.s_dot, batch.goal, batch.tau,
                   frame_tau=torch.tensor([0.02, 0.02, 0.02, 0.06, 0.06, 0.06]))  # fmt: skip
    first, second = (Sample(*(getattr(mixed, f)[sl] for f in ("s_0", "s_t", "s_dot", "goal", "tau")),
                            frame_tau=mixed.frame_tau[sl]) for sl in (slice(0, 3), slice(3, 6)))  # fmt: skip
    parts = [ptflow_loss(model, x, LossConfig(rec_weight=0.0, velocity_units="tau"))[1]["velocity"]
             for x in (first, second)]  # fmt: skip
    whole = ptflow_loss(model, mixed, LossConfig(rec_weight=0.0))[1]["velocity"]
    assert whole == pytest.approx((0.02**2 * parts[0] + 0.06**2 * parts[1]) / 2, rel=1e-5)


def test_the_start_of_a_plan_encodes_state_and_goal_in_one_pass_unless_the_goal_has_its_own_encoder():
    model = small_model()
    s, goal = torch.randn(4, *model.config.tokens), torch.randn(4, *model.config.tokens)
    calls = []
    model.encoder.register_forward_hook(lambda *_: calls.append(1))
    with torch.inference_mode():
        z_0, c = model.encode_start(s, goal)
        assert len(calls) == 1
        assert torch.allclose(z_0, model.encode(s, s), atol=1e-6)
        assert torch.allclose(c, model.encode_goal(goal, s), atol=1e-6)

    class Instructed(PTFlow):  # a goal that is not a state (a language instruction, say)
        def encode_goal(self, goal: torch.Tensor, s_0: torch.Tensor) -> torch.Tensor:
            return torch.zeros_like(self.encode(s_0, s_0))

    other = Instructed(model.config)
    with torch.inference_mode():
        assert torch.equal(other.encode_start(s, goal)[1], torch.zeros(4, *other.encode(s, s).shape[1:]))


def test_rollout_term_adds_the_integrated_latent_match_to_pt_flow():
    """λ_roll > 0 keeps PT-Flow's two terms as they are and adds the latent error of one RK4
    step over the look-ahead: the same quantity the latent-consistency variant trains."""
    from odeplan.ptflow.loss import objective_loss, objective_parts

    model = small_model()
    batch = ahead_batch(model)
    plain, _ = objective_parts(model, batch, LossConfig())
    parts, _ = objective_parts(model, batch, LossConfig(rollout_weight=0.5))
    latent, _ = objective_parts(model, batch, LossConfig(objective="consistency_latent"))
    assert set(parts) == {"rec", "velocity", "rollout"} and set(plain) == {"rec", "velocity"}
    for name in ("rec", "velocity"):
        assert float(parts[name].detach()) == pytest.approx(float(plain[name].detach()), rel=1e-6)
    assert float(parts["rollout"].detach()) == pytest.approx(float(latent["velocity"].detach()), rel=1e-5)
    loss, terms = objective_loss(model, batch, LossConfig(rollout_weight=0.5))
    assert float(loss.detach()) == pytest.approx(terms["rec"] + terms["velocity"] + 0.5 * terms["rollout"], rel=1e-5)
    assert LossConfig(rollout_weight=0.5).frames_ahead() == (4, False) and LossConfig().frames_ahead() == (0, False)
    loss.backward()
    assert model.velocity.fc1.weight.grad.abs().sum() > 0
    with pytest.raises(UsageError, match="rollout_weight"):
        LossConfig(objective="consistency", rollout_weight=1.0)
    with pytest.raises(UsageError, match="rollout_weight"):
        LossConfig(rollout_weight=-1.0)
    with pytest.raises(UsageError, match="ahead > 0"):
        objective_parts(model, batch_for(model, 4), LossConfig(rollout_weight=1.0))


def test_reconstruction_on_both_sides_draws_the_frame_as_far_before_the_anchor_and_trains_on_it():
    """rec_both_sides adds L_rec on s_before, the frame as far before s_0 as s_t is after it
    (held at the first frame), and leaves PT-Flow's two terms as they are."""
    from odeplan.ptflow.loss import objective_loss, objective_parts

    ramp = np.arange(60, dtype=np.float32)[:, None, None].repeat(3, axis=2)  # frame index in every feature
    sampler = TargetSampler([ramp], [np.arange(60) * 0.05], windows=64)
    batch = sampler.sample(np.random.default_rng(0), 2, before=True)
    after = batch.s_t[:, 0, 0] - batch.s_0[:, 0, 0]
    expected = torch.clamp(batch.s_0[:, 0, 0] - after, min=0.0)
    inside = batch.s_t[:, 0, 0] < 59  # targets held at the last frame have a shorter span than their offset
    assert torch.equal(batch.s_before[inside, 0, 0], expected[inside]) and (expected[inside] == 0).any()
    assert sampler.sample(np.random.default_rng(0), 2).s_before is None
    model = small_model()
    batch = batch_for(model)
    batch.s_before = torch.randn_like(batch.s_0)
    plain, _ = objective_parts(model, batch, LossConfig())
    parts, _ = objective_parts(model, batch, LossConfig(rec_both_sides=True))
    assert set(parts) == {"rec", "velocity", "rec_before"}
    assert float(parts["rec"].detach()) == pytest.approx(float(plain["rec"].detach()), rel=1e-6)
    rebuilt = model.decode(model.encode(batch.s_before, batch.s_0), batch.s_0).detach()
    assert float(parts["rec_before"].detach()) == pytest.approx(float(((rebuilt - batch.s_before) ** 2).mean()))
    loss, terms = objective_loss(model, batch, LossConfig(rec_both_sides=True, rec_weight=2.0))
    assert float(loss.detach()) == pytest.approx(2 * terms["rec"] + terms["velocity"] + 2 * terms["rec_before"])
    with pytest.raises(UsageError, match="rec_both_sides"):
        LossConfig(objective="consistency_latent", rec_both_sides=True)
    with pytest.raises(UsageError, match="before=True"):
        objective_parts(model, batch_for(model), LossConfig(rec_both_sides=True))


def test_recorded_goals_condition_every_sample_of_their_episode_in_place_of_its_last_frame():
    """An episode pushed off course ends away from the goal it was given; with ``goals`` each
    of its samples is conditioned on that goal, and the targets stay the episode's own."""
    t = np.arange(40) * 0.05
    episodes = [np.full((40, 1, 2), 10.0 * k, dtype=np.float32) + t[:, None, None] for k in range(3)]
    goals = [np.array([[100.0 * k, -1.0]], dtype=np.float32) for k in range(3)]
    hindsight = TargetSampler(episodes, [t] * 3, windows=8)
    recorded = TargetSampler(episodes, [t] * 3, windows=8, goals=goals)
    a, b = hindsight.sample(np.random.default_rng(2), 12), recorded.sample(np.random.default_rng(2), 12)
    for name in ("s_0", "s_t", "s_dot", "tau"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name))
    episode = (b.s_0[:, 0, 0] / 10).floor()  # episode k's frames lie in [10 k, 10 k + 2)
    torch.testing.assert_close(b.goal[:, 0, 0], 100.0 * episode)
    assert torch.all(b.goal[:, 0, 1] == -1.0)
    torch.testing.assert_close(a.goal[:, 0, 0], 10.0 * episode + float(t[-1]))  # without: the last frame
    with pytest.raises(UsageError, match="one token array per episode"):
        TargetSampler(episodes, [t] * 3, goals=goals[:2])
    with pytest.raises(UsageError, match="one token array per episode"):
        TargetSampler(episodes, [t] * 3, goals=[np.zeros((1, 3))] * 3)


def test_a_goal_keeps_only_its_goal_dims_in_every_encoding_of_it():
    """``goal_dims``: the goal condition c sees the kept channels and nothing of the others
    (set to 0, the demonstrations' mean for a state backbone), in the planner's one-pass
    encoding as in the loss's; the start state itself is never masked."""
    model = small_model(tokens=(1, 5), goal_dims=(3, 4))
    s, goal = torch.randn(2, 1, 5), torch.randn(2, 1, 5)
    arm_moved, object_moved = goal.clone(), goal.clone()
    arm_moved[..., :3] += 1.0
    object_moved[..., 3] += 1.0
    with torch.inference_mode():
        c = model.encode_goal(goal, s)
        assert torch.equal(model.encode_goal(arm_moved, s), c)
        assert not torch.allclose(model.encode_goal(object_moved, s), c, atol=1e-3)
        z_0, c_start = model.encode_start(s, goal)
        assert torch.allclose(c_start, c, atol=1e-6) and torch.allclose(z_0, model.encode(s, s), atol=1e-6)
        assert not torch.allclose(model.encode(arm_moved, s), model.encode(goal, s), atol=1e-3)
    assert "goal_keep" not in model.state_dict()  # fixed by the config: checkpoints are unchanged
    for bad in ((), (5,), (1, 1), (-1,)):
        with pytest.raises(UsageError, match="goal_dims"):
            small_model(tokens=(1, 5), goal_dims=bad)
