"""Low-level control: QP tracking of joint targets and differential IK (numpy, MuJoCo, OSQP).

Imports no torch and nothing of ``odeplan`` or ``sims``.
"""

from controllers.arm import Arm, ArmState, GripperSpec
from controllers.exceptions import ConfigError, ControllerError, InputError, UnknownNameError
from controllers.ik import DiffIK, IKConfig, PoseTarget
from controllers.problem import Constraint, Objective, QPProblem, stack
from controllers.solvers import SOLVERS, OsqpSolver, QpsolversSolver, Solution, Solver, make_solver
from controllers.tracker import Command, QPTracker, TrackerConfig, TrackingTarget

__all__ = [
    "SOLVERS",
    "Arm",
    "ArmState",
    "Command",
    "ConfigError",
    "Constraint",
    "ControllerError",
    "DiffIK",
    "GripperSpec",
    "IKConfig",
    "InputError",
    "Objective",
    "OsqpSolver",
    "PoseTarget",
    "QPProblem",
    "QPTracker",
    "QpsolversSolver",
    "Solution",
    "Solver",
    "TrackerConfig",
    "TrackingTarget",
    "UnknownNameError",
    "make_solver",
    "stack",
]
