"""Gymnasium's Pusher-v5 with the project's QP tracker driving its torque-controlled arm."""

from __future__ import annotations

import numpy as np
import pytest

from sims.exceptions import InvalidActionError
from sims.gym.pusher import EPISODE_FRAMES, PusherEnv


@pytest.fixture(scope="module")
def pusher():
    env = PusherEnv()
    yield env
    env.close()


def test_seeds_draw_the_object_and_the_goal_stays(pusher):
    a, _ = pusher.reset(1)
    b, _ = pusher.reset(1)
    c, _ = pusher.reset(2)
    np.testing.assert_array_equal(a["object_state"], b["object_state"])
    assert not np.allclose(a["object_state"][:2], c["object_state"][:2])
    np.testing.assert_allclose(a["object_state"][3:5], c["object_state"][3:5])  # Pusher's goal is fixed
    assert a["gripper_states"].shape == (0,) and a["joint_states"].shape == (7,)


def test_tracker_reaches_joint_targets_within_the_control_range_and_the_joint_ranges(pusher):
    obs, _ = pusher.reset(0)
    arm = pusher.arm
    assert np.allclose(arm.tau_max, 2.0)  # Pusher's ±2 control range is the tracker's torque limit
    target = np.clip(np.array([0.4, 0.5, -1.0, -1.2, 0.3, -0.5, 0.8]), arm.q_min + 0.1, arm.q_max - 0.1)
    returns = []
    for _ in range(40):  # 2 s
        obs, reward, terminated, truncated, _ = pusher.step(target)
        returns.append(reward)
    assert np.max(np.abs(obs["joint_states"] - target)) < 0.05
    assert pusher.tracking().limit_violations == 0 and not terminated and not truncated
    assert set(pusher.tracking().qp_status) <= {"solved", "solved (unconstrained)"}
    assert np.isfinite(pusher.episode_return) and pusher.episode_return == pytest.approx(sum(returns))
    beyond = np.full(7, 10.0)  # far outside every joint range: clipped, and the arm stays inside
    for _ in range(EPISODE_FRAMES - 40):
        _, _, _, truncated, _ = pusher.step(beyond)
    assert truncated and pusher.tracking().limit_violations == 0
    with pytest.raises(InvalidActionError, match="7 finite joint positions"):
        pusher.step(np.zeros(8))


def test_fast_swings_into_the_ends_of_the_ranges_stay_inside_them(pusher):
    """Bang-bang targets beyond the ranges, switched every 0.5 s: the shoulder, which carries
    the whole arm on ±2 Nm, must start braking early enough (with the tracker's default
    decelerations its QP went infeasible and the damped fallback let joints pass their ranges).
    Steps whose QP has no solution (braking within the torque limits, or the fallback) stay rare."""
    rng = np.random.default_rng(0)
    arm, steps, fallbacks, violations = pusher.arm, 0, 0, 0
    for episode in range(6):
        pusher.reset(episode)
        for frame in range(EPISODE_FRAMES):
            if frame % 10 == 0:
                target = np.where(rng.random(7) < 0.5, arm.q_min - 1.0, arm.q_max + 1.0)
            pusher.step(target)
        steps += sum(pusher.tracking().qp_status.values())
        fallbacks += sum(n for status, n in pusher.tracking().qp_status.items() if not status.startswith("solved"))
        violations += pusher.tracking().limit_violations
    assert violations == 0
    assert fallbacks < 0.02 * steps


def test_the_scripted_expert_pushes_the_object_to_the_goal(pusher):
    """Seeds from the closed-loop range; the expert is judged by Pusher's own 5 cm test at the end."""
    for seed in (1000, 1001):
        obs, _ = pusher.reset(seed)
        start = np.linalg.norm(obs["object_state"][:2] - obs["object_state"][3:5])
        for _ in range(EPISODE_FRAMES):
            obs, _, terminated, truncated, info = pusher.step(pusher.expert_target())
        assert truncated and not terminated
        assert info["success"] and pusher.object_to_goal() < 0.03 < start
        assert pusher.tracking().limit_violations == 0
        goal = pusher.goal.state["object_state"]  # the goal observation is where the expert ends
        assert np.linalg.norm(goal[:2] - goal[3:5]) < 0.05


