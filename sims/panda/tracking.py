"""Proprioceptive targets at frame rate, followed by the QP tracker at control rate.

``TargetTracking`` wraps a ``PandaEnv`` as a gymnasium environment: its action is 7
joint-position targets [rad] and a gripper opening [m]; each ``step`` runs the tracker for
one frame period (25 control steps at 20 Hz frames and 500 Hz control) and returns one
observation. It never raises on a bad target or a failed solve: it falls back to the
tracker's safe command and reports the fault in ``info``. Diverged physics ends the episode
(``truncated``) with ``info['diverged']`` saying what happened.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from controllers import ControllerError, QPTracker, TrackerConfig, TrackingTarget
from sims.core.faults import DivergenceGuard
from sims.core.tracked_step import TrackedStep
from sims.exceptions import InvalidActionError, SimConfigError
from sims.panda import scene
from sims.panda.env import PandaEnv
from sims.panda.robot import panda_tracker


@dataclass
class FrameStats:
    """Timing of the last frame (kept out of ``info``, which must be deterministic):
    solve_us: QP solve time of each control step [µs]."""

    solve_us: list[float] = field(default_factory=list)


class TargetTracking(gym.Wrapper[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray], np.ndarray]):
    """Takes (8,) targets: joint positions [rad] and gripper opening [m]."""

    def __init__(
        self,
        env: gym.Env[Any, Any],
        frame_rate: float = 20.0,
        tracker: QPTracker | None = None,
        tracker_config: TrackerConfig | None = None,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, PandaEnv):
            raise SimConfigError(f"TargetTracking wraps a PandaEnv, got {type(base).__name__}")
        if not (1.0 <= frame_rate <= 1.0 / scene.PHYSICS_DT):
            raise SimConfigError(f"frame_rate must be in [1, {1 / scene.PHYSICS_DT:g}] Hz, got {frame_rate}")
        self.base = base
        self.substeps = max(1, round(1.0 / (frame_rate * scene.PHYSICS_DT)))
        self.frame_rate = 1.0 / (self.substeps * scene.PHYSICS_DT)
        self.tracker = tracker or panda_tracker(base.arm, tracker_config)
        self.tracked = TrackedStep(self.tracker, keep_solve_times=True)
        self.guard = DivergenceGuard()
        arm = base.arm
        self.action_space = gym.spaces.Box(
            np.concatenate([arm.q_min, [0.0]]),
            np.concatenate([arm.q_max, [scene.GRIPPER_MAX_OPENING]]),
            dtype=np.float64,
        )
        self.metadata = {**base.metadata, "render_fps": self.frame_rate}
        self.stats = FrameStats()
        self.diverged: str | None = None
        self._ctrl = np.zeros(8)

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self.tracked.reset()
        obs, info = self.env.reset(**kwargs)
        self.guard.start(self.base.data)
        self.diverged = None
        return obs, info

    def parse(self, action: np.ndarray) -> tuple[TrackingTarget | None, str | None]:
        """(target, None) for a well-formed action; (None, what is wrong) otherwise."""
        try:
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (8,):
                raise InvalidActionError(f"action must have shape (8,), got {a.shape}")
            target = TrackingTarget(a[:7].copy(), gripper=float(a[7]))
            self.tracker.check_target(target)
            return target, None
        except (ControllerError, InvalidActionError, ValueError, TypeError, IndexError) as err:
            return None, f"bad target: {err}"

    def control_step(self, target: TrackingTarget | None, why: str = "no target", watch: bool = True) -> None:
        """One tracked control step (2 ms) toward ``target``; None holds safely. ``watch``:
        check for diverged physics (a caller with a guard of its own skips it)."""
        base = self.base
        base.begin_control_step()
        cmd = self.tracked.command(base.data, target, why)
        ctrl = self._ctrl
        ctrl[:7] = cmd.torques
        ctrl[7] = cmd.gripper_force
        base.end_control_step(ctrl)
        if watch and self.diverged is None:
            self.diverged = self.guard.check(base.data)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        base, stats = self.base, self.tracked.stats
        target, fault = self.parse(action)
        statuses, violations, solves = stats.qp_status.copy(), stats.limit_violations, len(stats.solve_us)
        for _ in range(self.substeps):
            self.control_step(target, fault or "no target")
            if self.diverged is not None:
                break
        obs = base.observe()
        reward, terminated, truncated, info = base.evaluate()
        info.update(
            qp_status=dict(stats.qp_status - statuses),
            limit_violations=stats.limit_violations - violations,
            tracking_error=float(np.max(np.abs(target.q - obs["joint_states"])))
            if target is not None
            else float("nan"),
            fault=fault,
            diverged=self.diverged,
        )
        if self.diverged is not None:
            terminated, truncated, reward, info["success"] = False, True, 0.0, False
        self.stats = FrameStats(stats.solve_us[solves:])
        return obs, reward, terminated, truncated, info
