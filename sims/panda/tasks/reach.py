"""Reach: bring the gripper to a point in the air (a red marker)."""

from __future__ import annotations

import mujoco
import numpy as np

from sims.panda import scene
from sims.panda.tasks.base import GoalPose, Task


class Reach(Task):
    name = "reach"
    instruction = "move the gripper to the red marker"
    episode_seconds = 4.0
    object_state_dim = 3
    object_units = ("m", "m", "m")
    tolerance = 0.03  # [m]
    low = np.array([0.35, -0.25, 0.10])
    high = np.array([0.60, 0.25, 0.35])

    def objects_xml(self) -> str:
        return """
    <body name="reach_goal" mocap="true" pos="0.5 0 0.2">
      <geom class="marker" type="sphere" size="0.02" rgba="0.9 0.1 0.1 1"/>
    </body>"""

    def bind(self, model: mujoco.MjModel) -> None:
        self._mocap = int(model.body_mocapid[model.body("reach_goal").id])
        self._site = model.site(scene.GRIP_SITE).id

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        data.mocap_pos[self._mocap] = rng.uniform(self.low, self.high)

    def goal_position(self, data: mujoco.MjData) -> np.ndarray:
        return data.mocap_pos[self._mocap].copy()

    def object_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return self.goal_position(data)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return bool(np.linalg.norm(data.site_xpos[self._site] - self.goal_position(data)) < self.tolerance)

    def apply_goal(self, model: mujoco.MjModel, data: mujoco.MjData) -> GoalPose:
        return GoalPose(self.goal_position(data), 0.0, 0.0)

    def move_goal(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        data.mocap_pos[self._mocap, :2] = np.clip(self.goal_position(data)[:2] + offset, self.low[:2], self.high[:2])
        return True

    def pose_objects(self, model: mujoco.MjModel, data: mujoco.MjData, object_state: np.ndarray) -> bool:
        data.mocap_pos[self._mocap] = object_state
        return True