def test_a_seed_played_again_keeps_the_goal_its_expert_finds_and_the_same_start(pusher):
    """Benchmarks play each seed once per disturbance family: the expert is played once per seed."""
    found = []
    find = pusher._goals.find
    pusher._goals.find = lambda seed: found.append(seed) or find(seed)
    try:
        first, _ = pusher.reset(9)
        kept = pusher.goal.observation()
        pusher.move_goal(np.array([0.05, -0.03]))  # a goal moved mid-episode leaves the kept one
        for _ in range(5):
            pusher.step(pusher.expert_target() + 0.05)
        pusher.reset(11)
        again, _ = pusher.reset(9)
        assert found == [9, 11]
        fresh = pusher._expert_goal(9).observation()  # the expert played from scratch
        for key in kept:
            np.testing.assert_array_equal(pusher.goal.observation()[key], kept[key])
            np.testing.assert_array_equal(fresh[key], kept[key])
        pusher.reset(9)
        for key in first:
            np.testing.assert_array_equal(again[key], first[key])
            np.testing.assert_array_equal(pusher.observe()[key], first[key])
    finally:
        pusher._goals.find = find


def test_a_moved_goal_is_where_the_expert_ends_with_it_and_the_episode_goes_on_untouched(pusher):
    """The goal observation after a move is the expert's end from the same seed with the goal
    moved at the same frame (arm and object together, as the first goal is), found on another
    environment: the running episode keeps its own state."""
    pusher.reset(5)
    for _ in range(10):
        pusher.step(pusher.expert_target())
    state = pusher.data.qpos.copy()
    offset = np.array([0.04, 0.03])
    goal = pusher.move_goal(offset).state
    after = pusher.data.qpos.copy()
    moved = np.flatnonzero(np.abs(after - state) > 1e-12)  # only the goal's two slide joints moved
    assert len(moved) == 2 and np.allclose(np.sort(np.abs(after - state)[moved]), [0.03, 0.04])
    assert pusher.frames == 10 and np.allclose(pusher.observe()["object_state"][3:5], goal["object_state"][3:5])
    assert np.linalg.norm(goal["object_state"][:2] - goal["object_state"][3:5]) < 0.05  # the expert got there
    other = PusherEnv()
    again = other._expert_goal(5, (10, offset)).state
    other.close()
    for key in goal:
        np.testing.assert_allclose(goal[key], again[key], atol=1e-12)
    kept = pusher._goals(5).state  # the goal left in place, for comparison: the arm ends elsewhere
    assert np.linalg.norm(kept["ee_pos"] - goal["ee_pos"]) > 0.02


@pytest.mark.parametrize("come_again", [True, False])
def test_the_expert_comes_at_a_moved_object_again_with_the_corner_that_reaches_it(pusher, monkeypatch, come_again):
    """Seed 1016 with its object moved 5 cm at 2.0 s: the corner in use would need joint 3
    and the wrist past their ranges for the rest of the push, so its fork rides over the
    object and the push stalls; lifting and coming down with the other corner finishes it."""
    import sims.gym.pusher_expert as pusher_expert

    if not come_again:
        monkeypatch.setattr(pusher_expert, "REACH_COST", np.inf)
    obs, _ = pusher.reset(1016)
    for frame in range(EPISODE_FRAMES):
        if frame == 40:
            assert pusher.expert.phase == "push"
            corner = pusher.expert.corner
            pusher.displace_object(np.array([0.0395, 0.0306]))
            obs = pusher.observe()
        obs, _, _, _, info = pusher.step(pusher.expert.act(obs))
    assert pusher.tracking().limit_violations == 0
    if come_again:
        assert pusher.expert.approaches == 2 and pusher.expert.corner == -corner
        assert info["success"] and pusher.object_to_goal() < 0.03
    else:  # the expert as it was: pressing on at the nearest pose it reaches
        assert pusher.expert.approaches == 1 and pusher.object_to_goal() > 0.08


