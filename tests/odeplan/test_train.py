"""Training: schedules, exact resumption, checkpoint versions, a bounded first-order target."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from odeplan.backbones.state import StateBackbone
from odeplan.checkpoint import CheckpointError
from odeplan.exceptions import UsageError
from odeplan.ptflow import LossConfig, ModelConfig
from odeplan.train import TrainConfig, Trainer, sampler_for, schedules
from odeplan.world import ODEWorld


def synthetic_episodes(n: int = 6, t: int = 40, seed: int = 0):
    """Smooth 4-D trajectories that settle at a random goal (a damped approach)."""
    rng = np.random.default_rng(seed)
    episodes, stamps = [], []
    for _ in range(n):
        start, goal = rng.normal(size=4), rng.normal(size=4)
        frames = np.arange(t)[:, None]
        x = goal + (start - goal) * np.exp(-frames / 10.0)
        episodes.append(x.astype(np.float32)[:, None, :])
        stamps.append(np.arange(t) * 0.05)
    return episodes, stamps


def make_trainer(tmp_path, steps=6, loss=None, **train) -> Trainer:
    episodes, stamps = synthetic_episodes()
    backbone = StateBackbone(("x",), np.zeros(4), np.ones(4))
    config = TrainConfig(**{"steps": steps, "batch_episodes": 4, "warmup": 2, "log_every": 1, "checkpoint_every": 1000,
                            **train})  # fmt: skip
    return Trainer(
        ModelConfig(tokens=(1, 4), latent_dim=16, heads=2, depth=1, velocity_hidden=32),
        loss or LossConfig(),
        config,
        backbone,
        sampler_for(config, episodes, stamps),
        tmp_path,
    )


def test_schedules_warm_up_then_decay_the_velocity_field_from_80_percent():
    world, velocity = schedules(TrainConfig(steps=100, warmup=10))
    assert world(0) == pytest.approx(0.1) and velocity(4) == pytest.approx(0.5)
    assert world(10) == pytest.approx(1.0) and world(55) == pytest.approx(0.5, abs=0.01) and world(100) < 1e-6
    assert all(velocity(s) == 1.0 for s in range(10, 81))
    assert velocity(90) == pytest.approx(0.5, abs=0.01) and velocity(100) < 1e-6


def test_resuming_from_a_checkpoint_is_exact(tmp_path):
    straight = make_trainer(tmp_path / "a")
    straight.run(progress=False)
    first = make_trainer(tmp_path / "b", steps=6)
    first.config = TrainConfig(steps=3, batch_episodes=4, warmup=2, log_every=1, checkpoint_every=1000)
    first.run(progress=False)
    resumed = make_trainer(tmp_path / "b")  # a new process: fresh objects, state from disk
    resumed.resume(tmp_path / "b" / "checkpoint")
    assert resumed.step == 3
    resumed.run(progress=False)
    for (name, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    rows = (tmp_path / "b" / "log.csv").read_text().splitlines()
    assert rows[0].startswith("step,loss,rec,velocity") and len(rows) == 1 + 6


def test_checkpoint_of_another_format_version_names_both(tmp_path):
    trainer = make_trainer(tmp_path, steps=3)
    trainer.run(progress=False)
    world = ODEWorld.load(tmp_path / "checkpoint")
    pred = world.predict(torch.zeros(2, 1, 4), torch.ones(2, 1, 4), torch.linspace(0, 0.5, 6))
    assert pred.shape == (6, 2, 1, 4) and torch.isfinite(pred).all()
    config_file = tmp_path / "checkpoint" / "config.json"
    config = json.loads(config_file.read_text())
    config["format_version"] = 7
    config_file.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="format version 7; this odeplan reads format version 1"):
        ODEWorld.load(tmp_path / "checkpoint")


def test_first_order_target_scale_stays_bounded_over_training(tmp_path):
    """E‖ż‖² / Var(z) must not run away as f_dyn trains. The LayerNorm bounds z, not ż: on these
    trajectories the ratio grows 1.5–30× over training depending on the seed (measured on
    seeds 0–3), so the test bounds its size, not its growth."""
    trainer = make_trainer(tmp_path, steps=300, lr=3e-3, tau_max=1.0, log_every=1000)  # offsets inside 2 s
    ratios = []
    while trainer.step < trainer.config.steps:
        ratios.append(trainer.train_step()["zdot_over_zvar"])
    late = np.median(ratios[-40:])
    assert late < 1.0 and max(ratios) < 1e3, (late, max(ratios))


def test_a_resume_after_a_hard_kill_logs_every_step_once(tmp_path):
    """A run killed (SIGKILL: no clean-up) at step 17, its last checkpoint at step 10 and its
    log already at 17: resumed, it trains 11…20 again and the log holds each step once."""
    import subprocess
    import sys
    from pathlib import Path

    script = f"""
import os, signal, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_train import make_trainer
trainer = make_trainer(__import__("pathlib").Path({str(tmp_path)!r}), steps=20, checkpoint_every=10)
step = trainer.train_step
def killed_at_17():
    if trainer.step == 17:
        os.kill(os.getpid(), signal.SIGKILL)
    return step()
trainer.train_step = killed_at_17
trainer.run(progress=False)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == -9, result.stderr[-2000:]
    logged = [int(r.split(",")[0]) for r in (tmp_path / "log.csv").read_text().splitlines()[1:]]
    assert logged[-1] == 17  # the log ran ahead of the checkpoint
    resumed = make_trainer(tmp_path, steps=20, checkpoint_every=10)
    resumed.resume(tmp_path / "checkpoint")
    assert resumed.step == 10
    resumed.run(progress=False)
    logged = [int(r.split(",")[0]) for r in (tmp_path / "log.csv").read_text().splitlines()[1:]]
    assert logged == list(range(1, 21))


