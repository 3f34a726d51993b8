"""One control step of the QP tracker, written once for every arm the project drives.

``TrackedStep.command`` reads the arm's state from ``MjData`` (after ``mj_step1`` or
``mj_forward``), asks the tracker for torques, falls back to its safe command on a missing
target or a tracker fault, and counts QP statuses, solve times and joint-range violations.
It never raises and never returns a non-finite command.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import mujoco

from controllers import Command, ControllerError, QPTracker, TrackingTarget

VIOLATION_TOL = 1e-3  # [rad] beyond a joint range counts as a violation


@dataclass
class TrackingStats:
    """qp_status: count of each command status; limit_violations: control steps with a joint
    more than ``VIOLATION_TOL`` outside its range; solve_us: solve time of each step [µs]
    (kept only when asked for)."""

    qp_status: Counter[str] = field(default_factory=Counter)
    limit_violations: int = 0
    solve_us: list[float] = field(default_factory=list)


class TrackedStep:
    """The tracker's inner step with its bookkeeping (see the module docstring)."""

    def __init__(self, tracker: QPTracker, keep_solve_times: bool = False) -> None:
        self.tracker = tracker
        arm = tracker.arm
        self.q_lo, self.q_hi = arm.q_min - VIOLATION_TOL, arm.q_max + VIOLATION_TOL
        self.keep_solve_times = keep_solve_times
        self.stats = TrackingStats()

    def reset(self) -> None:
        """A new episode: the tracker's solver state and the counts start afresh."""
        self.tracker.reset()
        self.stats = TrackingStats()

    def command(self, data: mujoco.MjData, target: TrackingTarget | None, why: str = "no target") -> Command:
        """Torques for this instant toward ``target`` (None: the safe fallback, ``why``)."""
        tracker = self.tracker
        state = tracker.arm.read_state(data)
        if target is None:
            cmd = tracker.fallback(state, why)
        else:
            try:
                cmd = tracker.command(state, target, validate=False)
            except ControllerError as err:  # a state the tracker cannot use: hold safely
                cmd = tracker.fallback(state, f"tracker: {err}")
        stats = self.stats
        stats.qp_status[cmd.status] += 1
        if self.keep_solve_times:
            stats.solve_us.append(cmd.solve_time * 1e6)
        q = state.q
        if ((q < self.q_lo) | (q > self.q_hi)).any():
            stats.limit_violations += 1
        return cmd
