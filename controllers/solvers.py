"""QP back-ends behind one interface, chosen by name.

``osqp`` uses OSQP directly: the problem is set up once, later problems only update
the matrix values and bounds in place (the sparsity pattern is kept and grows only
if a new non-zero appears), and each solve is warm-started from the last. Every
other name goes through ``qpsolvers`` (``qp:daqp``, ``qp:quadprog``, ``qp:osqp``, …),
which is slower per call but lets any installed solver be compared on the same
problem. A failed solve is a ``Solution`` with ``success=False``, never an exception.
"""

from __future__ import annotations

import time
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from controllers.exceptions import UnknownNameError
from controllers.problem import QPProblem


@dataclass(slots=True)
class Solution:
    """x: (n,) the minimiser (NaN when none was found); status: the solver's word;
    iterations: -1 where the back-end does not say; solve_time: [s] wall time."""

    x: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float


class Solver(ABC):
    """Solves ``QPProblem``s; may keep state between calls (set-up, warm start)."""

    name: str

    @abstractmethod
    def solve(self, problem: QPProblem) -> Solution: ...

    @abstractmethod
    def reset(self) -> None:
        """Forget any warm start (for example after a jump in the state)."""


OSQP_OK = (1, 2)  # OSQP_SOLVED, OSQP_SOLVED_INACCURATE
OSQP_MAX_ITER = 7  # OSQP_MAX_ITER_REACHED
OSQP_INFTY = 1e30  # OSQP's infinity: a row bound at or beyond it is no bound


@dataclass(frozen=True)
class _RowForm:
    """OSQP's form: bounds folded into rows l ≤ A x ≤ u."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


def _pattern_indices(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of mask's non-zeros in CSC storage order."""
    cols, rows = np.nonzero(mask.T)
    return rows, cols


class OsqpSolver(Solver):
    """OSQP used directly, set up once and updated in place."""

    name = "osqp"

    def __init__(
        self, eps_abs: float = 1e-5, eps_rel: float = 1e-5, max_iter: int = 4000, polish: bool = False
    ) -> None:
        self.settings: dict[str, Any] = dict(
            eps_abs=eps_abs,
            eps_rel=eps_rel,
            max_iter=max_iter,
            polishing=polish,
            verbose=False,
            warm_starting=True,
            check_termination=10,
        )
        self.reset()

    def reset(self) -> None:
        self._solver: Any = None
        self._shape: tuple[int, int] | None = None
        self._x: np.ndarray | None = None
        self._status_val = 0

    def _setup(self, problem: _RowForm, p_mask: np.ndarray, a_mask: np.ndarray) -> None:
        import osqp

        self._p_mask, self._a_mask = p_mask, a_mask
        self._p_rows, self._p_cols = _pattern_indices(p_mask)
        self._a_rows, self._a_cols = _pattern_indices(a_mask)
        n, m = problem.q.shape[0], problem.A.shape[0]
        P = sp.csc_matrix((problem.P[self._p_rows, self._p_cols], (self._p_rows, self._p_cols)), shape=(n, n))
        A = sp.csc_matrix((problem.A[self._a_rows, self._a_cols], (self._a_rows, self._a_cols)), shape=(m, n))
        solver = osqp.OSQP()
        solver.setup(P, problem.q, A, problem.lower, problem.upper, **self.settings)
        # The wrapper's update() and solve() cache data for derivatives and build
        # result namespaces on every call; the hot path talks to the extension.
        self._wrapper, self._solver, self._shape = solver, solver._solver, (n, m)
        self._infinity = float(solver.constant("OSQP_INFTY"))

    def solve(self, problem: QPProblem) -> Solution:
        start = time.perf_counter()
        if not problem.feasible_bounds():
            return Solution(np.full(problem.n, np.nan), False, "infeasible: empty bound interval", 0, 0.0)
        try:
            solution = self._solve(problem, start)
            if not solution.success and self._status_val == OSQP_MAX_ITER:  # once more, cold (as in fused.py)
                solution = self._solve(problem, start)
            return solution
        except Exception as err:  # OSQP's data validation or set-up failed: a result, not a crash
            self.reset()
            return Solution(np.full(problem.n, np.nan), False, f"error: {err}", 0, time.perf_counter() - start)

    def _solve(self, problem: QPProblem, start: float) -> Solution:
        n = problem.n
        bounded = np.flatnonzero(np.isfinite(problem.lb) | np.isfinite(problem.ub))
        A = np.concatenate([problem.A, np.eye(n)[bounded]]) if bounded.size else problem.A
        lower = np.concatenate([problem.lower, problem.lb[bounded]])
        upper = np.concatenate([problem.upper, problem.ub[bounded]])
        rows = _RowForm(problem.P, problem.q, A, lower, upper)
        m = A.shape[0]
        p_new = np.triu(problem.P) != 0
        a_new = A != 0
        if self._solver is None or self._shape != (n, m):
            self._setup(rows, p_new, a_new)
        elif np.any(p_new & ~self._p_mask) or np.any(a_new & ~self._a_mask):
            self._setup(rows, p_new | self._p_mask, a_new | self._a_mask)
        else:
            inf = self._infinity
            self._solver.update_data_vec(q=problem.q, l=np.maximum(lower, -inf), u=np.minimum(upper, inf))
            self._solver.update_data_mat(
                P_x=problem.P[self._p_rows, self._p_cols], P_i=None, A_x=A[self._a_rows, self._a_cols], A_i=None
            )
        self._solver.solve()
        info = self._solver.info
        self._status_val = int(info.status_val)
        status = str(info.status)
        x = np.array(self._solver.solution.x, dtype=float)
        ok = info.status_val in OSQP_OK and bool(np.isfinite(x.sum()))
        if not ok:
            x = np.full(n, np.nan)
        if not ok:  # do not warm-start from a failed iterate
            self._setup(rows, p_new | self._p_mask, a_new | self._a_mask)
        return Solution(x, bool(ok), status, int(info.iter), time.perf_counter() - start)


