"""The default tracking QP, filled in place for OSQP's extension at control rate.

``QPTracker.build`` stacks Task and Limit objects: clear, general, and about a
hundred numpy calls. At 500 Hz in Python those calls cost more than the solve,
so for the default task set and the direct OSQP back-end the same problem is
written straight into preallocated arrays in OSQP's storage order. The
formulas are those of ``AccelerationTask``, ``AccelerationRegularisation``,
``TorqueLimit``, ``VelocityLimit`` and ``PositionLimit``; a test checks that
both paths give the same problem and the same solution.

Storage: variables q̈ (n); rows [M (n rows, dense); I (n rows)]; P upper
constant (2 (1 + ε) I). OSQP keeps the factorisation pattern from the first set-up.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from controllers.arm import Arm, ArmState, is_finite
from controllers.limits import PositionLimit
from controllers.solvers import Solution

_OSQP_OK = (1, 2)  # OSQP_SOLVED, OSQP_SOLVED_INACCURATE


class FusedOsqpTracking:
    """OSQP set up once for the n-joint tracking QP; ``solve`` updates it in place."""

    name = "osqp"

    def __init__(
        self, arm: Arm, position_limit: PositionLimit, weight: float, settings: dict[str, object], shortcut: bool = True
    ) -> None:
        n = self.n = arm.n
        self.shortcut = shortcut
        self.arm, self.position_limit = arm, position_limit
        self.w = 2.0 * weight  # P = 2 (1 + ε) I stays constant; q = −2 q̈*; only q, A, l, u change
        margin = position_limit.margin
        self._neg_tau = -arm.tau_max
        self._sign = np.concatenate((-np.ones(n), np.ones(n)))
        self._offset = np.concatenate((arm.q_max - margin, -(arm.q_min + margin)))
        self._two_a = np.concatenate((2.0 * position_limit.braking,) * 2) * np.ones(2 * n)
        self._v2 = np.concatenate((arm.velocity_limits, arm.velocity_limits))
        self._a_block = np.ones((n, n + 1))  # column j of A in CSC order: M[:, j], then the 1 of row n + j
        self._lower = np.empty(2 * n)
        self._rows = np.empty(2 * n)
        self._upper = np.empty(2 * n)
        self._settings = settings
        self._setup()

    def _setup(self) -> None:
        import osqp

        n = self.n
        pattern = np.vstack([np.ones((n, n)), np.eye(n)])
        wrapper = osqp.OSQP()
        wrapper.setup(
            sp.csc_matrix(self.w * np.eye(n)),
            np.zeros(n),
            sp.csc_matrix(pattern),
            -np.ones(2 * n),
            np.ones(2 * n),
            **self._settings,
        )
        self._wrapper, self._solver = wrapper, wrapper._solver

    def fill(self, state: ArmState, reference: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
        """q, A's values, l and u in OSQP's storage order."""
        lo, up = self.bounds(state, dt)
        return (*self._matrices(state, reference), lo, up)

    def _matrices(self, state: ArmState, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._a_block[:, : self.n] = state.mass_matrix.T
        return -2.0 * reference, self._a_block.ravel()

    def bounds(self, state: ArmState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """l and u (2n,): torque rows, then the acceleration bounds."""
        n, arm = self.n, self.arm
        h = state.bias
        lo, up = self._lower, self._upper
        np.subtract(self._neg_tau, h, out=lo[:n])
        np.subtract(arm.tau_max, h, out=up[:n])
        # PositionLimit.velocity_bounds and VelocityLimit on both sides at once:
        # distances left [d_up; d_down] (2n), allowed speeds min(v_max, √(2 a d), d / dt).
        d = np.maximum(self._sign * np.concatenate((state.q, state.q)) + self._offset, 0.0)
        speed = np.minimum(np.minimum(np.sqrt(self._two_a * d), d / dt), self._v2)
        qd = state.qd
        np.subtract(speed[:n], qd, out=up[n:])
        np.subtract(-speed[n:], qd, out=lo[n:])
        lo[n:] /= dt
        up[n:] /= dt
        return lo, up

    def solve(self, state: ArmState, reference: np.ndarray, dt: float) -> Solution:
        start = time.perf_counter()
        if self.shortcut:
            # P is diagonal, so the unconstrained minimiser is q̈*/(1 + ε); when it meets every
            # row it is the QP's exact optimum and OSQP has nothing to add.
            x = reference * (2.0 / self.w)
            lo, up = self.bounds(state, dt)
            n = self.n
            ax = state.mass_matrix @ x
            if np.all(lo[:n] <= ax) and np.all(ax <= up[:n]) and np.all(lo[n:] <= x) and np.all(x <= up[n:]):
                return Solution(x, True, "solved (unconstrained)", 0, time.perf_counter() - start)
        q, ax, lo, up = self.fill(state, reference, dt)
        s = self._solver
        s.update_data_vec(q=q, l=lo, u=up)
        s.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
        s.solve()
        info = s.info
        x = np.array(s.solution.x)
        ok = info.status_val in _OSQP_OK and is_finite(x)
        if not ok:
            x = np.full(self.n, np.nan)
            self._setup()
        return Solution(x, bool(ok), str(info.status), int(info.iter), time.perf_counter() - start)

    def reset(self) -> None:
        """A fresh set-up: no warm start and OSQP's step size back to its default, so an
        episode's commands do not depend on the one before."""
        self._setup()
