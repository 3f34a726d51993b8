"""Benchmark environments the project did not write (Meta-World, Gymnasium's Pusher), as the
closed loop drives them: ``FrameLoop`` makes one of their frames one control step.

Such an environment keeps its own control, expert and success test. What it must have:

- ``reset(seed)`` → (observation, info), after which ``goal`` is set; ``step(target)`` →
  (observation, reward, terminated, truncated, info with ``success``);
- ``expert_target()``: the scripted expert's target at the current step;
- ``target_bounds()``, ``hold_target(obs)`` (the safe target: stay where you are),
  ``target_error(target, obs)``, ``tracking()`` (``TrackingStats`` of its tracker, if any);
- ``env_args()`` (with the ``action_layout`` of its targets), ``task``, ``instruction``,
  ``frame_rate``, ``time``, ``data`` (MuJoCo's), ``image_size``, ``max_steps``, ``close()``.

An episode ends when the environment terminates (Meta-World's success) or at its length;
success is the environment's own test at that step.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from sims.core.goal import Goal
from sims.core.loop import Outcome
from sims.core.tracked_step import TrackingStats
from sims.exceptions import SimConfigError

CAP_MARGIN_STEPS = 10  # frames past the environment's own length before the hard cap stops it


class FrameLoop:
    """A frame-stepped benchmark environment behind ``sims.core.loop.LoopEnv``."""

    frame_steps = 1

    def __init__(self, env: Any) -> None:
        self.env = env
        self.task = env.task
        self.instruction = env.instruction
        self.image_size = env.image_size
        self.frame_rate = float(env.frame_rate)
        self.control_dt = 1.0 / self.frame_rate
        self.max_control_steps = int(env.max_steps) + CAP_MARGIN_STEPS
        self.position_dims = int(env.env_args()["action_layout"]["relative_dims"])
        self._obs: dict[str, np.ndarray] = {}
        self._last: tuple[float, bool, bool, bool] = (0.0, False, False, False)  # reward, success, done, limit

    @property
    def data(self) -> mujoco.MjData:
        return self.env.data

    @property
    def goal(self) -> Goal | None:
        goal: Goal | None = self.env.goal
        return goal

    @property
    def time(self) -> float:
        return float(self.env.time)

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self._obs, _ = self.env.reset(seed)
        self._last = (0.0, False, False, False)
        return self._obs

    def start(self, seed: int) -> dict[str, np.ndarray]:
        """Episode ``seed``'s first observation, without the expert's run to its goal (cheap:
        for choosing seeds by where they start); ``reset`` before stepping."""
        obs: dict[str, np.ndarray] = self.env.start(seed)
        return obs

    def observe(self) -> dict[str, np.ndarray]:
        return self._obs

    def expert_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(self.env.expert_target(), dtype=np.float64)

    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.env.target_bounds()
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.asarray(self.env.hold_target(obs), dtype=np.float64)

    def target_error(self, target: np.ndarray) -> float:
        return float(self.env.target_error(target, self._obs))

    def control_step(self, target: np.ndarray) -> None:
        self._obs, reward, terminated, truncated, info = self.env.step(target)
        success = bool(info["success"])
        self._last = (float(reward), success, bool(terminated or truncated), bool(truncated))

    def evaluate(self) -> Outcome:
        reward, success, done, limit = self._last
        return Outcome(reward, success, done, limit)

    def tracking(self) -> TrackingStats:
        stats: TrackingStats = self.env.tracking()
        return stats

    def physics_state(self) -> np.ndarray:
        return np.concatenate([self.env.data.qpos, self.env.data.qvel])

    def env_args(self) -> dict[str, Any]:
        args: dict[str, Any] = self.env.env_args()
        return args

    # --- what disturbances need (the environment's own, where it has them) ----------
    def observation_units(self) -> dict[str, tuple[str, ...]]:
        """The kind of quantity of every observed value, by the project's observation names."""
        kinds = {"joint_states": "joint_rad", "joint_vel": "joint_vel", "gripper_states": "gripper_m",
                 "ee_pos": "ee_m", "object_state": "object_m", "object_vel": "object_m_s"}  # fmt: skip
        return {k: (kinds[k],) * int(np.size(v)) for k, v in self._obs.items() if k in kinds}

    def disturbable(self) -> set[str]:
        what: set[str] = set(getattr(self.env, "disturbable", lambda: set())())
        return what

    def displace_object(self, offset: np.ndarray) -> bool:
        moved = bool(self.env.displace_object(offset))
        self._obs = self.env.observe()
        return moved

    def move_goal(self, offset: np.ndarray) -> Goal | None:
        goal: Goal | None = self.env.move_goal(offset)
        self._obs = self.env.observe()
        return goal

    def shove_body(self) -> int:
        return int(self.env.shove_body())

    def close(self) -> None:
        self.env.close()


def check_frame_env(env: Any) -> None:
    """A clear error when ``env`` lacks what ``FrameLoop`` needs."""
    needed = (
        "reset",
        "step",
        "expert_target",
        "target_bounds",
        "hold_target",
        "target_error",
        "tracking",
        "env_args",
        "task",
        "instruction",
        "frame_rate",
        "time",
        "data",
        "image_size",
        "max_steps",
        "close",
    )
    missing = [n for n in needed if not hasattr(env, n)]
    if missing:
        raise SimConfigError(f"{type(env).__name__} is not a frame-stepped environment: it lacks {missing}")
