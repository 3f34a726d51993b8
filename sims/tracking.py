"""Proprioceptive targets at frame rate, followed by the QP tracker at control rate.

``TargetTracking`` wraps a ``PandaEnv``: its action is 7 joint-position targets
[rad] and a gripper opening [m]; each ``step`` runs the tracker for one frame
period (25 control steps at 20 Hz frames and 500 Hz control) and returns one
observation. The loop never raises on a bad target or a failed solve: it falls
back to the tracker's safe command and reports the fault in ``info``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from controllers import ControllerError, QPTracker, TrackerConfig, TrackingTarget
from sims import scene
from sims.env import PandaEnv
from sims.robot import panda_tracker

VIOLATION_TOL = 1e-3  # [rad] beyond a joint range counts as a violation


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
            raise TypeError(f"TargetTracking wraps a PandaEnv, got {type(base).__name__}")
        if not (1.0 <= frame_rate <= 1.0 / scene.PHYSICS_DT):
            raise ValueError(f"frame_rate must be in [1, {1 / scene.PHYSICS_DT:g}] Hz, got {frame_rate}")
        self.base = base
        self.substeps = max(1, round(1.0 / (frame_rate * scene.PHYSICS_DT)))
        self.frame_rate = 1.0 / (self.substeps * scene.PHYSICS_DT)
        self.tracker = tracker or panda_tracker(base.arm, tracker_config)
        arm = base.arm
        self.action_space = gym.spaces.Box(
            np.concatenate([arm.q_min, [0.0]]),
            np.concatenate([arm.q_max, [scene.GRIPPER_MAX_OPENING]]),
            dtype=np.float64,
        )
        self.metadata = {**base.metadata, "render_fps": self.frame_rate}
        self.stats = FrameStats()
        self._q_lo, self._q_hi = arm.q_min - VIOLATION_TOL, arm.q_max + VIOLATION_TOL
        self._visited = np.empty((self.substeps + 1, arm.n))

    def reset(self, **kwargs: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self.tracker.reset()
        return self.env.reset(**kwargs)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        base, arm, tracker = self.base, self.base.arm, self.tracker
        fault: str | None = None
        target: TrackingTarget | None
        try:
            a = np.asarray(action, dtype=np.float64)
            target = TrackingTarget(a[:7].copy(), gripper=float(a[7]))
            if a.shape != (8,):
                raise ControllerError(f"action must have shape (8,), got {a.shape}")
            tracker.check_target(target)
        except (ControllerError, ValueError, TypeError, IndexError) as err:
            fault, target = f"bad target: {err}", None
        statuses: Counter[str] = Counter()
        solve_us: list[float] = []
        ctrl = np.zeros(8)
        visited = self._visited  # joint positions at each control instant of this frame
        for k in range(self.substeps):
            base.begin_control_step()
            state = arm.read_state(base.data)
            visited[k] = state.q
            if target is None:
                cmd = tracker.fallback(state, fault or "no target")
            else:
                try:
                    cmd = tracker.command(state, target, validate=False)
                except ControllerError as err:  # a state the tracker cannot use: hold safely
                    fault = f"tracker: {err}"
                    cmd = tracker.fallback(state, fault)
            statuses[cmd.status] += 1
            solve_us.append(cmd.solve_time * 1e6)
            ctrl[:7] = cmd.torques
            ctrl[7] = cmd.gripper_force
            base.end_control_step(ctrl)
        obs = base.observe()
        # Row 0 is the state the frame started from (counted by the frame before); the
        # others follow each control step, the last one being this observation.
        visited[-1] = obs["joint_states"]
        outside = np.maximum(self._q_lo - visited[1:], visited[1:] - self._q_hi).max(axis=1) > 0.0
        violations = int(np.count_nonzero(outside))
        reward, terminated, truncated, info = base.evaluate()
        info.update(
            qp_status=dict(statuses),
            limit_violations=violations,
            tracking_error=float(np.max(np.abs(target.q - obs["joint_states"])))
            if target is not None
            else float("nan"),
            fault=fault,
        )
        self.stats = FrameStats(solve_us)
        return obs, reward, terminated, truncated, info
