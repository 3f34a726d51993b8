"""A user's own demonstration files train unchanged: robomimic's and LIBERO's key names.

The files are written here in each project's own layout (robomimic: ``robot0_*`` keys,
``object``, ``agentview_image``, 7-D delta actions, no timestamps, no goals; LIBERO: ``joint_states``,
``gripper_states``, ``ee_pos``, ``agentview_rgb``, no ``object_state``), then go through
``odeplan train`` / ``train-idm`` with ``--state-keys`` / ``--image-key`` only, and plan.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from odeplan.cli import main
from odeplan.data import EpisodeReader
from odeplan.exceptions import UsageError
from odeplan.planner import Planner


def _write(path: Path, episodes: list[dict[str, np.ndarray]], env_args: dict, problem_info: dict | None = None) -> Path:
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for i, ep in enumerate(episodes):
            demo = data.create_group(f"demo_{i}")
            obs = demo.create_group("obs")
            for key, value in ep.items():
                if key != "actions":
                    obs.create_dataset(key, data=value)
            demo.create_dataset("actions", data=ep["actions"])
            t = len(ep["actions"])
            demo.create_dataset("rewards", data=np.r_[np.zeros(t - 1), 1.0])
            demo.create_dataset("dones", data=np.r_[np.zeros(t - 1), 1].astype(np.uint8))
            demo.attrs["num_samples"] = t
            total += t
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["total"] = total
        if problem_info is not None:
            data.attrs["problem_info"] = json.dumps(problem_info)
    return path


def _motion(rng: np.random.Generator, t: int, dim: int) -> np.ndarray:
    """A smooth approach from a random start to a random goal, (t, dim)."""
    start, goal = rng.normal(size=dim), rng.normal(size=dim)
    return (goal + (start - goal) * np.exp(-np.arange(t)[:, None] / 8.0)).astype(np.float64)


def _frames(rng: np.random.Generator, t: int, size: int) -> np.ndarray:
    """A bright square sliding over a dark background, (t, size, size, 3) uint8."""
    frames = np.full((t, size, size, 3), 30, np.uint8)
    x0 = rng.integers(0, size // 2)
    for k in range(t):
        x = x0 + k * (size // 2) // t
        frames[k, size // 3 : size // 3 + 6, x : x + 6] = (220, 180, 40)
    return frames


def robomimic_file(path: Path, n: int = 8, t: int = 30, size: int = 16) -> Path:
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(n):
        q = _motion(rng, t, 7)
        episodes.append({
            "robot0_joint_pos": q, "robot0_eef_pos": _motion(rng, t, 3), "robot0_gripper_qpos": _motion(rng, t, 2),
            "object": _motion(rng, t, 10), "agentview_image": _frames(rng, t, size),
            "actions": np.clip(np.diff(q, axis=0, append=q[-1:]), -1, 1)[:, :7],
        })  # fmt: skip
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20, "robots": ["Panda"]}}
    return _write(path, episodes, env_args)


def libero_file(path: Path, n: int = 8, t: int = 30) -> Path:
    rng = np.random.default_rng(1)
    episodes = []
    for _ in range(n):
        q = _motion(rng, t, 7)
        episodes.append({
            "joint_states": q, "gripper_states": _motion(rng, t, 2), "ee_pos": _motion(rng, t, 3),
            "ee_ori": _motion(rng, t, 3), "agentview_rgb": _frames(rng, t, 16),
            "actions": np.concatenate([np.diff(q, axis=0, append=q[-1:])[:, :6], np.ones((t, 1))], axis=1),
        })  # fmt: skip
    env_args = {"type": 1, "env_name": "Libero_Tabletop_Manipulation", "bddl_file": "put_the_bowl_on_the_plate.bddl",
                "env_kwargs": {"control_freq": 20}}  # fmt: skip
    return _write(path, episodes, env_args, {"language_instruction": "put the bowl on the plate"})


def _plan_first_frame(world: Path, head: Path, data: Path) -> np.ndarray:
    planner = Planner.load(world, head)
    episode = EpisodeReader(data).episode(0)
    planner.reset({k: v[-1] for k, v in episode.obs.items()})
    plan = planner.step({k: v[0] for k, v in episode.obs.items()}, 0.0)
    return np.asarray(plan.targets)


def _train(data: Path, out: Path, train: list[str], idm: list[str], mode: str = "velocity") -> tuple[Path, Path]:
    assert main(["train", "--data", str(data), "--out", str(out / "wm"), "--size", "ci", "--steps", "10",
                 "--quiet", *train]) == 0  # fmt: skip
    world = out / "wm" / "checkpoint"
    assert main(["train-idm", "--world", str(world), "--data", str(data), "--out", str(out / mode), "--mode", mode,
                 "--steps", "10", "--quiet", *idm]) == 0  # fmt: skip
    return world, out / mode / "checkpoint"


def test_a_robomimic_file_trains_and_plans_with_its_own_keys(tmp_path):
    data = robomimic_file(tmp_path / "lift.hdf5")
    world, head = _train(data, tmp_path, ["--state-keys", "robot0_joint_pos,robot0_eef_pos,object"],
                         ["--state-keys", "robot0_joint_pos,robot0_gripper_qpos"])  # fmt: skip
    config = json.loads((world / "config.json").read_text())
    assert config["backbone"]["keys"] == ["robot0_joint_pos", "robot0_eef_pos", "object"]
    targets = _plan_first_frame(world, head, data)
    assert targets.shape[-1] == 7 and np.all(np.isfinite(targets))  # robomimic's 7-D commands, absolute
    layout = json.loads((head / "config.json").read_text())["layout"]
    assert layout == {"dim": 7, "relative_to": "robot0_joint_pos", "relative_dims": 0}


def test_a_robomimic_file_trains_a_pixel_model_from_its_own_camera_key(tmp_path):
    data = robomimic_file(tmp_path / "lift.hdf5", n=4, t=20)
    assert main(["train-backbone", "--data", str(data), "--out", str(tmp_path / "conv"), "--steps", "5",
                 "--image-key", "agentview_image", "--quiet"]) == 0  # fmt: skip
    world, head = _train(data, tmp_path, ["--obs", "pixels", "--backbone", str(tmp_path / "conv"),
                                          "--image-key", "agentview_image"],
                         ["--state-keys", "robot0_joint_pos,robot0_gripper_qpos"], mode="bc")  # fmt: skip
    targets = _plan_first_frame(world, head, data)
    assert targets.shape[-1] == 7 and np.all(np.isfinite(targets))


def test_a_libero_file_without_object_state_trains_with_the_default_head(tmp_path):
    data = libero_file(tmp_path / "libero.hdf5")
    world, head = _train(data, tmp_path, ["--state-keys", "joint_states,gripper_states,ee_pos"], [])
    targets = _plan_first_frame(world, head, data)
    assert targets.shape[-1] == 7 and np.all(np.isfinite(targets))


def test_a_missing_key_names_the_keys_the_file_has(tmp_path, capsys):
    data = libero_file(tmp_path / "libero.hdf5", n=2, t=10)
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "wm"), "--size", "ci", "--steps", "10",
                 "--quiet"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "object_state" in err and "ee_pos" in err  # what is missing, and what the file has


def test_observation_noise_copies_perturb_the_inputs_and_keep_the_labels(tmp_path):
    from odeplan.idm import IDMConfig, IDMTrainConfig
    from odeplan.idm_training import build_dataset
    from odeplan.world import ODEWorld

    data = libero_file(tmp_path / "libero.hdf5", n=3, t=20)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "wm"), "--size", "ci", "--steps", "10",
                 "--state-keys", "joint_states,gripper_states,ee_pos", "--quiet"]) == 0  # fmt: skip
    world = ODEWorld.load(tmp_path / "wm" / "checkpoint")
    config = IDMConfig(mode="velocity")
    clean = build_dataset(world, config, data, progress=False)
    noisy = build_dataset(world, config, data, progress=False,
                          train=IDMTrainConfig(obs_noise=(("joint_states", 0.01),), obs_noise_copies=2))  # fmt: skip
    assert len(noisy["x"]) == 3 * len(clean["x"])
    t = 20  # frames per episode: the clean rows of episode 0, then its two noisy copies
    np.testing.assert_array_equal(noisy["y"][:t], noisy["y"][t : 2 * t])  # the labels stay the clean targets
    gap = noisy["proprio"][t : 2 * t, :7] - noisy["proprio"][:t, :7]
    assert np.std(gap) == pytest.approx(0.01, rel=0.25)  # [rad] on the joints, nothing on the fingers
    np.testing.assert_array_equal(noisy["proprio"][t : 2 * t, 7:], noisy["proprio"][:t, 7:])
    # the plan's columns: the world model's z_t and v_θ, after the observation's and goal's tokens
    first, end = clean["plan_columns"]
    latent = world.model.config.latent_tokens * world.model.config.latent_dim
    assert end - first == 2 * latent and first == clean["x"].shape[1] - 2 * latent - clean["proprio"].shape[1]
    from odeplan.idm import plan_features

    episode = EpisodeReader(data).episode(0)
    s, g = world.tokens(episode.obs), world.tokens({k: v[-1:] for k, v in episode.obs.items()})
    feats, _ = plan_features(world, config, s, g.expand(s.shape[0], *g.shape[1:]))
    np.testing.assert_allclose(clean["x"][:t, first:end], feats[:, first:].numpy(), rtol=1e-5, atol=1e-6)
    with pytest.raises(UsageError, match=r"plan_dropout must be in \[0, 1\), got 1.0"):
        IDMTrainConfig(plan_dropout=1.0)
