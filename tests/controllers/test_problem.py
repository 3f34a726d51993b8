from __future__ import annotations

import numpy as np

from controllers.problem import Bounds, Constraint, Objective, stack
from controllers.solvers import make_solver


def test_stack_sums_objectives_concatenates_rows_and_intersects_bounds():
    p = stack(
        2,
        [Objective(np.eye(2), np.array([1.0, 0.0])), Objective(np.eye(2), np.array([0.0, 2.0]))],
        [
            Constraint(np.array([[1.0, 1.0]]), np.array([-1.0]), np.array([1.0])),
            Bounds(np.array([-3.0, -1.0]), np.array([3.0, 1.0])),
            Bounds(np.array([-2.0, -5.0]), np.array([5.0, 0.5])),
        ],
    )
    np.testing.assert_array_equal(p.P, 2 * np.eye(2))
    np.testing.assert_array_equal(p.q, [1.0, 2.0])
    np.testing.assert_array_equal(p.lb, [-2.0, -1.0])
    np.testing.assert_array_equal(p.ub, [3.0, 0.5])
    assert p.A.shape == (1, 2)


def test_solvers_find_the_known_optimum_of_a_small_problem():
    """min ½‖x‖² − [2, 2]·x s.t. x₀ + x₁ ≤ 1, 0 ≤ x₁ ≤ 0.2 → x = (0.8, 0.2)."""
    p = stack(
        2,
        [Objective(np.eye(2), np.array([-2.0, -2.0]))],
        [
            Constraint(np.array([[1.0, 1.0]]), np.array([-np.inf]), np.array([1.0])),
            Bounds(np.array([-np.inf, 0.0]), np.array([np.inf, 0.2])),
        ],
    )
    for name in ("osqp", "qp:daqp", "qp:osqp"):
        solution = make_solver(name).solve(p)
        assert solution.success, name
        np.testing.assert_allclose(solution.x, [0.8, 0.2], atol=1e-4)
        assert p.violation(solution.x) < 1e-4


def test_infeasible_problem_is_a_result_not_an_exception():
    p = stack(1, [Objective(np.eye(1), np.zeros(1))], [Bounds(np.array([1.0]), np.array([0.0]))])
    for name in ("osqp", "qp:daqp"):
        solution = make_solver(name).solve(p)
        assert not solution.success and np.all(np.isnan(solution.x))
