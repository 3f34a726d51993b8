"""Task-space front-end: end-effector pose targets to joint targets by differential IK.

One call solves a QP over the joint step Δq (n,) [rad]::

    minimise   w_p ‖J_p Δq − k e_p‖² + w_r ‖J_r Δq − k e_r‖² + w_n ‖Δq − (q_n − q)‖² + λ ‖Δq‖²
    subject to q_min + margin ≤ q + Δq ≤ q_max − margin,   |Δq| ≤ v_max · dt

with e_p the position error [m] and e_r the orientation error as a rotation
vector [rad], both in the world frame; J_p, J_r the site Jacobians; q_n a
nominal posture that resolves the redundancy. The result q + Δq is a joint
target for ``QPTracker``.

The cost is a sum of least squares with λ > 0, so its unconstrained minimiser is one 7×7
linear solve. When that step already lies within the bounds it is the QP's exact optimum,
and the solver is not called (``IKConfig.unconstrained_shortcut``; the scripted experts'
steps almost always are). Otherwise the QP goes to the solver as built by ``build``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from controllers.arm import Arm, is_finite
from controllers.exceptions import ConfigError, InputError
from controllers.problem import Bounds, Objective, QPProblem, stack
from controllers.solvers import Solver, make_solver


@dataclass(frozen=True)
class PoseTarget:
    """position: (3,) [m]; quat: (4,) (w, x, y, z) or None to leave orientation free."""

    position: np.ndarray
    quat: np.ndarray | None = None


@dataclass(frozen=True)
class IKConfig:
    """dt [s]: time the step covers (bounds |Δq| by v_max dt); gain in (0, 1]: share of
    the error removed per step; weights of position, orientation, posture and damping;
    unconstrained_shortcut: take the unconstrained minimiser without the solver when it meets
    the bounds (it is then the exact optimum)."""

    dt: float = 0.05
    gain: float = 1.0
    position_weight: float = 1.0
    orientation_weight: float = 0.1
    posture_weight: float = 1e-4  # larger pulls the pose off target: one redundant DoF only
    damping: float = 1e-5
    position_margin: float = 0.05
    solver: str = "osqp"
    unconstrained_shortcut: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.dt <= 1):
            raise ConfigError(f"dt must be in (0, 1] s, got {self.dt}")
        if not (0 < self.gain <= 1):
            raise ConfigError(f"gain must be in (0, 1], got {self.gain}")
        for name in ("position_weight", "orientation_weight", "posture_weight", "damping", "position_margin"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be non-negative and finite, got {v}")


@dataclass(frozen=True)
class IKResult:
    """q: (n,) joint target [rad]; position_error [m] and orientation_error [rad] before
    the step; status of the solver (the step is zero when it failed)."""

    q: np.ndarray
    position_error: float
    orientation_error: float
    status: str


def orientation_error(quat_target: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] that turns ``quat`` into ``quat_target``, world frame."""
    inv = np.zeros(4)
    mujoco.mju_negQuat(inv, quat)
    err = np.zeros(4)
    mujoco.mju_mulQuat(err, quat_target, inv)
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, err, 1.0)
    return vel


