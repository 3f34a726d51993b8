"""Disturbances: each does what it says, in its units, the same on the same seed for every policy."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from sims.core.disturbances import (
    ArmShoved,
    CameraShift,
    Delayed,
    GoalMoved,
    LatePlans,
    NotApplicableError,
    ObjectDisplaced,
    SensorNoise,
    StaleObservations,
    make_disturbances,
)
from sims.core.drivers import ExpertDriver, make_driver, shipped_checkpoint
from sims.core.loop import run_episode
from sims.exceptions import SimConfigError
from sims.panda.loop_env import PandaLoop


@pytest.fixture(scope="module")
def push():
    env = PandaLoop("push")
    yield env
    env.close()


def test_sensor_noise_is_the_same_on_the_same_seed_and_scaled_by_kind_of_quantity(push):
    obs = push.reset(1000)
    draws = []
    for seed in (1000, 1000, 1001):
        noise = SensorNoise()
        noise.reset(push, seed)
        draws.append([noise.observe(obs, 0.05 * k) for k in range(200)])
    for a, b in zip(draws[0], draws[1], strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(draws[0][0]["joint_states"], draws[2][0]["joint_states"])
    errors = {k: np.std([d[k] - obs[k] for d in draws[0]], axis=0) for k in obs}
    np.testing.assert_allclose(errors["joint_states"], 0.005, rtol=0.3)  # [rad]
    np.testing.assert_allclose(errors["ee_pos"], 0.003, rtol=0.3)  # [m]
    np.testing.assert_allclose(errors["object_state"][[0, 1, 2, 4, 5]], 0.003, rtol=0.3)  # [m]
    assert errors["object_state"][3] == pytest.approx(0.02, rel=0.3)  # the block's yaw [rad]
    assert all(abs(np.linalg.norm(d["ee_ori"]) - 1) < 1e-12 for d in draws[0])  # still a unit quaternion


def test_an_object_velocity_gets_its_own_noise_and_leaves_the_other_values_draws_as_they_were():
    """Pusher observes ``object_vel`` [m/s]; its noise (0.03 m/s) comes from a stream of its own,
    so every other value's noise on a seed is what it was before the key existed."""
    from sims.core.frame_env import FrameLoop
    from sims.gym.pusher import PusherEnv

    env = FrameLoop(PusherEnv())
    obs = env.reset(1000)
    without = {k: v for k, v in obs.items() if k != "object_vel"}
    before = type("Before", (), {"observation_units": lambda self: {
        k: u for k, u in env.observation_units().items() if k != "object_vel"}})()  # fmt: skip
    draws = []
    for source, seen in ((env, obs), (before, without)):
        noise = SensorNoise()
        noise.reset(source, 1000)
        draws.append([noise.observe(seen, 0.05 * k) for k in range(300)])
    for a, b in zip(*draws, strict=True):
        for key in without:
            np.testing.assert_array_equal(a[key], b[key])
    assert env.observation_units()["object_vel"] == ("object_m_s",) * 2
    np.testing.assert_allclose(np.std([d["object_vel"] - obs["object_vel"] for d in draws[0]], axis=0), 0.03,
                               rtol=0.2)  # fmt: skip
    env.close()


def test_stale_observations_hand_over_the_previous_one_at_the_set_share(push):
    stale = StaleObservations(share=0.3)
    stale.reset(push, 1000)
    handed = [stale.observe({"k": np.array([float(k)])}, 0.0)["k"][0] for k in range(1000)]
    repeats = sum(a == b for a, b in itertools.pairwise(handed))
    assert 0.25 < repeats / 999 < 0.35


def test_object_displaced_once_by_its_distance(push):
    push.reset(1001)
    d = ObjectDisplaced(distance_m=0.05, at_s=0.5)
    d.reset(push, 1001)
    before = push.observe()["object_state"][:2].copy()
    assert d.act(push, 0.4) is None
    event = d.act(push, 0.5)
    assert event is not None and "5.0 cm" in event.message
    after = push.observe()["object_state"][:2]
    assert np.linalg.norm(after - before) == pytest.approx(0.05, abs=1e-6)
    heading = float(re.search(r"heading ([+-]\d+) deg", event.message).group(1))  # the move's direction, reported
    moved = np.degrees(np.arctan2(*(after - before)[::-1]))
    assert abs((heading - moved + 180) % 360 - 180) <= 0.5
    assert d.act(push, 0.6) is None  # once


