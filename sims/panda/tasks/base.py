"""What a task is: its objects, how an episode starts, its goal and its success test.

A task knows nothing of the robot's controller. ``bind`` caches the ids it
needs once the model is compiled; the rest reads or writes an ``MjData``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class GoalPose:
    """Where the gripper is in the goal configuration: position (3,) [m], yaw [rad]
    about world z (pointing down), opening [m]."""

    position: np.ndarray
    yaw: float = 0.0
    opening: float = 0.0


class Task(ABC):
    """One manipulation task on the table in front of the Panda."""

    name: str
    instruction: str
    episode_seconds: float
    object_state_dim: int
    object_units: tuple[str, ...] = ()  # per object_state value: 'm' (a position) or 'rad' (an angle)

    @abstractmethod
    def objects_xml(self) -> str:
        """MJCF bodies of the task's objects and markers."""

    @abstractmethod
    def bind(self, model: mujoco.MjModel) -> None:
        """Cache the ids of the task's bodies and joints."""

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects and the goal for a new episode (may move static bodies)."""

    @abstractmethod
    def object_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Privileged object state (object_state_dim,)."""

    @abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is done in this state."""

    @abstractmethod
    def apply_goal(self, model: mujoco.MjModel, data: mujoco.MjData) -> GoalPose:
        """Put the objects of ``data`` into the goal configuration of this episode and say
        where the gripper is then; the environment poses the arm there."""

    # --- disturbances (``sims.core.disturbances``): the world changed mid-episode ------------
    def displace(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        """Move the task's object by ``offset`` (2,) [m] over the table, as a nudge would (at
        rest there); False when the task has none to move."""
        return False

    def move_goal(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        """Move the goal (a target region, a plate) by ``offset`` (2,) [m]; False when it cannot."""
        return False

    # --- drawing a state (``sims.panda.state_view``): the scene an observation describes ------
    def pose_objects(self, model: mujoco.MjModel, data: mujoco.MjData, object_state: np.ndarray) -> bool:
        """Put the objects and the goal where ``object_state`` (object_state_dim,) says, the
        inverse of ``object_state`` (for drawing a predicted state, not for simulating on);
        False when the task cannot."""
        return False


def place_free_body(data: mujoco.MjData, qpos: int, dof: int, xy: np.ndarray, z: float | None = None) -> None:
    """Put the free body at ``qpos`` to ``xy`` (and ``z``), at rest, keeping its orientation."""
    data.qpos[qpos : qpos + 2] = xy
    if z is not None:
        data.qpos[qpos + 2] = z
    data.qvel[dof : dof + 6] = 0.0


def joint_qpos(model: mujoco.MjModel, name: str) -> int:
    return int(model.jnt_qposadr[model.joint(name).id])


def joint_dof(model: mujoco.MjModel, name: str) -> int:
    return int(model.jnt_dofadr[model.joint(name).id])


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(quat: np.ndarray) -> float:
    """Yaw [rad] about world z of a body that stays upright."""
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
