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
from sims.panda.env import PandaEnv
from sims.panda.robot import HOME, down_with_yaw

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
    # [rad] a joint command this far from the arm starts again from the arm. The expert's own
    # demonstrations never lead by more than 0.28 rad (Push, 60 demonstrations); a learnt policy
    # or a shove can take the arm far from the expert's command, and an IK warm-started there
    # gives targets that belong to another posture (DAgger labels up to 2.4 rad off without it).
    resync = 0.35

    def __init__(self, env: PandaEnv, frame_rate: float = 20.0) -> None:
        self.env = env
        self.dt = 1.0 / frame_rate
        self.ik = DiffIK(env.arm, IKConfig(dt=self.dt))
        self.phase = "start"
        self.timer = 0

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.ik.reset()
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
        q = obs["joint_states"]
        if float(np.max(np.abs(self.q_cmd - q))) > self.resync:
            self.q_cmd = np.array(q, dtype=np.float64)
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
