"""A Panda task as the closed loop drives it (``sims.core.loop.LoopEnv``): one tracked 2 ms
physics step per control step, evaluated and observed at frame rate (20 Hz)."""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np

from controllers import TrackingTarget
from sims.core.goal import Goal
from sims.core.loop import Outcome
from sims.core.tracked_step import TrackingStats
from sims.panda import scene
from sims.panda.env import PandaEnv
from sims.panda.experts import make_expert
from sims.panda.tasks.base import Task
from sims.panda.tracking import TargetTracking

CAP_MARGIN = 0.05  # the hard cap of control steps: the episode's length plus this share


class PandaLoop:
    """The torque-level ``PandaEnv`` with its QP tracker and scripted expert, for the loop."""

    control_dt = scene.PHYSICS_DT
    position_dims = 7

    def __init__(self, task: str, image_size: int = 0, frame_rate: float = 20.0, **env_kw: Any) -> None:
        self.env = PandaEnv(task, image_size=image_size, **env_kw)
        self.tracking_env = TargetTracking(self.env, frame_rate=frame_rate)
        self.frame_steps = self.tracking_env.substeps
        self.frame_rate = self.tracking_env.frame_rate
        self.max_control_steps = math.ceil(self.env.episode_seconds / self.control_dt * (1 + CAP_MARGIN))
        self.max_control_steps += self.frame_steps
        self.task = self.env.task.name
        self.instruction = self.env.task.instruction
        self.image_size = self.env.image_size
        self.expert = make_expert(self.env, self.frame_rate)
        arm = self.env.arm
        self.lo = np.concatenate([arm.q_min, [0.0]])
        self.hi = np.concatenate([arm.q_max, [scene.GRIPPER_MAX_OPENING]])
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def data(self) -> mujoco.MjData:
        return self.env.data

    @property
    def goal(self) -> Goal | None:
        return self.env.goal

    @property
    def time(self) -> float:
        return self.env.time

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        obs, _ = self.tracking_env.reset(seed=seed)
        self._obs = obs
        self.expert = make_expert(self.env, self.frame_rate)  # afresh: its IK keeps warm-start state
        self.expert.reset(obs)
        return obs

    def start(self, seed: int) -> dict[str, np.ndarray]:
        """Episode ``seed``'s first observation; ``reset`` before stepping."""
        obs, _ = self.tracking_env.reset(seed=seed)
        self._obs = None
        return obs

    def observe(self) -> dict[str, np.ndarray]:
        """The observation of the current state (made once per state)."""
        if self._obs is None:
            self._obs = self.env.observe()
        return self._obs

    def expert_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.expert.act(obs)

    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lo, self.hi

    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The start posture, gripper open."""
        return np.concatenate([obs["joint_states"], [scene.GRIPPER_MAX_OPENING]])

    def target_error(self, target: np.ndarray) -> float:
        """Largest joint error [rad]."""
        return float(np.max(np.abs(target[:7] - self.env.data.qpos[self.env.arm.qpos_idx])))

    def control_step(self, target: np.ndarray) -> None:
        self._obs = None
        self.tracking_env.control_step(TrackingTarget(target[:7], gripper=float(target[7])), watch=False)

    def evaluate(self) -> Outcome:
        reward, terminated, truncated, _ = self.env.evaluate()
        return Outcome(reward, terminated, terminated or truncated, truncated)

    def tracking(self) -> TrackingStats:
        return self.tracking_env.tracked.stats

    def physics_state(self) -> np.ndarray:
        return np.concatenate([self.env.data.qpos, self.env.data.qvel])

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": self.task,
            "type": "odeplan",
            "env_kwargs": {"task": self.task, "image_size": self.image_size},
            "frame_rate": self.frame_rate,
            "physics_rate": 1.0 / scene.PHYSICS_DT,
            "action": "joint position targets (7) [rad] and gripper opening [m], followed by the QP tracker",
        }

    # --- what disturbances need --------------------------------------------------
    def observation_units(self) -> dict[str, tuple[str, ...]]:
        """The kind of quantity of every observed value (``SensorNoise`` scales its noise by it)."""
        return {
            "joint_states": ("joint_rad",) * 7, "joint_vel": ("joint_vel",) * 7, "gripper_states": ("gripper_m",) * 2,
            "ee_pos": ("ee_m",) * 3, "ee_ori": ("quat",) * 4,
            "object_state": tuple(f"object_{u}" for u in self.env.task.object_units),
        }  # fmt: skip

    def disturbable(self) -> set[str]:
        task = type(self.env.task)  # a task that overrides a hook of Task supports it
        what = {"arm"}
        if self.image_size:
            what.add("camera")
        if task.displace is not Task.displace:
            what.add("object")
        if task.move_goal is not Task.move_goal:
            what.add("goal")
        return what

    def displace_object(self, offset: np.ndarray) -> bool:
        env = self.env
        moved = env.task.displace(env.model, env.data, np.asarray(offset, dtype=np.float64))
        mujoco.mj_forward(env.model, env.data)
        self._obs = None
        return bool(moved)

    def move_goal(self, offset: np.ndarray) -> Goal | None:
        env = self.env
        if not env.task.move_goal(env.model, env.data, np.asarray(offset, dtype=np.float64)):
            return None
        mujoco.mj_forward(env.model, env.data)
        self._obs = None
        return env.refresh_goal()

    def observed_camera(self) -> tuple[Any, int]:
        """The model and the id of the camera whose frames the policy sees."""
        model = self.env.model
        return model, int(model.camera(self.env.camera).id)

    def reobserve(self) -> dict[str, np.ndarray]:
        """The observation made afresh (the camera was moved since it was made)."""
        self._obs = None
        return self.observe()

    def shove_body(self) -> int:
        """The hand: the body that carries the gripper's site."""
        return int(self.env.model.site_bodyid[self.env.arm.site_id])

    def close(self) -> None:
        self.env.close()
