"""The world-model scores count what they claim: frames inside episodes, the same frames for
every interpolator, backward steps of Δτ = 0.05, RankMe on planned latents, per-group errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan.backbones.state import StateBackbone
from odeplan.evaluate import backward_error, interpolation_errors, planned_ranks, prediction_errors
from odeplan.ptflow import ModelConfig, PTFlow
from odeplan.world import ODEWorld

FRAME_S, HORIZON_S = 0.05, 2.5  # 20 Hz frames, τ-frames of 0.02


def ramp_episodes(n: int = 4, t: int = 80) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two features that grow by 1 and by 0.5 per frame: linear extrapolation and linear
    interpolation are exact on them wherever the frames exist."""
    frames = np.arange(t, dtype=np.float32)
    episode = np.stack([frames, 0.5 * frames], axis=-1)[:, None, :]
    return [episode.copy() for _ in range(n)], [np.arange(t) * FRAME_S for _ in range(n)]


def small_world(frame_tau: float = FRAME_S / HORIZON_S) -> ODEWorld:
    torch.manual_seed(0)
    model = PTFlow(ModelConfig(tokens=(1, 2), latent_dim=8, heads=2, depth=1, velocity_hidden=16))
    backbone = StateBackbone(("a", "b"), np.zeros(2), np.ones(2), sizes=(1, 1))
    return ODEWorld(model.eval(), backbone, HORIZON_S, frame_tau=frame_tau)


def test_inside_scores_leave_out_the_held_goal_frames():
    episodes, stamps = ramp_episodes()
    world = small_world()
    groups = world.backbone.groups()
    assert groups == {"a": slice(0, 1), "b": slice(1, 2)}
    errors = prediction_errors(world, episodes, stamps, horizons=(16, 64), groups=groups)
    # the ramp goes on inside the episode: extrapolation is exact there, and copying is k frames short
    assert errors["linear_64"] == 0.0 and errors["linear_16"] == 0.0
    np.testing.assert_allclose(errors["copy_16/a"], 16.0**2)
    np.testing.assert_allclose(errors["copy_16/b"], 8.0**2)
    np.testing.assert_allclose(errors["copy_16"], (16.0**2 + 8.0**2) / 2)
    # past the end the target is held at the goal: extrapolation is wrong, copying the goal right
    assert errors["linear_64_all"] > 100
    assert errors["past_end_share_64"] > 0.6 and errors["past_end_share_16"] < 0.4
    assert errors["goal_64_all"] < errors["goal_64"]
    assert errors["samples_64"] == 4 * 15  # every anchor 1…15 has its 64th frame in an 80-frame episode
    drawn = prediction_errors(world, episodes, stamps, horizons=(16, 64), anchors_per_episode=8)
    assert drawn["samples_64"] == 4 * 8 and drawn["linear_64"] == 0.0


def test_every_episode_weighs_the_same_however_many_anchors_it_has():
    """A short ramp and a long one twice as steep: copying is 64 frames short on both, four
    times as costly on the steep one, and the score is the mean of the two episodes' errors
    (not pulled towards the long one's 135 anchors against the short one's 15)."""
    (short,), (short_ts,) = ramp_episodes(n=1, t=80)
    (long,), (long_ts,) = ramp_episodes(n=1, t=200)
    errors = prediction_errors(small_world(), [short, 2 * long], [short_ts, long_ts], horizons=(64,))
    per_short = (64.0**2 + 32.0**2) / 2
    np.testing.assert_allclose(errors["copy_64"], (per_short + 4 * per_short) / 2)
    assert errors["samples_64"] == 15 + 135


def test_episodes_too_short_for_a_horizon_are_left_out_of_it():
    episodes, stamps = ramp_episodes(n=2, t=40)
    errors = prediction_errors(small_world(), episodes, stamps, horizons=(16, 64))
    assert "model_64" not in errors and "model_64_all" in errors and errors["samples_16"] == 2 * 23


