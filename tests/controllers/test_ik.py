"""Differential IK: converges on reachable poses and never leaves the joint ranges."""

from __future__ import annotations

import numpy as np
import pytest

from controllers import DiffIK, IKConfig, InputError, PoseTarget
from controllers.ik import orientation_error
from sims.panda.robot import HOME, down_with_yaw


@pytest.mark.parametrize("goal", [(0.5, 0.2, 0.2), (0.35, -0.25, 0.1), (0.6, 0.0, 0.35)])
def test_reaches_pose_within_tolerance(panda, goal):
    _, _, arm = panda
    ik = DiffIK(arm, IKConfig(dt=0.1))
    target = PoseTarget(np.array(goal), down_with_yaw(0.4))
    q = HOME.copy()
    for _ in range(60):
        q = ik.solve(q, target, posture=HOME).q
    pos, quat, _, _ = ik.forward(q)
    assert np.linalg.norm(pos - goal) < 1e-3
    assert np.linalg.norm(orientation_error(target.quat, quat)) < 1e-2


def test_unreachable_target_keeps_joints_in_range_and_steps_bounded(panda):
    _, _, arm = panda
    config = IKConfig(dt=0.05)
    ik = DiffIK(arm, config)
    q = HOME.copy()
    for _ in range(200):
        new = ik.solve(q, PoseTarget(np.array([2.0, 1.5, -0.5]))).q
        assert np.all(np.abs(new - q) <= arm.velocity_limits * config.dt + 1e-4)
        q = new
        assert np.all(q >= arm.q_min + config.position_margin - 1e-4)
        assert np.all(q <= arm.q_max - config.position_margin + 1e-4)


def test_bad_inputs_raise(panda):
    _, _, arm = panda
    ik = DiffIK(arm)
    with pytest.raises(InputError, match="target position"):
        ik.solve(HOME, PoseTarget(np.array([0.5, np.nan, 0.2])))
    with pytest.raises(InputError, match="quat"):
        ik.solve(HOME, PoseTarget(np.array([0.5, 0.0, 0.2]), np.zeros(4)))
    with pytest.raises(InputError, match="7 finite joint positions"):
        ik.solve(np.zeros(5), PoseTarget(np.array([0.5, 0.0, 0.2])))


def test_unconstrained_shortcut_is_the_solvers_optimum_and_steps_aside_at_the_bounds(panda):
    """Inside the bounds the closed-form step is the QP's optimum: its cost is no higher than
    OSQP's on the same QP and it moves the hand as OSQP's does (OSQP's 1e-5 tolerance leaves
    centiradians undecided along the arm's redundant direction, weighted 1e-4). Where a bound
    is active the shortcut is not taken and the step stays within it."""
    _, _, arm = panda
    fast, slow = DiffIK(arm, IKConfig(dt=0.05)), DiffIK(arm, IKConfig(dt=0.05, unconstrained_shortcut=False))
    q = HOME.copy()
    taken = 0
    for k in range(60):
        goal = np.array([0.45 + 0.1 * np.sin(0.3 * k), 0.1 * np.cos(0.2 * k), 0.2 + 0.05 * np.sin(0.5 * k)])
        target = PoseTarget(goal, down_with_yaw(0.2 * np.sin(0.1 * k)))
        a, b = fast.solve(q, target, posture=HOME), slow.solve(q, target, posture=HOME)
        assert b.status == "solved"
        problem = slow.build(q, target, posture=HOME)
        assert problem.violation(a.q - q) < 1e-4
        if a.status == "solved (unconstrained)":
            taken += 1
            assert problem.violation(a.q - q) == 0.0
            assert problem.cost(a.q - q) <= problem.cost(b.q - q) + 1e-9
            jp = slow.forward(q)[2]
            assert np.max(np.abs(jp @ (a.q - b.q))) < 1e-4  # [m] the same hand motion
        q = a.q
    assert taken >= 25  # both branches run: 32 of the 60 steps take the shortcut
    far = fast.solve(HOME, PoseTarget(np.array([2.0, 1.5, -0.5])), posture=HOME)
    assert far.status == "solved"  # the step bound is active: OSQP's answer, not the shortcut
    assert np.all(np.abs(far.q - HOME) <= arm.velocity_limits * 0.05 + 1e-4)
