"""The default tracking QP, filled in place for OSQP's extension at control rate.

``QPTracker.build`` stacks Task and Limit objects: clear, general, and about a
hundred numpy calls. At 500 Hz in Python those calls cost more than the solve,
so for the default task set and the direct OSQP back-end the same problem is
written straight into preallocated arrays in OSQP's storage order. The
formulas are those of ``AccelerationTask``, ``AccelerationRegularisation``,
``TorqueLimit``, ``VelocityLimit`` and ``PositionLimit``; a test checks that
both paths give the same problem and the same solution.

Storage: variables q̈ (n); rows [M (n rows, dense); I (n rows)]; P constant
(2 (1 + ε) I), q = −2 q̈*. OSQP keeps the factorisation pattern from the first
set-up. Every array below is allocated once; the hot path writes into views.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from controllers.arm import Arm, ArmState, is_finite
from controllers.limits import PositionLimit
from controllers.solvers import OSQP_INFTY, OSQP_MAX_ITER, OSQP_OK, Solution


class FusedOsqpTracking:
    """OSQP set up once for the n-joint tracking QP; ``solve`` updates it in place."""

    name = "osqp"

    def __init__(
        self, arm: Arm, position_limit: PositionLimit, weight: float, settings: dict[str, object], shortcut: bool = True
    ) -> None:
        n = self.n = arm.n
        self.shortcut = shortcut
        self.arm, self.position_limit = arm, position_limit
        self.w = 2.0 * weight
        margin = position_limit.margin
        self._tau = arm.tau_max.copy()
        self._neg_tau = -arm.tau_max
        self._hi = arm.q_max - margin
        self._lo = arm.q_min + margin
        self._two_a = np.concatenate((2.0 * position_limit.braking,) * 2) * np.ones(2 * n)
        self._v2 = np.concatenate((arm.velocity_limits, arm.velocity_limits))
        self._a_block = np.ones((n, n + 1))  # column j of A in CSC order: M[:, j], then the 1 of row n + j
        self._a_m = self._a_block[:, :n]
        self._a_flat = self._a_block.reshape(-1)
        self._lower, self._upper = np.empty(2 * n), np.empty(2 * n)
        self._lo_tau, self._lo_acc = self._lower[:n], self._lower[n:]
        self._up_tau, self._up_acc = self._upper[:n], self._upper[n:]
        self._dist = np.empty(2 * n)  # distances to the limits less the margin: [up; down]
        self._dist_up, self._dist_down = self._dist[:n], self._dist[n:]
        self._speed = np.empty(2 * n)  # allowed speeds toward [upper; lower] limits
        self._speed_up, self._speed_down = self._speed[:n], self._speed[n:]
        self._rows = np.empty(2 * n)  # A x, to test the unconstrained minimiser
        self._rows_m, self._rows_i = self._rows[:n], self._rows[n:]
        self._t1, self._t2 = np.empty(2 * n), np.empty(2 * n)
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
        # The wrapper's update() and solve() cache data for derivatives and build result
        # namespaces on every call; the hot path talks to the extension object directly.
        self._wrapper, self._solver = wrapper, wrapper._solver

    def fill(self, state: ArmState, reference: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
        """q, A's values, l and u in OSQP's storage order."""
        lo, up = self.bounds(state, dt)
        return (*self._matrices(state, reference), lo, up)

    def _matrices(self, state: ArmState, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._a_m[...] = state.mass_matrix.T
        return -2.0 * reference, self._a_flat

    def bounds(self, state: ArmState, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """l and u (2n,): torque rows |M q̈ + h| ≤ τ_max, then the bounds on q̈ from the
        velocity limits and the braking position limits (``PositionLimit.velocity_bounds``)."""
        h, q, qd = state.bias, state.q, state.qd
        np.subtract(self._neg_tau, h, out=self._lo_tau)
        np.subtract(self._tau, h, out=self._up_tau)
        d, speed = self._dist, self._speed
        np.subtract(self._hi, q, out=self._dist_up)
        np.subtract(q, self._lo, out=self._dist_down)
        np.maximum(d, 0.0, out=d)
        np.multiply(d, self._two_a, out=speed)
        np.sqrt(speed, out=speed)
        d *= 1.0 / dt
        np.minimum(speed, d, out=speed)
        np.minimum(speed, self._v2, out=speed)
        inv_dt = 1.0 / dt
        np.subtract(self._speed_up, qd, out=self._up_acc)
        np.add(self._speed_down, qd, out=self._lo_acc)
        self._up_acc *= inv_dt
        self._lo_acc *= -inv_dt
        return self._lower, self._upper

    def solve(self, state: ArmState, reference: np.ndarray, dt: float) -> Solution:
        start = time.perf_counter()
        lo, up = self.bounds(state, dt)
        if self.shortcut:
            # P is diagonal, so the unconstrained minimiser is q̈*/(1 + ε); when it meets every
            # row it is the QP's exact optimum and OSQP has nothing to add.
            x = reference * (2.0 / self.w)
            rows, t1, t2 = self._rows, self._t1, self._t2
            np.matmul(state.mass_matrix, x, out=self._rows_m)
            self._rows_i[...] = x
            np.subtract(lo, rows, out=t1)
            np.subtract(rows, up, out=t2)
            np.maximum(t1, t2, out=t1)
            if t1.max() <= 0.0:
                return Solution(x, True, "solved (unconstrained)", 0, time.perf_counter() - start)
        q, ax = self._matrices(state, reference)
        return self._osqp(q, ax, lo, up, start)

    def brake(self, state: ArmState, reference: np.ndarray, dt: float) -> Solution:
        """The q̈ nearest ``reference`` clipped into the velocity and braking bounds, subject to
        the torque rows alone: for a step whose full QP has no solution (a contact has driven a
        joint toward its range faster than the motors can stop it within the margin), the arm
        then brakes as hard as its torque limits allow instead of going limp. The torque-only
        problem always has a solution: τ = 0 meets it."""
        start = time.perf_counter()
        lo, up = self.bounds(state, dt)
        safe = np.minimum(np.maximum(reference, self._lo_acc), self._up_acc)
        self._lo_acc[...] = -OSQP_INFTY
        self._up_acc[...] = OSQP_INFTY
        q, ax = self._matrices(state, safe)
        return self._osqp(q, ax, lo, up, start)

    def _osqp(self, q: np.ndarray, ax: np.ndarray, lo: np.ndarray, up: np.ndarray, start: float) -> Solution:
        iterations = 0
        for attempt in range(2):
            s = self._solver
            try:
                s.update_data_vec(q=q, l=lo, u=up)
                s.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
                s.solve()
            except Exception as err:  # OSQP rejected the data (NaN, l > u): a result, not a crash
                self._setup()
                return Solution(np.full(self.n, np.nan), False, f"error: {err}", 0, time.perf_counter() - start)
            info = s.info
            iterations += int(info.iter)
            x = np.array(s.solution.x)
            ok = info.status_val in OSQP_OK and is_finite(x)
            if not ok:
                x = np.full(self.n, np.nan)
                self._setup()  # never warm-start from a failed iterate
            # A warm start from far away can exhaust the iterations where a cold one converges
            # (seen at a joint limit with a target far outside the range): one more try, cold.
            if ok or attempt or info.status_val != OSQP_MAX_ITER:
                break
        return Solution(x, bool(ok), str(info.status), iterations, time.perf_counter() - start)

    def reset(self) -> None:
        """A fresh set-up: no warm start and OSQP's step size back to its default, so an
        episode's commands do not depend on the one before."""
        self._setup()
