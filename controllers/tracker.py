"""The QP tracker: joint-space targets in, joint torques out, every limit respected.

Each control step solves an inverse-dynamics QP over the joint accelerations q̈,
with the torques given by the rigid-body dynamics τ = M(q) q̈ + h(q, q̇)::

    minimise   ‖q̈ − q̈*‖² + ε‖q̈‖²,   q̈* = Kp (q* − q) + Kd (q̇* − q̇)
    subject to |M q̈ + h| ≤ τ_max               (actuator limits)
               |q̇ + q̈ dt| ≤ v_max              (velocity after the step)
               next velocity lets the joint stop before q_min/q_max (braking margin)

Contacts are not in the model: a hand pressed on a plate can push the Panda's wrist past
its range while the QP, blind to the push, reports solved. So where the state carries the
external joint torques (``ArmState.external``, as a joint-torque sensor estimates them), a
joint within ``limit_guard`` of its range that the surroundings push toward it has that
push counted in its bias: its motor cancels it, within 80 % of its torque limit. Pushes
away from a range, or far from one, stay uncompensated, so contacts remain compliant. A push
can be more than a motor has (a hand pressed on a tilted cube loaded the wrist with 14 Nm):
so once the surroundings load any joint beyond ``contact_yield[0]`` of its torque limit the
arm yields, the PD pull toward q* fading to nothing at ``contact_yield[1]``, and stops
pressing into what it touches (the scripted experts never load a joint past 0.35 of it).

A contact can also drive a joint toward its range faster than the motors can stop it
inside the margin (a hand bouncing on the table at 200 Nm of joint load): the QP then has
no solution. The arm does not go limp: a second QP keeps only the torque limits and asks for
the accelerations nearest q̈* clipped into the velocity and braking bounds, so the motors
brake as hard as they can (status ``braking (…)``; ``brake_when_infeasible``).

The gripper, a single force-driven opening, is a clipped PD law beside the QP.
A solver failure never raises: where braking finds no solution either, the command
falls back to gravity compensation with damping, clipped to the torque limits, and says
so in its status. So does a non-finite state (a simulation that diverged): its fallback
holds zero torque. No command ever carries a non-finite value, the gripper force
included. Malformed input (a target of the wrong shape, NaN) raises
``InputError`` when validated, since that is a bug in the caller, not a state of
the robot; unvalidated, a non-finite gripper opening gives zero gripper force.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from controllers.arm import Arm, ArmState, is_finite
from controllers.exceptions import ConfigError, InputError
from controllers.fused import FusedOsqpTracking
from controllers.limits import Limit, PositionLimit, TorqueLimit, VelocityLimit
from controllers.problem import QPProblem, stack
from controllers.solvers import OsqpSolver, Solver, make_solver
from controllers.tasks import AccelerationRegularisation, AccelerationTask, Task


def _per_joint(value: float | Sequence[float], n: int, name: str, allow_zero: bool = False) -> np.ndarray:
    arr = (
        np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
        if np.ndim(value) == 0
        else np.asarray(value, dtype=float)
    )
    if arr.shape != (n,):
        raise ConfigError(f"{name} must be a number or {n} numbers, got {value!r}")
    bad = (arr < 0) if allow_zero else (arr <= 0)
    if np.any(bad) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite, got {arr}")
    return arr


@dataclass(frozen=True)
class TrackerConfig:
    """Gains and limits of the QP tracker.

    kp [1/s²], kd [1/s]: PD gains of the reference acceleration (a number or one per
    joint); dt [s]: control period; braking [rad/s²]: deceleration the position limit
    plans with; position_margin [rad]: kept clear of each joint range; solver: 'osqp'
    (direct, default) or 'qp:<backend>'; gripper_kp [N/m], gripper_kd [N s/m];
    fallback_damping [Nm s/rad] for the safe fallback; unconstrained_shortcut: on the
    default OSQP path, return the unconstrained minimiser without calling OSQP when it
    already meets every constraint (it is then the exact optimum); limit_guard [rad]:
    distance to a joint range within which an external push toward it is cancelled;
    contact_yield: (start, full) shares of a joint's torque limit, loaded by the
    surroundings, over which the arm yields (None: never); brake_when_infeasible: where the
    QP has no solution, brake within the torque limits alone before falling back.
    """

    kp: float | tuple[float, ...] = 400.0
    kd: float | tuple[float, ...] = 40.0
    dt: float = 0.002
    braking: float | tuple[float, ...] = (5.0, 5.0, 5.0, 5.0, 10.0, 10.0, 10.0)
    position_margin: float = 0.03
    regularisation: float = 1e-6
    solver: str = "osqp"
    gripper_kp: float = 2000.0
    gripper_kd: float = 10.0
    fallback_damping: float = 5.0
    unconstrained_shortcut: bool = True
    limit_guard: float = 0.06
    contact_yield: tuple[float, float] | None = (0.5, 1.0)
    brake_when_infeasible: bool = True

    def __post_init__(self) -> None:
        # The gripper's derivative term is explicit: keep gripper_kd · dt well below twice the
        # moving mass of the fingers (≈ 0.05 kg for the Panda), or the fingers chatter.
        if not (0 < self.dt <= 0.1):
            raise ConfigError(f"dt must be in (0, 0.1] s, got {self.dt}")
        if not (np.isfinite(self.regularisation) and self.regularisation > 0):
            raise ConfigError(f"regularisation must be positive and finite, got {self.regularisation}")
        if self.contact_yield is not None:
            start, full = self.contact_yield
            if not (0 < start < full and math.isfinite(full)):
                raise ConfigError(
                    f"contact_yield must be (start, full) with 0 < start < full, got {self.contact_yield}"
                )
        for name in ("gripper_kp", "gripper_kd", "fallback_damping", "limit_guard"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be non-negative and finite, got {v}")
        for name in ("kp", "kd", "braking"):
            v = getattr(self, name)
            if np.any(np.asarray(v, dtype=float) < 0) or not np.all(np.isfinite(np.asarray(v, dtype=float))):
                raise ConfigError(f"{name} must be non-negative and finite, got {v}")


@dataclass(frozen=True)
class TrackingTarget:
    """q: (n,) joint positions [rad]; qd: (n,) joint velocities [rad/s] or None (zero);
    gripper: opening [m] or None (keep the gripper force at zero)."""

    q: np.ndarray
    qd: np.ndarray | None = None
    gripper: float | None = None


@dataclass(slots=True)
class Command:
    """torques: (n,) [Nm], always within the actuator limits; gripper_force [N];
    status: 'solved', 'solved inaccurate', 'braking (<why the QP failed>)' or
    'fallback: <why>'; iterations and
    solve_time [s] of the QP; qdd: (n,) planned accelerations (NaN on fallback)."""

    torques: np.ndarray
    gripper_force: float
    status: str
    iterations: int
    solve_time: float
    qdd: np.ndarray = field(repr=False)

    @property
    def ok(self) -> bool:
        return not self.status.startswith("fallback")


class QPTracker:
    """Follows joint-space targets with torques; see the module docstring."""

    def __init__(self, arm: Arm, config: TrackerConfig | None = None, solver: Solver | None = None) -> None:
        self.arm = arm
        self.config = config = config or TrackerConfig()
        n = arm.n
        self.kp = _per_joint(config.kp, n, "kp")
        self.kd = _per_joint(config.kd, n, "kd", allow_zero=True)
        self.tasks: list[Task] = [AccelerationTask(1.0), AccelerationRegularisation(config.regularisation)]
        self.limits: list[Limit] = [
            TorqueLimit(),
            VelocityLimit(),
            PositionLimit(_per_joint(config.braking, n, "braking"), config.position_margin),
        ]
        self.solver = solver or make_solver(config.solver)
        self._q_lo = arm.q_min + config.position_margin
        self._q_hi = arm.q_max - config.position_margin
        self._guard_lo, self._guard_hi = arm.q_min + config.limit_guard, arm.q_max - config.limit_guard
        self._inv_tau = 1.0 / arm.tau_max
        # The default problem on direct OSQP runs through the in-place kernel; a
        # custom task or limit list, or any other back-end, uses ``build``.
        self._fused: FusedOsqpTracking | None = None
        if solver is None and config.solver == "osqp":
            assert isinstance(self.solver, OsqpSolver)
            position = self.limits[-1]
            assert isinstance(position, PositionLimit)
            self._fused = FusedOsqpTracking(
                arm, position, 1.0 + config.regularisation, self.solver.settings, config.unconstrained_shortcut
            )
        self._default_pieces = (list(self.tasks), list(self.limits))

    def reset(self) -> None:
        """Forget solver state (warm start, adapted step sizes): call at the start of an episode."""
        self.solver.reset()
        if self._fused is not None:
            self._fused.reset()

    def check_target(self, target: TrackingTarget) -> None:
        """Raise InputError unless the target has the arm's shape and finite values."""
        n = self.arm.n
        for name, value in (("q", target.q), ("qd", target.qd)):
            if value is None:
                continue
            if np.shape(value) != (n,):
                raise InputError(f"target.{name} has shape {np.shape(value)}, expected ({n},)")
            if not is_finite(value):
                raise InputError(f"target.{name} is not finite: {np.asarray(value)}")
        if target.gripper is not None and not np.isfinite(target.gripper):
            raise InputError(f"target.gripper must be a finite opening [m], got {target.gripper}")

    def reference_acceleration(self, state: ArmState, target: TrackingTarget) -> np.ndarray:
        """q̈* = Kp (q* − q) + Kd (q̇* − q̇), with q* clipped into the joint ranges less the margin
        and drawn toward q while the arm yields to a contact (``pull``)."""
        q_star = np.minimum(np.maximum(target.q, self._q_lo), self._q_hi)
        share = self.pull(state)
        if share < 1.0:
            q_star = state.q + share * (q_star - state.q)
        if target.qd is None:
            return self.kp * (q_star - state.q) - self.kd * state.qd
        return self.kp * (q_star - state.q) + self.kd * (target.qd - state.qd)

    def pull(self, state: ArmState) -> float:
        """The share of the PD pull toward q* left under the measured contact load: 1 while every
        joint's external torque is below ``contact_yield[0]`` of its torque limit, 0 from
        ``contact_yield[1]`` on (the arm stops pressing into what it touches)."""
        ext = state.external
        if ext is None or self.config.contact_yield is None:
            return 1.0
        start, full = self.config.contact_yield
        load = float((np.abs(ext) * self._inv_tau).max())
        if load <= start or not math.isfinite(load):  # unloaded, or no usable measurement
            return 1.0
        return max((full - load) / (full - start), 0.0)

    def guarded(self, state: ArmState) -> ArmState:
        """``state`` with the external push toward a nearby joint range counted in the bias, so
        the motor cancels it (up to 80 % of its torque limit); the state itself when none.
        A non-finite measurement counts for nothing."""
        ext = state.external
        if ext is None:
            return state
        q = state.q
        near_hi, near_lo = q > self._guard_hi, q < self._guard_lo
        if not (near_hi | near_lo).any():  # the usual case: every joint clear of its range
            return state
        mask = (near_hi & (ext > 0)) | (near_lo & (ext < 0))
        if not mask.any() or not is_finite(ext):
            return state
        cap = 0.8 * self.arm.tau_max
        push = np.where(mask, np.clip(ext, -cap, cap), 0.0)
        return dataclasses.replace(state, bias=state.bias - push)

    def build(self, state: ArmState, target: TrackingTarget) -> QPProblem:
        """The QP of this control step over q̈ (n,), without solving it."""
        n = self.arm.n
        ref = self.reference_acceleration(state, target)
        objectives = [t.objective(state, ref) for t in self.tasks]
        constraints = [lim.constraint(self.arm, state, self.config.dt) for lim in self.limits]
        return stack(n, objectives, constraints)

    def gripper_force(self, state: ArmState, opening: float | None) -> float:
        """PD force [N] toward ``opening`` [m]; zero without a gripper, an opening, or finite values."""
        if opening is None or self.arm.gripper is None:
            return 0.0
        if not (math.isfinite(opening) and math.isfinite(state.gripper) and math.isfinite(state.gripper_vel)):
            return 0.0
        c = self.config
        target = min(max(float(opening), 0.0), self.arm.gripper.max_opening)
        f = c.gripper_kp * (target - state.gripper) - c.gripper_kd * state.gripper_vel
        return min(max(f, -self.arm.gripper_force), self.arm.gripper_force)

    def fallback(self, state: ArmState, reason: str, gripper_force: float = 0.0) -> Command:
        """Gravity compensation with damping, clipped to the torque limits; zero torques (and
        gripper force) where the state is not finite."""
        tau = state.bias - self.config.fallback_damping * state.qd
        if not np.all(np.isfinite(tau)):
            tau = np.zeros(self.arm.n)
        if not math.isfinite(gripper_force):
            gripper_force = 0.0
        tau = np.clip(tau, -self.arm.tau_max, self.arm.tau_max)
        nan = np.full(self.arm.n, np.nan)
        return Command(tau, gripper_force, f"fallback: {reason}", 0, 0.0, nan)

    def command(self, state: ArmState, target: TrackingTarget, validate: bool = True) -> Command:
        """Torques for this control step. Raises InputError on malformed input only.

        ``validate=False`` skips the input checks, for a caller that checked the target
        once per frame and builds the state itself (``Arm.read_state``); the torques are
        still guarded: a non-finite result gives the fallback."""
        if validate:
            self.arm.check_state(state)
            self.check_target(target)
        if not math.isfinite(float(state.q @ state.q + state.qd @ state.qd + state.bias @ state.bias)):
            return self.fallback(state, "non-finite state (a diverged simulation?)")
        state = self.guarded(state)
        grip = self.gripper_force(state, target.gripper)
        fused = self._fused is not None and (self.tasks, self.limits) == self._default_pieces
        reference = self.reference_acceleration(state, target)
        if fused:
            assert self._fused is not None
            solution = self._fused.solve(state, reference, self.config.dt)
        else:
            problem = self.build(state, target)
            solution = self.solver.solve(problem)
        status = solution.status
        if not solution.success:
            self.solver.reset()  # the fused kernel resets itself
            why = f"solver {self.solver.name}: {solution.status}"
            if not self.config.brake_when_infeasible:
                return self.fallback(state, why, grip)
            if fused:
                assert self._fused is not None
                solution = self._fused.brake(state, reference, self.config.dt)
            else:
                solution = self.solver.solve(self.braking_problem(state, reference, problem))
            if not solution.success:
                self.solver.reset()
                return self.fallback(state, f"{why}; braking: {solution.status}", grip)
            status = f"braking ({why})"
        qdd = solution.x
        tau_max = self.arm.tau_max
        tau = np.minimum(np.maximum(state.mass_matrix @ qdd + state.bias, -tau_max), tau_max)
        if not is_finite(tau):
            return self.fallback(state, "non-finite torques", grip)
        return Command(tau, grip, status, solution.iterations, solution.solve_time, qdd)

    def braking_problem(self, state: ArmState, reference: np.ndarray, problem: QPProblem) -> QPProblem:
        """The QP of a step whose ``problem`` has no solution: the tasks toward ``reference``
        clipped into the problem's bounds on q̈ (velocity, braking), under the torque limits
        alone. τ = 0 meets those, so it always has a solution."""
        safe = np.minimum(np.maximum(reference, problem.lb), problem.ub)
        objectives = [t.objective(state, safe) for t in self.tasks]
        dt = self.config.dt
        torque = [lim.constraint(self.arm, state, dt) for lim in self.limits if isinstance(lim, TorqueLimit)]
        return stack(self.arm.n, objectives, torque)

    def apply(self, command: Command, data: mujoco.MjData) -> None:
        """Write the command into ``data.ctrl``."""
        data.ctrl[self.arm.actuator_idx] = command.torques
        if self.arm.gripper is not None:
            data.ctrl[self.arm.gripper_actuator_idx] = command.gripper_force
