"""Scripted experts: privileged state → end-effector waypoints → joint targets.

Each expert is a small state machine over phases. Every frame it picks a
waypoint for the gripper (position, yaw, opening), moves a commanded pose
toward it at a bounded speed, and turns that pose into joint targets with
differential IK from the last commanded joints. The targets are the action of
``TargetTracking``, so a demonstration's actions are proprioceptive targets.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from controllers import DiffIK, IKConfig, PoseTarget
from sims.env import PandaEnv
from sims.robot import HOME, down_with_yaw
from sims.tasks.drawer import Drawer
from sims.tasks.pickplace import HALF as CUBE_HALF
from sims.tasks.pickplace import PLATE_TOP, PickPlace
from sims.tasks.push import HALF as BLOCK_HALF
from sims.tasks.push import HALF_HEIGHT as BLOCK_HALF_HEIGHT
from sims.tasks.push import Push
from sims.tasks.reach import Reach

OPEN, CLOSED = 0.08, 0.0  # [m] gripper openings
HANDLE_OPEN = 0.05  # [m] wide enough for the handle bar, clear of the drawer face
SAFE_Z = 0.12  # [m] travel height above the table


@dataclass
class Waypoint:
    """Where the gripper should go: position (3,) [m], yaw [rad], opening [m], speed [m/s]."""

    position: np.ndarray
    yaw: float = 0.0
    opening: float = CLOSED
    speed: float = 0.25


class Expert(ABC):
    """Turns waypoints into joint targets; subclasses choose the waypoints."""

    max_yaw_rate = 2.0  # [rad/s]
    leash = 0.03  # [m] the commanded pose stays this close to the gripper (contact)

    def __init__(self, env: PandaEnv, frame_rate: float = 20.0) -> None:
        self.env = env
        self.dt = 1.0 / frame_rate
        self.ik = DiffIK(env.arm, IKConfig(dt=self.dt))
        self.phase = "start"
        self.timer = 0

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.q_cmd = obs["joint_states"].copy()
        self.p_cmd = obs["ee_pos"].copy()
        self.yaw_cmd = 0.0
        self.phase = self.first_phase
        self.timer = 0

    first_phase = "start"

    def go(self, phase: str) -> None:
        self.phase, self.timer = phase, 0

    @abstractmethod
    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        """The waypoint of this frame (may change ``self.phase``)."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint targets (7,) [rad] and gripper opening [m] as one (8,) action."""
        wp = self.waypoint(obs)
        self.timer += 1
        step = wp.position - self.p_cmd
        limit = wp.speed * self.dt
        norm = float(np.linalg.norm(step))
        self.p_cmd = self.p_cmd + (step if norm <= limit else step * (limit / norm))
        ahead = self.p_cmd - obs["ee_pos"]
        dist = float(np.linalg.norm(ahead))
        if dist > self.leash:  # blocked by contact: do not wind up a large tracking error
            self.p_cmd = obs["ee_pos"] + ahead * (self.leash / dist)
        dyaw = (wp.yaw - self.yaw_cmd + np.pi) % (2 * np.pi) - np.pi
        self.yaw_cmd += float(np.clip(dyaw, -self.max_yaw_rate * self.dt, self.max_yaw_rate * self.dt))
        target = PoseTarget(self.p_cmd, down_with_yaw(self.yaw_cmd))
        for _ in range(2):
            self.q_cmd = self.ik.solve(self.q_cmd, target, posture=HOME).q
        return np.concatenate([self.q_cmd, [wp.opening]])