class QpsolversSolver(Solver):
    """Any solver that ``qpsolvers`` knows, by its qpsolvers name."""

    # qpsolvers passes these through; its OSQP defaults are loose for joint-space control.
    DEFAULT_OPTIONS: ClassVar[dict[str, dict[str, Any]]] = {
        # (OSQP's polishing prints from C when it finds no active set, so tolerances instead)
        "osqp": {"eps_abs": 1e-7, "eps_rel": 1e-7, "verbose": False},
    }

    def __init__(self, backend: str, **options: Any) -> None:
        import qpsolvers

        if backend not in qpsolvers.available_solvers:
            raise UnknownNameError(
                f"qpsolvers back-end {backend!r} is not installed; available: {sorted(qpsolvers.available_solvers)}"
            )
        self.backend = backend
        self.name = f"qp:{backend}"
        self.options = {**self.DEFAULT_OPTIONS.get(backend, {}), **options}
        self._x: np.ndarray | None = None

    def reset(self) -> None:
        self._x = None

    def solve(self, problem: QPProblem) -> Solution:
        import qpsolvers

        start = time.perf_counter()
        qp = _to_qpsolvers(problem)
        try:
            with warnings.catch_warnings():  # qpsolvers warns that it converts to sparse for OSQP
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(qp, solver=self.backend, initvals=self._x, **self.options)
            ok = bool(sol.found) and sol.x is not None and bool(np.all(np.isfinite(sol.x)))
            status = "solved" if ok else "not found"
        except Exception as err:  # a back-end failure is a result here, not a crash
            ok, status, sol = False, f"error: {type(err).__name__}: {err}", None
        x = np.asarray(sol.x, dtype=float) if ok and sol is not None else np.full(problem.n, np.nan)
        self._x = x if ok else None
        iters = -1
        if ok and sol is not None and isinstance(sol.extras, dict):
            iters = int(sol.extras.get("iter", sol.extras.get("iterations", -1)) or -1)
        return Solution(x, ok, status, iters, time.perf_counter() - start)


def _to_qpsolvers(problem: QPProblem) -> Any:
    """Equalities to (A, b), single-variable rows to bounds, the rest to G x ≤ h."""
    import qpsolvers

    A, lo, hi = problem.A, problem.lower, problem.upper
    nnz = (A != 0).sum(axis=1)
    eq = np.isclose(lo, hi, rtol=0, atol=1e-12)
    single = (nnz == 1) & ~eq
    general = ~eq & ~single
    lb, ub = problem.lb.copy(), problem.ub.copy()
    for r in np.flatnonzero(single):
        j = int(np.flatnonzero(A[r])[0])
        a = A[r, j]
        b_lo, b_hi = (lo[r] / a, hi[r] / a) if a > 0 else (hi[r] / a, lo[r] / a)
        lb[j], ub[j] = max(lb[j], b_lo), min(ub[j], b_hi)
    G_rows, h_rows = [], []
    for r in np.flatnonzero(general):
        if np.isfinite(hi[r]):
            G_rows.append(A[r])
            h_rows.append(hi[r])
        if np.isfinite(lo[r]):
            G_rows.append(-A[r])
            h_rows.append(-lo[r])
    G = np.array(G_rows) if G_rows else None
    h = np.array(h_rows) if h_rows else None
    Aeq = A[eq] if eq.any() else None
    beq = lo[eq] if eq.any() else None
    finite = np.isfinite(lb) | np.isfinite(ub)
    return qpsolvers.Problem(
        problem.P, problem.q, G, h, Aeq, beq, lb if finite.any() else None, ub if finite.any() else None
    )


SOLVERS = ("osqp", "qp:daqp", "qp:quadprog", "qp:osqp", "qp:proxqp", "qp:clarabel")


def make_solver(name: str, **options: Any) -> Solver:
    """``osqp`` (direct, the default) or ``qp:<backend>`` for any qpsolvers back-end."""
    if name == "osqp":
        return OsqpSolver(**options)
    if name.startswith("qp:"):
        return QpsolversSolver(name[3:], **options)
    raise UnknownNameError(f"unknown solver {name!r}; expected 'osqp' or 'qp:<backend>', e.g. one of {list(SOLVERS)}")
