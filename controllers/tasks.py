"""Objectives of the inverse-dynamics QP over the joint acceleration q̈ (n,)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from controllers.arm import ArmState
from controllers.exceptions import ConfigError
from controllers.problem import Objective


class Task(ABC):
    """One term of the cost, ½ q̈ᵀ P q̈ + qᵀ q̈."""

    @abstractmethod
    def objective(self, state: ArmState, reference: np.ndarray) -> Objective:
        """The cost piece at this state given the reference acceleration (n,)."""


class AccelerationTask(Task):
    """w ‖q̈ − q̈*‖²: follow the reference acceleration of the PD law."""

    def __init__(self, weight: float = 1.0) -> None:
        if not weight > 0:
            raise ConfigError(f"acceleration weight must be positive, got {weight}")
        self.weight = float(weight)

    def objective(self, state: ArmState, reference: np.ndarray) -> Objective:
        n = reference.shape[0]
        return Objective(2.0 * self.weight * np.eye(n), -2.0 * self.weight * reference)


class AccelerationRegularisation(Task):
    """ε ‖q̈‖²: among accelerations that track equally well (limits active), prefer small ones."""

    def __init__(self, weight: float = 1e-6) -> None:
        if not weight > 0:
            raise ConfigError(f"acceleration regularisation must be positive, got {weight}")
        self.weight = float(weight)

    def objective(self, state: ArmState, reference: np.ndarray) -> Objective:
        n = reference.shape[0]
        return Objective(2.0 * self.weight * np.eye(n), np.zeros(n))


class TorqueRegularisation(Task):
    """ε ‖τ‖² with τ = M q̈ + h: among near-equal accelerations, prefer small torques."""

    def __init__(self, weight: float = 1e-6) -> None:
        if not weight > 0:
            raise ConfigError(f"torque regularisation must be positive, got {weight}")
        self.weight = float(weight)

    def objective(self, state: ArmState, reference: np.ndarray) -> Objective:
        M, h, w = state.mass_matrix, state.bias, self.weight
        return Objective(2.0 * w * M.T @ M, 2.0 * w * M.T @ h)
