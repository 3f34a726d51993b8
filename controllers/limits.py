"""Constraints of the inverse-dynamics QP, one small class each.

The decision variable is the joint acceleration q̈ (n,) [rad/s²]. For a fully
actuated arm the rigid-body dynamics M(q) q̈ + h(q, q̇) = τ give the torque as an
affine function of q̈, so τ is substituted rather than kept as a variable: the
QP is the same, half the size and without equality rows. Every limit turns the
current ``ArmState`` and the control period ``dt`` [s] into rows l ≤ A q̈ ≤ u or
bounds on q̈. Adding a limit is adding a class with a ``constraint`` method.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from controllers.arm import Arm, ArmState
from controllers.exceptions import ConfigError
from controllers.problem import Bounds, Constraint


class Limit(ABC):
    """One family of constraints on q̈."""

    name: str = "limit"

    @abstractmethod
    def constraint(self, arm: Arm, state: ArmState, dt: float) -> Constraint | Bounds:
        """Rows or bounds for this state."""


class TorqueLimit(Limit):
    """|M q̈ + h| ≤ τ_max: the torques the dynamics ask for stay in the actuators' ranges."""

    name = "torque"

    def constraint(self, arm: Arm, state: ArmState, dt: float) -> Constraint:
        return Constraint(state.mass_matrix, -arm.tau_max - state.bias, arm.tau_max - state.bias, self.name)


class VelocityLimit(Limit):
    """|q̇ + q̈ dt| ≤ v_max: the velocity after the coming control step stays in range."""

    name = "velocity"

    def constraint(self, arm: Arm, state: ArmState, dt: float) -> Bounds:
        v = arm.velocity_limits
        return Bounds((-v - state.qd) / dt, (v - state.qd) / dt, self.name)


class PositionLimit(Limit):
    """Joint ranges with a braking margin.

    After the coming step the joint must still be able to stop inside
    [q_min + margin, q_max − margin] decelerating at ``braking`` [rad/s²]: the next
    velocity is bounded by √(2·a·d) and by d/dt, d being the distance left. With
    ``braking`` below what the torque limits can deliver, the arm can always stop.
    """

    name = "position"

    def __init__(self, braking: np.ndarray | float, margin: float = 0.03) -> None:
        self.braking = np.asarray(braking, dtype=float)
        if np.any(self.braking <= 0) or not np.all(np.isfinite(self.braking)):
            raise ConfigError(f"braking deceleration must be positive [rad/s²], got {self.braking}")
        if not 0 <= margin < 0.5:
            raise ConfigError(f"position margin must be in [0, 0.5) rad, got {margin}")
        self.margin = float(margin)
        self._two_a = 2.0 * self.braking

    def velocity_bounds(self, arm: Arm, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The allowed range of the next joint velocity [rad/s] at positions q."""
        up = np.maximum(arm.q_max - self.margin - q, 0.0)
        down = np.maximum(q - (arm.q_min + self.margin), 0.0)
        v_up = np.minimum(np.sqrt(self._two_a * up), up / dt)
        v_down = np.minimum(np.sqrt(self._two_a * down), down / dt)
        return -v_down, v_up

    def constraint(self, arm: Arm, state: ArmState, dt: float) -> Bounds:
        lo, hi = self.velocity_bounds(arm, state.q, dt)
        return Bounds((lo - state.qd) / dt, (hi - state.qd) / dt, self.name)
