"""Way (b): Meta-World's Sawyer torque-driven by the QP tracker, Meta-World's success test unchanged."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")  # in the dev and metaworld extras: CI has it

from sims.core.drivers import ExpertDriver
from sims.core.frame_env import FrameLoop
from sims.core.loop import run_episode
from sims.exceptions import InvalidActionError, UnknownTaskError
from sims.metaworld.mocap import MetaWorldEnv
from sims.metaworld.torque import TORQUE_LIMITS, TorqueSawyerEnv
from sims.registry import check_task


@pytest.fixture(scope="module")
def reach():
    env = TorqueSawyerEnv("metaworld-torque:reach-v3")
    yield env
    env.close()


def test_after_the_reset_the_motors_carry_the_arm_from_where_the_mocap_put_it(reach):
    """The scene and the hand are Meta-World's (the same seed gives the same hand and objects
    as the mocap-driven task); the weld is then off and every joint inside its range."""
    obs, _ = reach.reset(1000)
    mocap = MetaWorldEnv("metaworld:reach-v3", image_size=0)
    try:
        reference, _ = mocap.reset(1000)
    finally:
        mocap.close()
    np.testing.assert_allclose(obs["ee_pos"], reference["ee_pos"], atol=2e-3)
    np.testing.assert_allclose(obs["object_state"], reference["object_state"], atol=1e-6)
    assert not reach.data.eq_active.any()
    assert np.all(obs["joint_states"] > reach.arm.q_min) and np.all(obs["joint_states"] < reach.arm.q_max)
    np.testing.assert_allclose(reach.arm.tau_max, TORQUE_LIMITS)
    before = obs["ee_pos"].copy()
    for _ in range(40):  # holding the joints still: the hand stays (the tracker carries gravity)
        obs, *_ = reach.step(reach.hold_target(obs))
    assert np.linalg.norm(obs["ee_pos"] - before) < 0.01
    with pytest.raises(InvalidActionError, match="8 finite values"):
        reach.step(np.zeros(4))


def test_the_scripted_policy_reaches_torque_driven_within_every_limit(reach):
    for seed in (1000, 1001):
        loop = FrameLoop(reach)
        result = run_episode(loop, ExpertDriver(loop), seed)
        assert result.success and result.time_to_success is not None
        assert result.limit_violations == 0 and result.faults == 0
        # OSQP runs out of iterations on a few steps in a thousand here (2 of 5770 over four
        # episodes, with the cold retry); braking within the torque limits holds those steps.
        steps = sum(result.qp_status.values())
        solved = result.qp_status["solved"] + result.qp_status["solved (unconstrained)"]
        assert steps > 500 and solved >= 0.995 * steps


def test_torque_task_names():
    assert check_task("metaworld-torque:drawer-open-v3") == "metaworld-torque:drawer-open-v3"
    with pytest.raises(UnknownTaskError, match="pushh"):
        check_task("metaworld-torque:pushh-v3")


def test_the_gripper_closes_only_once_the_hand_has_caught_up(reach):
    reach.reset(1000)
    hand = reach.data.xpos[reach.hand].copy()
    far, near = hand + np.array([0.0, 0.0, -0.05]), hand + np.array([0.0, 0.0, -0.005])
    assert reach._gripper(0.6, far) == -1.0  # still on its way: kept open
    assert reach._gripper(0.6, near) == 0.6  # caught up: closes
    assert reach._gripper(0.6, far) == 0.6  # and stays closed while the hand moves on
    assert reach._gripper(-1.0, far) == -1.0  # the policy opens
    assert reach._gripper(0.6, far) == -1.0
