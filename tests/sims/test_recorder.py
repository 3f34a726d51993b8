"""Demonstration files: exact round trips, crash-safe resumption, LIBERO layout, clear errors."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from odeplan.data import Episode, EpisodeReader
from odeplan.episode_writer import EpisodeWriter, merge_files
from sims import EpisodeFileError
from sims.runs import collect


def fake_episode(t: int, seed: int, rng: np.random.Generator) -> Episode:
    return Episode(
        obs={
            "agentview_rgb": rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
            "joint_states": rng.normal(size=(t, 7)),
            "gripper_states": rng.normal(size=(t, 2)),
        },
        actions=rng.normal(size=(t, 8)),
        rewards=np.zeros(t),
        dones=np.eye(1, t, t - 1, dtype=np.uint8)[0],
        timestamps=np.cumsum(rng.uniform(0.03, 0.07, t)),  # irregular sampling
        states=rng.normal(size=(t, 18)),
        goal={"joint_states": rng.normal(size=7), "agentview_rgb": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)},
        seed=seed,
        success=True,
    )


def assert_same(a: Episode, b: Episode) -> None:
    assert a.obs.keys() == b.obs.keys()
    for k in a.obs:
        np.testing.assert_array_equal(a.obs[k], b.obs[k])
        assert a.obs[k].dtype == b.obs[k].dtype
    for name in ("actions", "rewards", "dones", "timestamps", "states"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for k in a.goal:
        np.testing.assert_array_equal(a.goal[k], b.goal[k])
    assert (a.seed, a.success) == (b.seed, b.success)


def test_write_then_read_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [fake_episode(t, seed, rng) for seed, t in enumerate((5, 9, 3))]
    path = tmp_path / "demo.hdf5"
    writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": 20.0}, {"language_instruction": "push it"})
    for ep in episodes:
        writer.add(ep)
    assert writer.close() == 3
    reader = EpisodeReader(path)
    assert len(reader) == 3 and reader.instruction == "push it"
    for a, b in zip(episodes, reader.episodes(), strict=True):
        assert_same(a, b)
    with h5py.File(path) as f:
        assert f["data"].attrs["total"] == 17
        assert f["data/demo_1"].attrs["num_samples"] == 9
        assert json.loads(f["data"].attrs["problem_info"])["language_instruction"] == "push it"
    windows = list(reader.windows(4, keys=["joint_states"]))
    assert len(windows) == 2 + 6 + 0 and windows[0]["joint_states"].shape == (4, 7)


def test_interrupted_collection_keeps_finished_episodes_and_a_rerun_appends(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "demo.hdf5"
    args = ({"env_name": "push"}, {"language_instruction": "x"})
    first = EpisodeWriter(path, *args)
    first.add(fake_episode(4, 0, rng))
    first.add(fake_episode(4, 1, rng))
    del first  # the process died before close(): the parts are on disk
    second = EpisodeWriter(path, *args)
    assert second.count == 2 and second.seeds == [0, 1]
    second.add(fake_episode(4, 2, rng))
    assert second.close() == 3
    third = EpisodeWriter(path, *args)  # a later run appends to the merged file
    third.add(fake_episode(6, 3, rng))
    assert third.close() == 4
    assert [e.seed for e in EpisodeReader(path).episodes()] == [0, 1, 2, 3]
    assert not (tmp_path / "demo.hdf5.parts").exists()
    with pytest.raises(EpisodeFileError, match="holds 'push' episodes"):
        EpisodeWriter(path, {"env_name": "drawer"}, {})


def test_merged_collections_of_one_task_keep_its_name_and_every_input_flag(tmp_path):
    rng = np.random.default_rng(2)
    whole, cut = tmp_path / "whole.hdf5", tmp_path / "cut.hdf5"
    for path, extra in ((whole, {}), (cut, {"after_goal_moved": True})):
        writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": 20.0, **extra}, {})
        writer.add(fake_episode(4, len(extra), rng))
        writer.close()
    merged = tmp_path / "merged.hdf5"
    assert merge_files(merged, [whole, cut]) == 2
    reader = EpisodeReader(merged)
    assert reader.env_args["env_name"] == "push" and reader.env_args["tasks"] == ["push", "push"]
    assert reader.env_args["after_goal_moved"] is True  # one of its episodes is cut
    more = EpisodeWriter(merged, {"env_name": "push", "frame_rate": 20.0}, {})  # a later collection appends
    more.add(fake_episode(5, 7, rng))
    assert more.close() == 3


def test_a_merge_of_collections_with_other_disturbances_keeps_each_and_refuses_a_cut(tmp_path):
    from sims.exceptions import SimConfigError
    from sims.runs import after_goal_moved

    rng = np.random.default_rng(3)
    paths = [tmp_path / "late.hdf5", tmp_path / "start.hdf5", tmp_path / "late2.hdf5"]
    for path, at_s in zip(paths, (1.5, 0.0, 1.5), strict=True):
        writer = EpisodeWriter(path, {"env_name": "push", "disturbances": [{"name": "goal", "at_s": at_s}]}, {})
        writer.add(fake_episode(30, int(at_s * 10), rng))
        writer.close()
    merge_files(tmp_path / "same.hdf5", [paths[0], paths[2]])  # one recording: kept as it is
    assert EpisodeReader(tmp_path / "same.hdf5").env_args["disturbances"] == [{"name": "goal", "at_s": 1.5}]
    merge_files(tmp_path / "mixed.hdf5", paths[:2])
    env_args = EpisodeReader(tmp_path / "mixed.hdf5").env_args
    assert "disturbances" not in env_args  # the first input's would be wrong for the second's episodes
    assert [d[0]["at_s"] for d in env_args["per_input"]["disturbances"]] == [1.5, 0.0]
    with pytest.raises(SimConfigError, match="different disturbances: cut each collection before merging"):
        after_goal_moved(tmp_path / "mixed.hdf5", tmp_path / "cut.hdf5")
    assert not (tmp_path / "cut.hdf5").exists()
    merge_files(tmp_path / "again.hdf5", [tmp_path / "mixed.hdf5", paths[2]])  # a merge of a merge keeps all three
    nested = EpisodeReader(tmp_path / "again.hdf5").env_args["per_input"]["disturbances"]
    assert [d[0]["at_s"] for d in nested[0]["per_input"]] == [1.5, 0.0] and nested[1][0]["at_s"] == 1.5


def test_a_merge_keeps_each_inputs_dart_noise_and_refuses_another_clock(tmp_path):
    rng = np.random.default_rng(4)
    clean, dart, slow = tmp_path / "clean.hdf5", tmp_path / "dart.hdf5", tmp_path / "slow.hdf5"
    for path, noise, rate in ((clean, 0.0, 20.0), (dart, 0.03, 20.0), (slow, 0.0, 10.0)):
        writer = EpisodeWriter(path, {"env_name": "push", "frame_rate": rate, "target_noise": noise}, {})
        writer.add(fake_episode(4, 0, rng))
        writer.close()
    before = tmp_path / "before.hdf5"  # written before target noise was recorded: none
    writer = EpisodeWriter(before, {"env_name": "push"}, {})  # nor its frame rate: the default 20 Hz
    writer.add(fake_episode(4, 0, rng))
    writer.close()
    merge_files(tmp_path / "alike.hdf5", [before, clean])
    assert "per_input" not in EpisodeReader(tmp_path / "alike.hdf5").env_args  # no noise recorded is no noise
    merged = tmp_path / "merged.hdf5"
    assert merge_files(merged, [clean, dart]) == 2
    env_args = EpisodeReader(merged).env_args
    assert "target_noise" not in env_args and env_args["per_input"]["target_noise"] == [0.0, 0.03]
    assert EpisodeReader(merged).fps == 20.0
    with pytest.raises(EpisodeFileError, match="different target_noise: collect into a new file and merge it in"):
        EpisodeWriter(merged, {"env_name": "push", "frame_rate": 20.0, "target_noise": 0.0}, {})
    with pytest.raises(EpisodeFileError, match=r"frame_rate 10.0, .* 20.0: episodes of one file share one clock"):
        merge_files(tmp_path / "two_clocks.hdf5", [clean, slow])
    assert not (tmp_path / "two_clocks.hdf5").exists() and len(EpisodeReader(merged)) == 2


def test_collect_records_expert_episodes_and_resumes(tmp_path):
    path = tmp_path / "reach.hdf5"
    summary = collect("reach", 2, path, image_size=16, progress=False)
    assert summary["episodes"] == 2 and summary["successes"] == 2
    summary = collect("reach", 3, path, image_size=16, progress=False)  # one more, next seed
    assert summary["episodes"] == 3 and summary["attempts"] == 1
    reader = EpisodeReader(path)
    eps = list(reader.episodes())
    assert [e.seed for e in eps] == [0, 1, 2]
    ep = eps[0]
    assert ep.obs["agentview_rgb"].shape[1:] == (16, 16, 3) and ep.actions.shape[1] == 8
    np.testing.assert_allclose(np.diff(ep.timestamps), 0.05, atol=1e-9)
    assert ep.dones[-1] == 1 and ep.success and "agentview_rgb" in ep.goal
    # the same file with other settings is refused, and nothing in it is lost
    for settings, named in (({"image_size": 0}, "env_kwargs"), ({"image_size": 16, "frame_rate": 10.0}, "frame_rate"),
                            ({"image_size": 16, "target_noise": 0.01}, "target_noise")):  # fmt: skip
        with pytest.raises(EpisodeFileError, match=f"other settings .*{named}"):
            collect("reach", 4, path, progress=False, **settings)
    assert len(EpisodeReader(path)) == 3
    assert reader.env_args["env_name"] == "reach" and reader.env_args["frame_rate"] == 20.0


def test_reads_a_file_in_libero_key_layout(tmp_path):
    """LIBERO's own layout: no timestamps (derived at 20 Hz), 7-D actions, extra keys."""
    path = tmp_path / "libero.hdf5"
    rng = np.random.default_rng(2)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation"})
        data.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        data.attrs["bddl_file_name"] = "put_the_bowl_on_the_plate.bddl"
        data.attrs["num_demos"] = 2
        data.attrs["total"] = 10
        for i, t in enumerate((4, 6)):
            demo = data.create_group(f"demo_{i}")
            obs = demo.create_group("obs")
            obs["agentview_rgb"] = rng.integers(0, 256, (t, 128, 128, 3), dtype=np.uint8)
            obs["eye_in_hand_rgb"] = rng.integers(0, 256, (t, 128, 128, 3), dtype=np.uint8)
            obs["joint_states"] = rng.normal(size=(t, 7))
            obs["gripper_states"] = rng.normal(size=(t, 2))
            obs["ee_states"] = rng.normal(size=(t, 6))
            demo["actions"] = rng.normal(size=(t, 7))
            demo["rewards"] = np.zeros(t)
            demo["dones"] = np.zeros(t, dtype=np.uint8)
            demo["states"] = rng.normal(size=(t, 79))
            demo["robot_states"] = rng.normal(size=(t, 9))
            demo.attrs["num_samples"] = t
    reader = EpisodeReader(path)
    assert len(reader) == 2 and reader.instruction == "put the bowl on the plate"
    ep = reader.episode(1)
    assert ep.obs["eye_in_hand_rgb"].shape == (6, 128, 128, 3) and ep.actions.shape == (6, 7)
    np.testing.assert_allclose(ep.timestamps, np.arange(6) / 20.0)


def test_malformed_files_are_rejected_with_the_key_at_fault(tmp_path):
    missing = tmp_path / "none.hdf5"
    with pytest.raises(EpisodeFileError, match="no episode file"):
        EpisodeReader(missing)
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(EpisodeFileError, match="not a readable HDF5"):
        EpisodeReader(bad)
    path = tmp_path / "x.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("demos")
    with pytest.raises(EpisodeFileError, match="no 'data' group"):
        EpisodeReader(path)
    with h5py.File(path, "w") as f:
        f.create_group("data/demo_0/obs")["joint_states"] = np.zeros((3, 7))
    with pytest.raises(EpisodeFileError, match=r"demo_0 has no 'actions'"):
        list(EpisodeReader(path).episodes())
    with h5py.File(path, "a") as f:
        f["data/demo_0/actions"] = np.zeros((4, 8))
    with pytest.raises(EpisodeFileError, match=r"obs/joint_states has 3 frames, actions have 4"):
        list(EpisodeReader(path).episodes())
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = "{not json"
    with pytest.raises(EpisodeFileError, match="env_args"):
        EpisodeReader(path)