def test_log_shows_how_the_two_terms_share_the_encoder_and_older_logs_keep_their_columns(tmp_path):
    import csv

    trainer = make_trainer(tmp_path, steps=4)
    trainer.run(progress=False)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 4 and all(float(r["grad_rec_encoder"]) > 0 and float(r["grad_velocity_encoder"]) > 0
                                  for r in rows)  # fmt: skip
    make_trainer(tmp_path / "rolled", steps=3, loss=LossConfig(rollout_weight=1.0)).run(progress=False)
    rows = list(csv.DictReader((tmp_path / "rolled" / "log.csv").open()))
    assert len(rows) == 3 and all(float(r["rollout"]) > 0 for r in rows)  # the third term is logged too
    make_trainer(tmp_path / "both", steps=3, loss=LossConfig(rec_both_sides=True)).run(progress=False)
    rows = list(csv.DictReader((tmp_path / "both" / "log.csv").open()))
    assert len(rows) == 3 and all(float(r["rec_before"]) > 0 for r in rows)
    older = tmp_path / "older"
    older.mkdir()
    (older / "log.csv").write_text("step,loss,rec,velocity\n")  # a log from before the gradient columns
    make_trainer(older, steps=3).run(progress=False)
    lines = (older / "log.csv").read_text().splitlines()
    assert lines[0] == "step,loss,rec,velocity" and len(lines) == 4 and all(len(x.split(",")) == 4 for x in lines)


def test_recorded_goals_are_read_from_the_file_and_named_by_the_training_config(tmp_path):
    """``odeplan train --goal recorded``: each episode's recorded goal in token units, its last
    frame where it has none; the config says which, and asks for goals exactly when recorded."""
    from odeplan.backbones.state import recorded_goals, state_episodes
    from odeplan.data import Episode
    from odeplan.episode_writer import EpisodeWriter

    path = tmp_path / "demo.hdf5"
    writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": 20.0}, {"language_instruction": "x"})
    for seed in range(3):
        q = np.arange(12.0).reshape(6, 2) + seed
        goal = {"q": np.array([50.0, 60.0])} if seed != 1 else {}
        writer.add(Episode(obs={"q": q}, actions=np.zeros((6, 1)), rewards=np.zeros(6), dones=np.zeros(6),
                           timestamps=np.arange(6) * 0.05, goal=goal, seed=seed, success=True))  # fmt: skip
    writer.close()
    backbone, tokens, stamps, _ = state_episodes(path, keys=("q",))
    goals = recorded_goals(path, backbone)
    assert [g.shape for g in goals] == [(1, 2)] * 3
    np.testing.assert_allclose(backbone.decode(torch.from_numpy(goals[0])), [50.0, 60.0], rtol=1e-6)
    np.testing.assert_allclose(goals[1], tokens[1][-1], rtol=1e-6)  # no goal recorded: its last frame
    config = TrainConfig(steps=10, warmup=0, goal="recorded")
    assert sampler_for(config, tokens, stamps, goals=goals).goals is not None
    with pytest.raises(UsageError, match="recorded"):
        sampler_for(config, tokens, stamps)
    with pytest.raises(UsageError, match="recorded"):
        sampler_for(TrainConfig(steps=10, warmup=0), tokens, stamps, goals=goals)
    with pytest.raises(UsageError, match="goal must be"):
        TrainConfig(steps=10, warmup=0, goal="first")


def test_goal_keys_become_the_goal_channels_of_the_saved_world_model(tmp_path):
    """``odeplan train --goal-keys object_state``: the channels of those keys, saved in the
    checkpoint's model config and read back, so the planner's goals lose the arm exactly as
    the training samples' did."""
    from odeplan.data import Episode
    from odeplan.episode_writer import EpisodeWriter
    from odeplan.train import train_world_model

    path = tmp_path / "demo.hdf5"
    writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": 20.0}, {"language_instruction": "x"})
    rng = np.random.default_rng(0)
    for seed in range(10):
        obs = {"joint_states": rng.normal(size=(20, 3)), "object_state": rng.normal(size=(20, 2))}
        writer.add(Episode(obs=obs, actions=np.zeros((20, 1)), rewards=np.zeros(20), dones=np.zeros(20),
                           timestamps=np.arange(20) * 0.05, seed=seed, success=True))  # fmt: skip
    writer.close()
    keys = ("joint_states", "object_state")
    backbone = StateBackbone.fit([{"joint_states": np.ones((2, 3)), "object_state": np.ones((2, 2))}], keys)
    assert backbone.channels(("object_state",)) == (3, 4) and backbone.channels(keys) == (0, 1, 2, 3, 4)
    with pytest.raises(UsageError, match="ee_pos"):
        backbone.channels(("ee_pos",))
    train_world_model(path, tmp_path / "wm", size="ci", steps=4, state_keys=keys, goal_keys=("object_state",),
                      progress=False)  # fmt: skip
    world = ODEWorld.load(tmp_path / "wm" / "checkpoint")
    assert world.model.config.goal_dims == (3, 4)
    assert world.model.goal_keep.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]
    with pytest.raises(UsageError, match="goal keys"):
        train_world_model(path, tmp_path / "px", obs="pixels", goal_keys=("object_state",), progress=False)