@pytest.mark.parametrize("ease", [True, False])
def test_after_the_object_is_moved_the_expert_presses_less_deep_while_the_push_is_slow(pusher, monkeypatch, ease):
    """Seed 1037 with its object moved 5 cm at 2.0 s: pressed 3.5 cm deep against the moved
    object, the fork touches it at two contact points and pushes it at 4 cm/s, too slow to
    finish; easing the press while it is slow gets the faster contact back."""
    import sims.gym.pusher_expert as pusher_expert

    if not ease:
        monkeypatch.setattr(pusher_expert, "DEPTH_LESS", 0.0)
    obs, _ = pusher.reset(1037)
    to_goal = []
    for frame in range(EPISODE_FRAMES):
        if frame == 40:
            pusher.displace_object(np.array([0.0253, -0.0431]))
            obs = pusher.observe()
        obs, _, _, _, info = pusher.step(pusher.expert.act(obs))
        to_goal.append(pusher.object_to_goal())
    speed = (to_goal[59] - to_goal[79]) / 1.0  # [m/s] over the second from 3 s to 4 s
    assert pusher.tracking().limit_violations == 0 and pusher.expert.approaches == 1
    if ease:
        assert speed > 0.05 and info["success"] and pusher.object_to_goal() < 0.03
    else:
        assert speed < 0.045 and not info["success"]


@pytest.mark.slow
def test_the_scripted_expert_succeeds_on_nearly_every_seed(pusher):
    from sims.core.drivers import ExpertDriver
    from sims.core.frame_env import FrameLoop
    from sims.core.loop import run_episode

    loop = FrameLoop(pusher)
    results = [run_episode(loop, ExpertDriver(loop), seed) for seed in range(2000, 2012)]
    assert sum(r.success for r in results) >= 11
    assert all(r.limit_violations == 0 and r.faults == 0 and r.env_return is not None for r in results)


def test_task_names_and_what_pusher_cannot_do(tmp_path):
    import argparse

    from odeplan.cli.args import task_name
    from sims.exceptions import SimError
    from sims.runs import run

    assert task_name("gym:Pusher-v5") == "gym:Pusher-v5"
    with pytest.raises(argparse.ArgumentTypeError, match="gym:Pusher-v5"):
        task_name("gym:Ant-v5")
    with pytest.raises(SimError, match="no camera"):
        run("gym:Pusher-v5", "expert", episodes=1, video=str(tmp_path / "v.mp4"), progress=False)


def test_collect_train_and_plan_end_to_end_at_a_tiny_size(tmp_path, tiny_checkpoint):
    """The CLI chain on Pusher: demonstrations (an arm without fingers), a world model, heads, a run."""
    import json

    from odeplan.cli import main
    from odeplan.data import EpisodeReader
    from sims.gym.pusher import ACTION_LAYOUT

    data = tmp_path / "pusher.hdf5"
    assert main(["collect", "--task", "gym:Pusher-v5", "--episodes", "2", "--out", str(data), "--image-size", "0",
                 "--quiet"]) == 0  # fmt: skip
    reader = EpisodeReader(data)
    episode = reader.episode(0)
    assert len(reader) == 2 and reader.env_args["action_layout"] == ACTION_LAYOUT and reader.fps == 20.0
    assert episode.success and episode.actions.shape == (EPISODE_FRAMES + 1, 7)
    assert episode.obs["gripper_states"].shape == (EPISODE_FRAMES + 1, 0)
    ck = tiny_checkpoint(data, tmp_path, "velocity", steps=10)
    report = tmp_path / "run.json"
    argv = ["run", "--task", "gym:Pusher-v5", "--checkpoint", str(ck), "--mode", "velocity", "--episodes", "1"]
    assert main([*argv, "--json", str(report), "--quiet"]) == 0
    summary = json.loads(report.read_text())
    assert summary["episodes"] == 1 and summary["faults"] == 0 and summary["limit_violations"] == 0
    assert summary["sim_seconds"] == pytest.approx(5.0) and summary["return_mean"] < 0  # Pusher's reward is a cost


