"""PickPlace: pick up a cube and put it down on a plate."""

from __future__ import annotations

import mujoco
import numpy as np

from sims.panda.tasks.base import GoalPose, Task, joint_dof, joint_qpos, place_free_body, quat_yaw, yaw_quat

HALF = 0.02  # [m] half the cube's side
PLATE_RADIUS = 0.07  # [m]
PLATE_TOP = 0.01  # [m] height of the plate's surface


class PickPlace(Task):
    name = "pickplace"
    instruction = "put the red cube on the plate"
    episode_seconds = 10.0
    object_state_dim = 6  # cube x, y, z, yaw; plate x, y
    object_units = ("m", "m", "m", "rad", "m", "m")

    def objects_xml(self) -> str:
        return f"""
    <body name="pick_cube" pos="0.5 0 {HALF}">
      <freejoint name="pick_cube_joint"/>
      <geom class="object" type="box" size="{HALF} {HALF} {HALF}" mass="0.1" rgba="0.85 0.2 0.15 1"
            friction="1.2 0.02 0.002"/>
    </body>
    <body name="plate" pos="0.5 0.2 {PLATE_TOP / 2}">
      <geom class="object" type="cylinder" size="{PLATE_RADIUS} {PLATE_TOP / 2}" rgba="0.9 0.9 0.85 1"/>
    </body>"""

    def bind(self, model: mujoco.MjModel) -> None:
        self._qpos = joint_qpos(model, "pick_cube_joint")
        self._dof = joint_dof(model, "pick_cube_joint")
        self._plate = model.body("plate").id

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        while True:
            cube = np.array([rng.uniform(0.42, 0.6), rng.uniform(-0.2, 0.2)])
            plate = np.array([rng.uniform(0.42, 0.6), rng.uniform(-0.22, 0.22)])
            if np.linalg.norm(cube - plate) > PLATE_RADIUS + 0.08:
                break
        yaw = rng.uniform(-np.pi / 4, np.pi / 4)
        data.qpos[self._qpos : self._qpos + 7] = [*cube, HALF, *yaw_quat(yaw)]
        model.body_pos[self._plate] = [*plate, PLATE_TOP / 2]

    def cube(self, data: mujoco.MjData) -> np.ndarray:
        q = data.qpos[self._qpos : self._qpos + 7]
        return np.array([*q[:3], quat_yaw(q[3:])])

    def plate(self, model: mujoco.MjModel) -> np.ndarray:
        return model.body_pos[self._plate, :2].copy()

    def object_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate([self.cube(data), self.plate(model)])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        c = self.cube(data)
        on_plate = np.linalg.norm(c[:2] - self.plate(model)) < PLATE_RADIUS - 0.02
        resting = c[2] < PLATE_TOP + HALF + 0.01
        return bool(on_plate and resting)

    def apply_goal(self, model: mujoco.MjModel, data: mujoco.MjData) -> GoalPose:
        p = self.plate(model)
        data.qpos[self._qpos : self._qpos + 7] = [*p, PLATE_TOP + HALF, 1.0, 0.0, 0.0, 0.0]
        return GoalPose(np.array([*p, PLATE_TOP + 2 * HALF + 0.08]), 0.0, 0.08)

    def displace(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        """The cube moved on the table, or knocked out of the gripper onto it."""
        xy = np.clip(data.qpos[self._qpos : self._qpos + 2] + offset, [0.35, -0.3], [0.68, 0.3])
        place_free_body(data, self._qpos, self._dof, xy, z=HALF)
        return True

    def move_goal(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        model.body_pos[self._plate, :2] = np.clip(self.plate(model) + offset, [0.42, -0.22], [0.6, 0.22])
        return True

    def pose_objects(self, model: mujoco.MjModel, data: mujoco.MjData, object_state: np.ndarray) -> bool:
        x, y, z, yaw, px, py = object_state
        data.qpos[self._qpos : self._qpos + 7] = [x, y, z, *yaw_quat(yaw)]
        model.body_pos[self._plate, :2] = [px, py]
        return True
