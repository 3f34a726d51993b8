"""Drawer: grasp the handle of a drawer and pull it open."""

from __future__ import annotations

import mujoco
import numpy as np

from sims.panda.tasks.base import GoalPose, Task, joint_dof, joint_qpos

OPEN = 0.12  # [m] pulled out at least this far
TRAVEL = 0.2  # [m] the drawer's full travel
HANDLE_Z = 0.09  # [m] height of the handle bar
HANDLE_OFFSET = 0.06  # [m] bar in front of the drawer face


class Drawer(Task):
    name = "drawer"
    instruction = "open the drawer"
    episode_seconds = 10.0
    object_state_dim = 4  # handle x, y, z; drawer opening
    object_units = ("m", "m", "m", "m")

    def objects_xml(self) -> str:
        # An open-top cabinet that collides only with the arm; the drawer slides inside it on its joint.
        shell = 'contype="4" conaffinity="2" rgba="0.55 0.35 0.2 1"'
        drawer = 'contype="1" conaffinity="2" rgba="0.75 0.55 0.35 1"'
        return f"""
    <body name="cabinet" pos="0.75 0 0">
      <geom type="box" size="0.13 0.17 0.005" pos="0 0 0.02" {shell}/>
      <geom type="box" size="0.13 0.005 0.055" pos="0 0.165 0.07" {shell}/>
      <geom type="box" size="0.13 0.005 0.055" pos="0 -0.165 0.07" {shell}/>
      <geom type="box" size="0.005 0.17 0.055" pos="0.125 0 0.07" {shell}/>
      <body name="drawer" pos="0 0 0">
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {TRAVEL}" damping="8"
               frictionloss="0.5" armature="0.05"/>
        <geom type="box" size="0.12 0.15 0.005" pos="0 0 0.03" mass="0.5" {drawer}/>
        <geom type="box" size="0.005 0.15 0.045" pos="-0.12 0 0.07" mass="0.3" {drawer}/>
        <geom type="box" size="0.005 0.15 0.03" pos="0.11 0 0.06" mass="0.1" {drawer}/>
        <geom type="box" size="0.12 0.005 0.03" pos="0 0.145 0.06" mass="0.1" {drawer}/>
        <geom type="box" size="0.12 0.005 0.03" pos="0 -0.145 0.06" mass="0.1" {drawer}/>
        <geom name="handle_bar" type="capsule" size="0.008"
              fromto="{-0.125 - HANDLE_OFFSET} -0.06 {HANDLE_Z} {-0.125 - HANDLE_OFFSET} 0.06 {HANDLE_Z}"
              mass="0.05" contype="1" conaffinity="2" rgba="0.8 0.8 0.82 1"/>
        <geom type="capsule" fromto="-0.125 -0.06 {HANDLE_Z} {-0.125 - HANDLE_OFFSET} -0.06 {HANDLE_Z}" size="0.007"
              mass="0.01" contype="1" conaffinity="2" rgba="0.8 0.8 0.82 1"/>
        <geom type="capsule" fromto="-0.125 0.06 {HANDLE_Z} {-0.125 - HANDLE_OFFSET} 0.06 {HANDLE_Z}" size="0.007"
              mass="0.01" contype="1" conaffinity="2" rgba="0.8 0.8 0.82 1"/>
        <site name="handle" pos="{-0.125 - HANDLE_OFFSET} 0 {HANDLE_Z}" size="0.005" group="4"/>
      </body>
    </body>"""

    def bind(self, model: mujoco.MjModel) -> None:
        self._cabinet = model.body("cabinet").id
        self._slide = joint_qpos(model, "drawer_slide")
        self._slide_dof = joint_dof(model, "drawer_slide")
        self._handle = model.site("handle").id

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        model.body_pos[self._cabinet] = [rng.uniform(0.72, 0.8), rng.uniform(-0.15, 0.15), 0.0]
        data.qpos[self._slide] = rng.uniform(0.0, 0.03)

    def opening(self, data: mujoco.MjData) -> float:
        return float(data.qpos[self._slide])

    def handle(self, data: mujoco.MjData) -> np.ndarray:
        return data.site_xpos[self._handle].copy()

    def object_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.array([*self.handle(data), self.opening(data)])

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return self.opening(data) >= OPEN

    def apply_goal(self, model: mujoco.MjModel, data: mujoco.MjData) -> GoalPose:
        data.qpos[self._slide] = OPEN + 0.04
        mujoco.mj_kinematics(model, data)
        return GoalPose(self.handle(data), np.pi / 2, 0.016)

    def displace(self, model: mujoco.MjModel, data: mujoco.MjData, offset: np.ndarray) -> bool:
        """The drawer pushed back in by the length of ``offset``."""
        data.qpos[self._slide] = max(0.0, float(data.qpos[self._slide]) - float(np.linalg.norm(offset)))
        data.qvel[self._slide_dof] = 0.0
        return True

    def pose_objects(self, model: mujoco.MjModel, data: mujoco.MjData, object_state: np.ndarray) -> bool:
        hx, hy, _, opening = object_state  # the handle is the cabinet's, moved out by the opening
        model.body_pos[self._cabinet, :2] = [hx + 0.125 + HANDLE_OFFSET + opening, hy]
        data.qpos[self._slide] = np.clip(opening, 0.0, TRAVEL)
        return True