def test_arm_shoved_for_its_duration_then_released(push):
    push.reset(1000)
    d = ArmShoved(force_n=40.0, duration_s=0.1, at_s=0.2)
    d.reset(push, 1000)
    hand = push.shove_body()
    d.act(push, 0.2)
    force = push.data.xfrc_applied[hand, :3]
    assert np.linalg.norm(force) == pytest.approx(40.0) and force[2] == 0.0
    d.act(push, 0.25)
    assert np.linalg.norm(push.data.xfrc_applied[hand]) == pytest.approx(40.0)
    d.act(push, 0.302)
    assert not push.data.xfrc_applied.any()


def test_late_plans_hold_the_previous_target_for_the_delay(push):
    push.reset(1000)
    expert = ExpertDriver(push)
    late = Delayed(expert, 0.1)
    obs = push.observe()
    late.reset(obs, push.goal)
    late.step(obs, 0.0)
    first = late.target(0.0).copy()  # nothing to hold before the first decision
    expert.action = first + 0.1  # the next decision, as the expert would make it at 0.05 s
    late.previous, late.effective = first, 0.05 + 0.1
    np.testing.assert_array_equal(late.target(0.1), first)
    np.testing.assert_array_equal(late.target(0.16), first + 0.1)


def test_late_plans_charge_the_planner_and_leave_its_config_as_it_was(push):
    driver, _ = make_driver("planner", push, shipped_checkpoint("push"), "velocity")
    push.env.episode_seconds = 1.0
    try:
        result = run_episode(push, driver, 1000, disturbance=LatePlans(extra_s=0.2))
    finally:
        push.env.episode_seconds = push.env.task.episode_seconds
    assert min(result.replan_ms) >= 200.0 and result.missed_deadlines >= 3
    assert driver.planner.config.extra_latency_s == 0.0


def test_goal_moved_tells_the_planner_and_moves_the_target_region(push):
    driver, _ = make_driver("planner", push, shipped_checkpoint("push"), "velocity")
    push.env.episode_seconds = 0.5
    try:
        result = run_episode(push, driver, 1000, disturbance=GoalMoved(distance_m=0.06, at_s=0.3))
        target = push.observe()["object_state"][4:6]
        goal_tokens = driver.planner.goal.clone()
        push.reset(1000)
        original = push.observe()["object_state"][4:6]
    finally:
        push.env.episode_seconds = push.env.task.episode_seconds
    assert result.events and "goal moved 6.0 cm" in result.events[0] and result.faults == 0
    assert 0.0 < np.linalg.norm(target - original) <= 0.06 + 1e-9
    driver.planner.reset(push.goal.observation())
    assert not np.allclose(goal_tokens.numpy(), driver.planner.goal.numpy())  # the planner plans to the new goal


def test_camera_shift_moves_the_camera_by_its_distance_and_angle_and_is_put_back():
    env = PandaLoop("push", image_size=64)
    model, cam = env.observed_camera()
    home_pos, home_quat = model.cam_pos[cam].copy(), model.cam_quat[cam].copy()
    nominal = env.reset(1000)["agentview_rgb"]
    frames, poses = [], []
    shift = CameraShift()
    for seed in (1000, 1000, 1001):
        with shift.episode(env, None):
            obs = env.reset(seed)
            shift.reset(env, seed)
            frames.append(shift.observe(obs, 0.0)["agentview_rgb"])
            poses.append((model.cam_pos[cam].copy(), model.cam_quat[cam].copy()))
        np.testing.assert_array_equal(model.cam_pos[cam], home_pos)  # put back after the episode
        np.testing.assert_array_equal(model.cam_quat[cam], home_quat)
    pos, quat = poses[0]
    assert np.linalg.norm(pos - home_pos) == pytest.approx(0.02)
    angle = 2 * np.arccos(min(1.0, abs(float(quat @ home_quat)) / np.linalg.norm(quat)))
    assert angle == pytest.approx(np.deg2rad(2.0), rel=1e-6)
    np.testing.assert_array_equal(frames[0], frames[1])  # the same seed, the same knock
    assert not np.array_equal(frames[0], frames[2])
    assert np.abs(frames[0].astype(int) - nominal.astype(int)).mean() > 1.0  # the first frame sees it
    env.close()
    with pytest.raises(NotApplicableError, match="camera"):
        CameraShift().check(PandaLoop("push"))  # a state policy sees no camera


