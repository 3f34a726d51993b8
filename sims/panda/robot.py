"""The Panda as the controllers see it, built from the scene's names and Franka's limits."""

from __future__ import annotations

import mujoco
import numpy as np

from controllers import Arm, DiffIK, GripperSpec, IKConfig, QPTracker, TrackerConfig
from sims.panda import scene

# A comfortable start: gripper 0.40 m in front of the base, 0.47 m up, pointing down.
HOME = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785])
# Gripper pointing down (hand z = world −z), fingers closing along world y.
DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def panda_arm(model: mujoco.MjModel) -> Arm:
    return Arm(
        model,
        scene.ARM_JOINTS,
        scene.ARM_ACTUATORS,
        np.array(scene.VELOCITY_LIMITS),
        site=scene.GRIP_SITE,
        gripper=GripperSpec(scene.FINGER_JOINTS, scene.GRIPPER_ACTUATOR, scene.GRIPPER_MAX_OPENING),
    )


def panda_tracker(arm: Arm, config: TrackerConfig | None = None) -> QPTracker:
    return QPTracker(arm, config or TrackerConfig(dt=scene.PHYSICS_DT))


def panda_ik(arm: Arm, dt: float) -> DiffIK:
    return DiffIK(arm, IKConfig(dt=dt))


def down_with_yaw(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of the gripper pointing down, turned by ``yaw`` [rad] about world z."""
    turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, turn, DOWN)
    return out