def near(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    return bool(np.linalg.norm(np.asarray(a) - np.asarray(b)) < tol)


class ReachExpert(Expert):
    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        return Waypoint(obs["object_state"][:3], speed=0.3)


class PushExpert(Expert):
    """Get behind the block on the line to the target, lower, push; realign when off the line."""

    first_phase = "approach"
    push_z = 0.02  # [m]
    standoff = BLOCK_HALF * np.sqrt(2) + 0.025  # [m] clear of the block's corners

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee = obs["object_state"], obs["ee_pos"]
        block, target = s[:2], s[4:6]
        d = target - block
        u = d / max(float(np.linalg.norm(d)), 1e-9)
        behind = block - u * self.standoff
        # The hand is long along the finger axis: keep that axis across the push.
        yaw = float((np.arctan2(u[1], u[0]) + np.pi / 2) % np.pi - np.pi / 2)
        rel = ee[:2] - block
        along = float(rel @ u)
        lateral = float(np.linalg.norm(rel - along * u))
        if self.phase == "push":
            if lateral > 0.02 or along > -BLOCK_HALF or obs["object_state"][2] > 1.5 * BLOCK_HALF_HEIGHT:
                self.go("lift")
            else:
                return Waypoint(np.array([*(block + u * 0.05), self.push_z]), yaw, speed=0.1)
        if self.phase == "lift":
            if ee[2] > SAFE_Z - 0.02:
                self.go("approach")
            return Waypoint(np.array([*ee[:2], SAFE_Z]), yaw)
        if self.phase == "approach":
            if near(ee[:2], behind, 0.01) and abs(self.yaw_cmd - yaw) < 0.1:
                self.go("descend")
            return Waypoint(np.array([*behind, SAFE_Z]), yaw)
        # descend
        if ee[2] < self.push_z + 0.01:
            self.go("push")
        if not near(ee[:2], behind, 0.02):
            self.go("approach")
        return Waypoint(np.array([*behind, self.push_z]), yaw, speed=0.15)


def _grasp_yaw(yaw: float) -> float:
    """The gripper yaw in [−π/4, π/4] that lines the fingers up with a cube's faces."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class PickPlaceExpert(Expert):
    """Above the cube, open, descend, close, lift, carry over the plate, lower, release."""

    first_phase = "above"

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee, grip = obs["object_state"], obs["ee_pos"], float(obs["gripper_states"].sum())
        cube, plate = s[:3], s[4:6]
        yaw = _grasp_yaw(float(s[3]))
        p = self.phase
        if p == "above":
            if near(ee[:2], cube[:2], 0.008) and self.timer > 3:
                self.go("descend")
            return Waypoint(np.array([*cube[:2], SAFE_Z]), yaw, OPEN)
        if p == "descend":
            if ee[2] < cube[2] + 0.008:
                self.go("grasp")
            return Waypoint(np.array([*cube[:2], cube[2]]), yaw, OPEN, speed=0.15)
        if p == "grasp":
            if self.timer > 8:
                self.go("lift")
            return Waypoint(np.array([*cube[:2], cube[2]]), yaw, CLOSED)
        held = grip > CUBE_HALF and cube[2] > CUBE_HALF + 0.01
        if p == "lift":
            if ee[2] > SAFE_Z - 0.01:
                self.go("carry" if held else "above")
            return Waypoint(np.array([*ee[:2], SAFE_Z + 0.03]), yaw, CLOSED, speed=0.2)
        if p == "carry":
            if not held:
                self.go("above")
            elif near(ee[:2], plate, 0.008):
                self.go("lower")
            return Waypoint(np.array([*plate, SAFE_Z + 0.03]), yaw, CLOSED)
        if p == "lower":
            if cube[2] < PLATE_TOP + CUBE_HALF + 0.006:
                self.go("release")
            return Waypoint(np.array([*plate, PLATE_TOP + CUBE_HALF + 0.002]), yaw, CLOSED, speed=0.15)
        if p == "release":
            if self.timer > 6:
                self.go("retreat")
            return Waypoint(np.array([*plate, PLATE_TOP + CUBE_HALF + 0.002]), yaw, OPEN)
        return Waypoint(np.array([*plate, SAFE_Z]), yaw, OPEN)


ABOVE_HANDLE = np.array([0.0, 0.0, 0.08])  # [m]
PULL = np.array([-0.06, 0.0, 0.0])  # [m] lead of the pull waypoint, toward the robot


class DrawerExpert(Expert):
    """Over the handle with the fingers across the bar, down, close, pull back."""

    first_phase = "approach"
    yaw = np.pi / 2

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee = obs["object_state"], obs["ee_pos"]
        handle = s[:3]
        p = self.phase
        if p == "approach":
            if near(ee, handle + ABOVE_HANDLE, 0.01) and abs(self.yaw_cmd - self.yaw) < 0.05:
                self.go("descend")
            return Waypoint(handle + ABOVE_HANDLE, self.yaw, HANDLE_OPEN)
        if p == "descend":
            if near(ee, handle, 0.008) or (self.timer > 30 and near(ee, handle, 0.015)):
                self.go("grasp")
            return Waypoint(handle, self.yaw, HANDLE_OPEN, speed=0.1)
        if p == "grasp":
            if self.timer > 8:
                self.go("pull")
            return Waypoint(handle, self.yaw, CLOSED)
        if not near(ee, handle, 0.03):  # slipped off the handle: start over
            self.go("approach")
        return Waypoint(handle + PULL, self.yaw, CLOSED, speed=0.12)


EXPERTS: dict[type, type[Expert]] = {
    Reach: ReachExpert,
    Push: PushExpert,
    PickPlace: PickPlaceExpert,
    Drawer: DrawerExpert,
}


def make_expert(env: PandaEnv, frame_rate: float = 20.0) -> Expert:
    """The scripted expert of ``env``'s task."""
    for task_type, expert in EXPERTS.items():
        if isinstance(env.task, task_type):
            return expert(env, frame_rate)
    raise KeyError(f"no scripted expert for task {env.task.name!r}")
