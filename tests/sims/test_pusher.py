"""Gymnasium's Pusher-v5 with the project's QP tracker driving its torque-controlled arm."""

from __future__ import annotations

import numpy as np
import pytest

from sims.exceptions import InvalidActionError
from sims.pusher import EPISODE_FRAMES, PusherEnv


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
    assert pusher.limit_violations == 0 and not terminated and not truncated
    assert set(pusher.qp_status) <= {"solved", "solved (unconstrained)"}
    assert np.isfinite(pusher.episode_return) and pusher.episode_return == pytest.approx(sum(returns))
    beyond = np.full(7, 10.0)  # far outside every joint range: clipped, and the arm stays inside
    for _ in range(EPISODE_FRAMES - 40):
        _, _, _, truncated, _ = pusher.step(beyond)
    assert truncated and pusher.limit_violations == 0
    with pytest.raises(InvalidActionError, match="7 finite joint positions"):
        pusher.step(np.zeros(8))