class DiffIK:
    """Differential IK for ``arm.site`` with the arm's joint and velocity limits."""

    def __init__(self, arm: Arm, config: IKConfig | None = None, solver: Solver | None = None) -> None:
        if arm.site is None:
            raise ConfigError("DiffIK needs an Arm with a site (the end-effector frame)")
        self.arm = arm
        self.config = config or IKConfig()
        self.solver = solver or make_solver(self.config.solver)
        self.data = mujoco.MjData(arm.model)
        self._jacp = np.zeros((3, arm.model.nv))
        self._jacr = np.zeros((3, arm.model.nv))
        self._eye = np.eye(arm.n)

    def reset(self) -> None:
        """Forget the solver's warm start, so that the next steps depend on their inputs alone."""
        self.solver.reset()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Site position (3,), quaternion (4,), and Jacobians J_p, J_r (3, n) at q."""
        d, m = self.data, self.arm.model
        d.qpos[self.arm.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.arm.site_id)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.arm.site_id])
        idx = self.arm.dof_idx
        return d.site_xpos[self.arm.site_id].copy(), quat, self._jacp[:, idx].copy(), self._jacr[:, idx].copy()

    def errors(self, target: PoseTarget, fk: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray | None]:
        """Position error (3,) [m] and orientation error (3,) [rad] (None without a target
        orientation) of the pose ``fk`` = ``forward(q)``."""
        rot = None if target.quat is None else orientation_error(target.quat, fk[1])
        return target.position - fk[0], rot

    def terms(
        self, q: np.ndarray, errors: tuple[np.ndarray, np.ndarray | None], posture: np.ndarray | None,
        fk: tuple[np.ndarray, ...],
    ) -> list[tuple[np.ndarray, np.ndarray, float]]:  # fmt: skip
        """The least-squares terms (J, e, w) of the cost at q, ``fk`` being ``forward(q)``."""
        c = self.config
        (e_p, e_r), (_, _, jp, jr) = errors, fk
        terms = [(jp, c.gain * e_p, c.position_weight)]
        if e_r is not None and c.orientation_weight > 0:
            terms.append((jr, c.gain * e_r, c.orientation_weight))
        if posture is not None and c.posture_weight > 0:
            terms.append((self._eye, posture - q, c.posture_weight))
        return terms

    def step_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """lo ≤ Δq ≤ hi: the joint ranges less the margin, and |Δq| ≤ v_max dt."""
        c, arm = self.config, self.arm
        step = arm.velocity_limits * c.dt
        lo = np.minimum(np.maximum(arm.q_min + c.position_margin - q, -step), 0.0)
        hi = np.maximum(np.minimum(arm.q_max - c.position_margin - q, step), 0.0)
        return lo, hi

    def build(self, q: np.ndarray, target: PoseTarget, posture: np.ndarray | None = None) -> QPProblem:
        """The QP of one IK step at q, without solving it."""
        fk = self.forward(q)
        return self._problem(self.terms(q, self.errors(target, fk), posture, fk), *self.step_bounds(q))

    def _problem(self, terms: list[tuple[np.ndarray, np.ndarray, float]], lo: np.ndarray, hi: np.ndarray) -> QPProblem:
        n = self.arm.n
        objectives = [_least_squares(J, e, w) for J, e, w in terms]
        objectives.append(Objective(2.0 * self.config.damping * self._eye, np.zeros(n)))
        return stack(n, objectives, [Bounds(lo, hi, "ik_limits")])

    def unconstrained(self, terms: list[tuple[np.ndarray, np.ndarray, float]]) -> np.ndarray | None:
        """argmin Σ w ‖J Δq − e‖² + λ ‖Δq‖², or None where the normal equations are singular
        (λ = 0 without a posture term) or the step is not finite."""
        hessian = self.config.damping * self._eye
        gradient = np.zeros(self.arm.n)
        for J, e, w in terms:
            hessian += w * (J.T @ J)
            gradient += w * (J.T @ e)
        try:
            x = np.linalg.solve(hessian, gradient)
        except np.linalg.LinAlgError:
            return None
        return x if is_finite(x) else None

    def solve(self, q: np.ndarray, target: PoseTarget, posture: np.ndarray | None = None) -> IKResult:
        """One IK step from joint positions q (n,) toward ``target``."""
        q = np.asarray(q, dtype=float)
        n = self.arm.n
        if q.shape != (n,) or not is_finite(q):
            raise InputError(f"q must be {n} finite joint positions, got {q}")
        position = np.asarray(target.position, dtype=float)
        if position.shape != (3,) or not is_finite(position):
            raise InputError(f"target position must be 3 finite numbers [m], got {target.position}")
        if target.quat is not None:
            quat = np.asarray(target.quat, dtype=float)
            norm = float(np.linalg.norm(quat)) if quat.shape == (4,) else 0.0
            if not (math.isfinite(norm) and norm >= 1e-9):
                raise InputError(f"target quat must be 4 finite numbers (w, x, y, z), got {target.quat}")
            target = PoseTarget(position, quat / norm)
        else:
            target = PoseTarget(position)
        fk = self.forward(q)
        errors = self.errors(target, fk)
        terms = self.terms(q, errors, posture, fk)
        pos_err = float(np.linalg.norm(errors[0]))
        rot_err = 0.0 if errors[1] is None else float(np.linalg.norm(errors[1]))
        lo, hi = self.step_bounds(q)
        if self.config.unconstrained_shortcut:
            x = self.unconstrained(terms)
            if x is not None and bool(((x >= lo) & (x <= hi)).all()):
                return IKResult(q + x, pos_err, rot_err, "solved (unconstrained)")
        solution = self.solver.solve(self._problem(terms, lo, hi))
        if not solution.success:
            self.solver.reset()
            return IKResult(q.copy(), pos_err, rot_err, solution.status)
        return IKResult(q + solution.x, pos_err, rot_err, solution.status)


def _least_squares(J: np.ndarray, e: np.ndarray, weight: float) -> Objective:
    """w ‖J x − e‖² as ½ xᵀ P x + qᵀ x (the constant dropped)."""
    return Objective(2.0 * weight * J.T @ J, -2.0 * weight * J.T @ e)