def test_what_a_task_cannot_take_is_said_before_the_episode():
    reach = PandaLoop("reach")
    with pytest.raises(NotApplicableError, match="displace"):
        run_episode(reach, ExpertDriver(reach), 0, disturbance=ObjectDisplaced())
    reach.close()
    with pytest.raises(SimConfigError, match="unknown disturbance"):
        make_disturbances("noise,earthquake")
    with pytest.raises(SimConfigError, match="distance_m"):
        ObjectDisplaced(distance_m=-1.0)
    twice = make_disturbances("displace,shove", scale=2.0)
    assert twice[0].distance_m == pytest.approx(0.1) and twice[0].at_s == ObjectDisplaced().at_s
    assert twice[1].force_n == pytest.approx(80.0) and twice[1].duration_s == ArmShoved().duration_s


def test_a_family_s_fields_can_be_set_by_name_in_its_units(push):
    early, noise = make_disturbances("goal:at_s=0:distance_m=0.03, noise:object_m=0.01", scale=2.0)
    assert (early.at_s, early.distance_m) == (0.0, 0.03)  # a value given is taken as it is, not scaled
    assert noise.object_m == 0.01 and noise.joint_rad == pytest.approx(2 * SensorNoise().joint_rad)
    push.reset(1000)
    before = push.observe()["object_state"][4:6].copy()
    early.reset(push, 1000)
    event = early.act(push, 0.0)  # from the first frame on
    assert event is not None and early.act(push, 0.05) is None
    moved = event.goal.state["object_state"][4:6]
    assert np.linalg.norm(moved - before) == pytest.approx(0.03, abs=1e-6)
    for bad, said in (("goal:at=1", "at_s, distance_m"), ("goal:at_s", "not field=value"),
                      ("goal:at_s=soon", "must be a number, got 'soon'"), ("goal:at_s=-1", "at_s must be"),
                      ("goal,goal:at_s=0", "more than once")):  # fmt: skip
        with pytest.raises(SimConfigError, match=said):
            make_disturbances(bad)


@pytest.mark.slow
def test_bench_robust_end_to_end_the_planner_survives_stale_observations(tmp_path):
    """One disturbance through ``odeplan bench robust`` on a few seeds: the shipped Push planner
    succeeds within every limit (measured 17/20 on seeds 1000–1019 under this disturbance)."""
    import json

    from odeplan.cli import main

    report = tmp_path / "robust.json"
    assert main(["bench", "robust", "--task", "push", "--disturbances", "stale", "--episodes", "4", "--json",
                 str(report), "--latency-ms", "2", "--quiet"]) == 0  # fmt: skip
    result = json.loads(report.read_text())
    assert result["latency"] == "fixed 2.0 ms"
    stale = result["disturbances"]["stale"]
    assert stale["applicable"] and stale["magnitudes"] == {"share": 0.3}
    assert stale["success_rate"] >= 0.75 and stale["limit_violations"] == 0 and stale["diverged"] == 0
    assert stale["violation_seeds"] == {} and set(stale["failed_seeds"]) <= {1000, 1001, 1002, 1003}
    assert result["nominal"]["limit_violations"] == 0


def test_bench_robust_says_each_seeds_move_so_failures_can_be_read_by_direction(tmp_path):
    """``events_by_seed``: every displaced episode's event, with the heading drawn from its seed."""
    import json
    import zlib

    from odeplan.cli import main

    report = tmp_path / "robust.json"
    assert main(["bench", "robust", "--task", "gym:Pusher-v5", "--policy", "expert", "--disturbances", "displace",
                 "--episodes", "2", "--seed", "1001", "--json", str(report), "--quiet"]) == 0  # fmt: skip
    row = json.loads(report.read_text())["disturbances"]["displace"]
    assert set(row["events_by_seed"]) == {"1001", "1002"}
    for seed, (message,) in row["events_by_seed"].items():
        angle = np.random.default_rng([int(seed), zlib.crc32(b"displace")]).uniform(-np.pi, np.pi)  # its stream
        assert f"heading {np.degrees(angle):+.0f} deg" in message, message