def test_target_noise_perturbs_what_is_executed_and_records_the_clean_expert(tmp_path):
    from odeplan.data import EpisodeReader
    from sims.runs import collect

    for name, noise in (("clean", 0.0), ("noisy", 0.03)):
        collect("gym:Pusher-v5", 1, tmp_path / f"{name}.hdf5", image_size=0, seed=5, progress=False,
                target_noise=noise)  # fmt: skip
    clean, noisy = (EpisodeReader(tmp_path / f"{n}.hdf5") for n in ("clean", "noisy"))
    assert noisy.env_args["target_noise"] == 0.03 and clean.env_args["target_noise"] == 0.0
    a, b = clean.episode(0), noisy.episode(0)
    assert a.seed == b.seed == 5
    np.testing.assert_array_equal(a.obs["object_state"][0], b.obs["object_state"][0])  # the same start
    executed_gap = np.abs(a.obs["joint_states"][1:20] - b.obs["joint_states"][1:20]).max()
    assert 0.003 < executed_gap < 0.5  # the noise moved the arm off the clean path, within reason
    # What is recorded is the expert's own target, not the noisy one executed: while the expert
    # swings over the object (its first frames, a fixed joint-space path), both files hold
    # the same targets although the arm went elsewhere.
    np.testing.assert_allclose(a.actions[:7], b.actions[:7], atol=1e-9)
    with pytest.raises(ValueError, match="standard deviation"):
        collect("gym:Pusher-v5", 1, tmp_path / "bad.hdf5", image_size=0, progress=False, target_noise=-0.01)


def test_target_noise_after_changes_the_noise_from_the_disturbance_on_and_nothing_before(tmp_path):
    from odeplan.data import EpisodeReader
    from sims.runs import collect

    runs = {"plain": None, "same": 0.03, "split": 0.0}
    for name, after in runs.items():
        collect("gym:Pusher-v5", 1, tmp_path / f"{name}.hdf5", image_size=0, seed=10300, progress=False,
                keep_failures=True, target_noise=0.03, disturbances="displace", target_noise_after=after)  # fmt: skip
    plain, same, split = (EpisodeReader(tmp_path / f"{n}.hdf5") for n in runs)
    assert "target_noise_after" not in plain.env_args and split.env_args["target_noise_after"] == 0.0
    a, b, c = (r.episode(0).obs["joint_states"] for r in (plain, same, split))
    np.testing.assert_array_equal(a, b)  # the same noise after as before: the episode of plain DART, bit for bit
    move = 40  # the object is moved at 2.0 s, frame 40 at 20 Hz; the arm has not yet felt the new noise
    np.testing.assert_array_equal(a[: move + 1], c[: move + 1])
    assert np.abs(a[move + 2 :] - c[move + 2 :]).max() > 0.003  # from then on the clean expert's targets are run
    with pytest.raises(ValueError, match="give disturbances too"):
        collect("gym:Pusher-v5", 1, tmp_path / "bad.hdf5", image_size=0, progress=False, target_noise=0.03,
                target_noise_after=0.01)  # fmt: skip
    with pytest.raises(ValueError, match="target_noise_after must be a finite"):
        collect("gym:Pusher-v5", 1, tmp_path / "bad.hdf5", image_size=0, progress=False, target_noise=0.03,
                disturbances="displace", target_noise_after=-0.01)  # fmt: skip


