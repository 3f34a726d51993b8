"""Push: slide a block over the table into a green target region."""

from __future__ import annotations

import mujoco
import numpy as np

from sims.panda.tasks.base import GoalPose, Task, joint_dof, joint_qpos, place_free_body, quat_yaw, yaw_quat

HALF = 0.025  # [m] half the block's side
HALF_HEIGHT = 0.02  # [m] half its height: low enough to pass under the hand when it tips


class Push(Task):
    name = "push"
    instruction = "push the blue block into the green target region"
    episode_seconds = 10.0
    object_state_dim = 6  # block x, y, z, yaw; target x, y
    object_units = ("m", "m", "m", "rad", "m", "m")
    tolerance = 0.04  # [m] block centre to target centre

    def objects_xml(self) -> str:
        return f"""
    <body name="push_block" pos="0.5 0 {HALF_HEIGHT}">
      <freejoint name="push_block_joint"/>
      <geom class="object" type="box" size="{HALF} {HALF} {HALF_HEIGHT}" mass="0.2" rgba="0.15 0.3 0.85 1"
            friction="0.6 0.01 0.001"/>
    </body>
    <body name="push_target" mocap="true" pos="0.6 0 0.001">
      <geom class="marker" type="cylinder" size="{self.tolerance} 0.001" rgba="0.1 0.8 0.2 1"/>
    </body>"""

    def bind(self, model: mujoco.MjModel) -> None:
        self._qpos = joint_qpos(model, "push_block_joint")
        self._dof = joint_dof(model, "push_block_joint")
        self._mocap = int(model.body_mocapid[model.body("push_target").id])

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        start = np.array([rng.uniform(0.42, 0.55), rng.uniform(-0.15, 0.15)])
        angle = rng.uniform(-np.pi / 2, np.pi / 2)
        target = start + rng.uniform(0.12, 0.2) * np.array([np.cos(angle), np.sin(angle)])
        target = np.clip(target, [0.40, -0.28], [0.70, 0.28])
        yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        data.qpos[self._qpos : self._qpos + 7] = [*start, HALF_HEIGHT, *yaw_quat(yaw)]
        data.mocap_pos[self._mocap] = [*target, 0.001]

    def block(self, data: mujoco.MjData) -> np.ndarray:
        """x, y, z [m] and yaw [rad] of the block."""
        q = data.qpos[self._qpos : self._qpos + 7]
        return np.array([*q[:3], quat_yaw(q[3:])])

    def target(self, data: mujoco.MjData) -> np.ndarray:
        return data.mocap_pos[self._mocap, :2].copy()

    def object_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate([self.block(data), self.target(data)])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        b = self.block(data)
        return bool(np.linalg.norm(b[:2] - self.target(data)) < self.tolerance and b[2] < 2 * HALF_HEIGHT)

    def apply_goal(self, model: mujoco.MjModel, data: mujoco.MjData) -> GoalPose:
        t = self.target(data)
        start = data.qpos[self._qpos : self._qpos + 2].copy()
        data.qpos[self._qpos : self._qpos + 3] = [*t, HALF_HEIGHT]
        away = start - t
        away = away / max(np.linalg.norm(away), 1e-9)
        return GoalPose(np.array([*(t + away * (HALF + 0.03)), 0.03]), 0.0, 0.0)

    def displace(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        xy = np.clip(data.qpos[self._qpos : self._qpos + 2] + offset, [0.32, -0.35], [0.75, 0.35])
        place_free_body(data, self._qpos, self._dof, xy)
        return True

    def move_goal(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        data.mocap_pos[self._mocap, :2] = np.clip(self.target(data) + offset, [0.40, -0.28], [0.70, 0.28])
        return True

    def pose_objects(self, model: mujoco.MjModel, data: mujoco.MjData, object_state: np.ndarray) -> bool:
        x, y, z, yaw, tx, ty = object_state
        data.qpos[self._qpos : self._qpos + 7] = [x, y, z, *yaw_quat(yaw)]
        data.mocap_pos[self._mocap, :2] = [tx, ty]
        return True