def test_interpolators_get_the_same_two_frames(monkeypatch):
    """A model that predicts the ramp exactly, forward from a and backward from a + 3, is
    exact on the skipped frames; so is linear interpolation; holding a is not."""
    episodes, _ = ramp_episodes(n=2, t=30)
    world = small_world(frame_tau=3 * FRAME_S / HORIZON_S)  # trained on every third frame
    fine_tau = FRAME_S / HORIZON_S

    def exact(s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        steps = (taus / fine_tau).view(-1, 1, 1, 1)
        return s_0.unsqueeze(0) + steps * torch.tensor([1.0, 0.5])

    monkeypatch.setattr(world, "predict", exact)
    errors = interpolation_errors(world, episodes)
    assert errors["interp_mse"] < 1e-9 and errors["interp_forward_mse"] < 1e-9
    assert errors["linear_interp_mse"] == 0.0
    np.testing.assert_allclose(errors["hold_interp_mse"], (1.25 + 5.0) / 2 / 2)  # k = 1, 2 on both features


def test_the_pinned_paths_keep_the_models_bend_and_drop_its_misses(monkeypatch):
    """A motion that bends (x = t², in frames) and a model that knows the bend but starts off
    by a constant and drifts at a constant rate: its paths alone miss the skipped frames, linear
    interpolation misses the bend (by 2 at both skipped frames), the paths pinned to the two
    observed frames are exact; a model whose paths are straight lines gives linear
    interpolation back."""
    t = np.arange(30, dtype=np.float32)
    episodes = [np.stack([t**2, t], axis=-1)[:, None, :] for _ in range(2)]
    world = small_world(frame_tau=3 * FRAME_S / HORIZON_S)
    fine_tau = FRAME_S / HORIZON_S

    def bent(s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        k = (taus / fine_tau).view(-1, 1, 1, 1)
        x0, t0 = s_0[..., 0:1], s_0[..., 1:2]
        x = x0 + (2 * t0 * k + k**2) + 3.0 + 0.5 * k  # (t0 + k)² − t0², offset by 3, drifting 0.5 a frame
        return torch.cat([x.expand(-1, *x0.shape), (t0 + k).expand(-1, *t0.shape)], dim=-1)

    monkeypatch.setattr(world, "predict", bent)
    errors = interpolation_errors(world, episodes, groups={"x": slice(0, 1), "t": slice(1, 2)})
    np.testing.assert_allclose(errors["linear_interp_mse"], 2.0**2 / 2)  # the bend, on one of two features
    np.testing.assert_allclose([errors["linear_interp_mse/x"], errors["linear_interp_mse/t"]], [4.0, 0.0])
    assert errors["interp_forward_mse"] > 1.0 and errors["interp_mse"] > 1.0
    assert errors["interp_bridge_mse"] < 1e-6 and errors["interp_bridge_forward_mse"] < 1e-6

    def straight(s_0: torch.Tensor, goal: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
        k = (taus / fine_tau).view(-1, 1, 1, 1)
        return s_0.unsqueeze(0) + k * torch.tensor([5.0, -2.0])

    monkeypatch.setattr(world, "predict", straight)
    errors = interpolation_errors(world, episodes)
    np.testing.assert_allclose(errors["interp_bridge_mse"], errors["linear_interp_mse"], rtol=1e-5)


def test_backward_prediction_steps_by_0_05_and_lands_on_the_frame(monkeypatch):
    episodes, stamps = ramp_episodes(n=1, t=40)
    world = small_world()
    calls = []
    receding = world.receding

    def spy(s_0, goal, steps, dtau=0.05, backward=False):
        calls.append((steps, round(dtau, 9), backward))
        return receding(s_0, goal, steps, dtau, backward)

    monkeypatch.setattr(world, "receding", spy)
    result = backward_error(world, episodes, stamps, back=16)
    assert calls == [(6, 0.05, True), (1, 0.02, True)]  # 16 frames = 0.32 τ = 6 × 0.05 + 0.02
    np.testing.assert_allclose(result["backward_copy_16"], (16.0**2 + 8.0**2) / 2)
    calls.clear()
    backward_error(world, episodes, stamps, back=10)
    assert calls == [(4, 0.05, True)]  # 0.2 τ: whole steps only


def test_planned_ranks_are_computed_per_horizon_on_planned_latents():
    episodes, stamps = ramp_episodes()
    world = small_world()
    ranks = planned_ranks(world, episodes, stamps, horizons=(1, 4, 16), samples=200)
    assert set(ranks) == {"planned_rank_1", "planned_rank_4", "planned_rank_16"}
    assert all(1.0 <= r <= 8.0 for r in ranks.values())  # at most the latent's 8 dimensions


def test_state_backbone_records_each_keys_width():
    obs = [{"q": np.zeros((5, 3)) + np.arange(5)[:, None], "g": np.ones((5, 2))}]
    backbone = StateBackbone.fit(obs, keys=("q", "g"))
    assert backbone.groups() == {"q": slice(0, 3), "g": slice(3, 5)}
    again = StateBackbone.from_state_dict(backbone.state_dict())
    assert again.groups() == backbone.groups()
    older = {k: v for k, v in backbone.state_dict().items() if k != "sizes"}  # saved before widths were kept
    assert StateBackbone.from_state_dict(older).groups() == {}
    with pytest.raises(ValueError, match="one width per key"):
        StateBackbone(("q", "g"), np.zeros(5), np.ones(5), sizes=(3, 3))


def test_held_out_episodes_do_not_shape_the_normalisation(tmp_path):
    """The bench normalises with the training split's statistics: test episodes far off
    the training ones change neither the mean nor the std."""
    from odeplan.backbones.state import state_episodes
    from odeplan.bench_world import split_cuts
    from odeplan.data import Episode
    from odeplan.episode_writer import EpisodeWriter

    path = tmp_path / "demo.hdf5"
    writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": 20.0}, {"language_instruction": "x"})
    for seed in range(10):
        level = 100.0 if seed >= split_cuts(10)["train"].stop else float(seed)  # held-out episodes far away
        q = np.full((6, 2), level) + np.arange(6)[:, None]
        writer.add(Episode(obs={"q": q}, actions=np.zeros((6, 1)), rewards=np.zeros(6), dones=np.zeros(6),
                           timestamps=np.arange(6) * 0.05, states=q, goal={"q": q[-1]}, seed=seed,
                           success=True))  # fmt: skip
    writer.close()
    train = split_cuts(10)["train"]
    fitted, tokens, _, _ = state_episodes(path, keys=("q",), fit_first=lambda n: split_cuts(n)["train"].stop)
    train_q = np.concatenate([np.full((6, 2), float(s)) + np.arange(6)[:, None] for s in range(train.stop)])
    np.testing.assert_allclose(fitted.mean, train_q.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(fitted.std, train_q.std(axis=0), rtol=1e-6)
    assert len(tokens) == 10 and tokens[-1].mean() > 10  # the far test episodes still read, in those units
    assert len(state_episodes(path, keys=("q",), limit=4)[1]) == 4
    with pytest.raises(ValueError, match="fit_first"):
        state_episodes(path, keys=("q",), limit=4, fit_first=lambda n: n + 1)


def test_drift_profile_of_a_still_field_is_the_latent_change_and_it_explains_nothing_of_z_dot():
    """v ≡ 0 keeps z at z_0: its latent error at k is how far the encoding moves in k frames,
    it never leaves the LayerNorm sphere, and it explains none of ż (field_fit 1)."""
    from odeplan.evaluate import drift_profile

    episodes, stamps = ramp_episodes(n=3, t=90)
    world = small_world()
    torch.nn.init.zeros_(world.model.velocity.fc3.weight)
    torch.nn.init.zeros_(world.model.velocity.fc3.bias)
    out = drift_profile(world, episodes, stamps, horizons=(1, 16), anchors_per_episode=4)
    assert out["latent_norm_drift_1"] < 1e-3 and out["latent_norm_drift_16"] < 1e-3  # the LayerNorm's eps only
    assert out["field_fit"] == pytest.approx(1.0, rel=1e-6)
    rng = np.random.default_rng(0)
    expected, floors, held = [], [], []
    for states in episodes:
        anchors = rng.integers(1, states.shape[0] - 16, 4)
        with torch.inference_mode():
            s_0, target = torch.from_numpy(states[anchors]), torch.from_numpy(states[anchors + 16])
            move = world.model.encode(target, s_0) - world.model.encode(s_0, s_0)
            floors.append(float(((world.model.decode(world.model.encode(target, s_0), s_0) - target) ** 2).mean()))
            held.append(float(((world.model.decode(world.model.encode(s_0, s_0), s_0) - target) ** 2).mean()))
        expected.append(float((move**2).mean()))
        rng.integers(0, 17, 4)  # the draw of the frames the field is scored on
    assert out["latent_error_16"] == pytest.approx(np.mean(expected), rel=1e-4) and out["latent_error_16"] > 1e-6
    # the untrained autoencoder's own error 16 frames from the anchor, whatever the field does
    assert out["decode_floor_16"] == pytest.approx(np.mean(floors), rel=1e-4) and out["decode_floor_16"] > 1e-3
    # the still latent decoded is the anchor's own reconstruction, scored against the frame 16 on
    assert out["decoded_error_16"] == pytest.approx(np.mean(held), rel=1e-4)
    assert out["decoder_gain_16"] == pytest.approx(out["decoded_error_16"] / out["latent_error_16"])


def test_a_prediction_that_diverges_scores_inf_and_loses_every_comparison(monkeypatch):
    """The paper's discrete baseline overflowed 64 frames ahead on one PickPlace seed: its
    error was NaN, and NaN compares False both ways. It scores inf, as does the seeds' mean."""
    from odeplan import bench_world

    episodes, stamps = ramp_episodes()
    world = small_world()
    real = world.predict

    def overflowing(s_0, goal, taus):
        pred = real(s_0, goal, taus).clone()
        pred[taus > 0.5] = float("nan")  # past 25 frames the rollout has overflowed
        return pred

    monkeypatch.setattr(world, "predict", overflowing)
    errors = prediction_errors(world, episodes, stamps, horizons=(16, 64))
    assert np.isfinite(errors["model_16"]) and errors["model_64"] == np.inf
    assert np.isfinite(errors["copy_64"])  # the baselines are untouched
    seeds = bench_world.spread([0.7, errors["model_64"], 0.9])
    assert seeds["mean"] == np.inf and seeds["std"] == np.inf and seeds["min"] == 0.7
    scores = {"odeworld": {"model_64": bench_world.spread([0.5, 0.6])}, "discrete": {"model_64": seeds}}
    assert bench_world._beats(scores, "odeworld", "discrete", "model_64")["passed"] is True