def test_bench_suite_gym_prepares_from_noisy_demonstrations_and_reports_returns(tmp_path):
    from odeplan.data import EpisodeReader
    from sims.bench.suite import bench_suite

    result = bench_suite("gym", None, tmp_path, episodes=1, mode="sequential", prepare_size="ci", demos=2,
                         progress=False, world_steps=10, head_steps=10, target_noise=0.03)  # fmt: skip
    row = result["tasks"]["gym:Pusher-v5"]
    assert row["expert"] == 1.0 and row["faults"] == 0
    assert all(row[f"{p}_return"] < 0 for p in ("planner", "bc", "expert"))  # Pusher's return is a cost
    assert result["prepare"]["target_noise"] == 0.03
    assert EpisodeReader(tmp_path / "Pusher-v5" / "demos.hdf5").env_args["target_noise"] == 0.03


def test_the_object_velocity_is_its_recent_motion_and_a_file_gets_the_same_offline(tmp_path):
    """``object_vel`` is the object's displacement over the last 3 frames by their time, from the
    frames the environment stepped (a jump mid-episode shows in it); ``with_object_velocity``
    adds it to a file recorded without it, value for value, merged ones included, and refuses a
    cut or foreign file, or a merged one with a cut among its inputs."""
    import dataclasses

    from odeplan.data import EpisodeReader
    from odeplan.episode_writer import EpisodeWriter, merge_files
    from sims.exceptions import SimConfigError
    from sims.runs import after_displaced, collect, with_object_velocity

    path, bare, again = tmp_path / "d.hdf5", tmp_path / "bare.hdf5", tmp_path / "again.hdf5"
    collect("gym:Pusher-v5", 1, path, image_size=0, seed=20900, progress=False, disturbances="displace")
    (ep,) = EpisodeReader(path).episodes()
    xy, vel, frame_s = ep.obs["object_state"][:, :2], ep.obs["object_vel"], 0.05
    np.testing.assert_array_equal(vel[0], 0.0)
    np.testing.assert_allclose(vel[10:], (xy[10:] - xy[7:-3]) / (3 * frame_s), atol=1e-12)
    assert 0.04 < np.median(np.linalg.norm(vel[60:80], axis=1)) < 0.2  # the push back after the jump
    jump = int(np.argmax(np.linalg.norm(np.diff(xy, axis=0), axis=1))) + 1  # the displacement, at 2.0 s
    assert ep.timestamps[jump] == pytest.approx(2.0) and np.linalg.norm(vel[jump]) > 0.25
    reader = EpisodeReader(path)
    writer = EpisodeWriter(bare, reader.env_args, reader.problem_info)
    writer.add(dataclasses.replace(ep, obs={k: v for k, v in ep.obs.items() if k != "object_vel"}))
    writer.close()
    assert with_object_velocity(bare, again) == 1
    (rebuilt,) = EpisodeReader(again).episodes()
    np.testing.assert_array_equal(rebuilt.obs["object_vel"], vel)
    with pytest.raises(SimConfigError, match="exists"):
        with_object_velocity(bare, again)
    assert after_displaced(bare, tmp_path / "cut.hdf5") == 1
    with pytest.raises(SimConfigError, match="uncut gym:Pusher-v5 file"):
        with_object_velocity(tmp_path / "cut.hdf5", tmp_path / "no.hdf5")
    merge_files(tmp_path / "mixed.hdf5", [bare, tmp_path / "cut.hdf5"])  # a cut among the inputs
    with pytest.raises(SimConfigError, match="after_displaced"):
        with_object_velocity(tmp_path / "mixed.hdf5", tmp_path / "no.hdf5")
    merge_files(tmp_path / "twice.hdf5", [bare, bare])  # one task's collections merged: still that task
    assert with_object_velocity(tmp_path / "twice.hdf5", tmp_path / "twice_v.hdf5") == 2
    collect("push", 1, tmp_path / "push.hdf5", image_size=0, seed=20900, progress=False)
    with pytest.raises(SimConfigError, match="uncut gym:Pusher-v5 file"):
        with_object_velocity(tmp_path / "push.hdf5", tmp_path / "no.hdf5")
    assert not (tmp_path / "no.hdf5").exists()
