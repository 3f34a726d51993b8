"""The tracker's QP and its solvers: the fused kernel builds the documented problem, OSQP and
daqp agree, and a problem no solver can meet brakes or falls back within the torque limits."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from controllers import QPTracker, TrackerConfig, TrackingTarget
from controllers.problem import QPProblem
from controllers.solvers import Solution, Solver
from sims.panda import scene
from sims.panda.robot import HOME

DT = scene.PHYSICS_DT


def _osqp_rows(problem: QPProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stacked problem in OSQP's form: rows [A; I], bounds [l, lb], [u, ub]."""
    n = problem.n
    return (
        np.vstack([problem.A, np.eye(n)]),
        np.concatenate([problem.lower, problem.lb]),
        np.concatenate([problem.upper, problem.ub]),
    )


def test_fused_kernel_builds_the_same_problem_as_the_task_and_limit_objects(panda):
    model, data, arm = panda
    tracker = QPTracker(arm)
    rng = np.random.default_rng(3)
    for _ in range(20):
        data.qpos[:7] = rng.uniform(arm.q_min, arm.q_max)
        data.qvel[:7] = rng.uniform(-1, 1, 7) * arm.velocity_limits
        mujoco.mj_forward(model, data)
        state = arm.read_state(data)
        target = TrackingTarget(rng.uniform(arm.q_min, arm.q_max), rng.uniform(-1, 1, 7))
        problem = tracker.build(state, target)
        q, a_values, lo, up = tracker._fused.fill(state, tracker.reference_acceleration(state, target), DT)
        A, l_ref, u_ref = _osqp_rows(problem)
        cols, rows = np.nonzero(A.T != 0)
        np.testing.assert_allclose(q, problem.q)
        np.testing.assert_allclose(a_values[a_values != 0], A[rows, cols])
        np.testing.assert_allclose(lo, l_ref)
        np.testing.assert_allclose(up, u_ref)
        np.testing.assert_allclose(np.diag(problem.P), tracker._fused.w * np.ones(7))


@pytest.mark.parametrize("active", [False, True])
def test_osqp_and_daqp_agree(panda, active):
    """The same problems through OSQP (direct) and daqp (through qpsolvers) give the same
    accelerations to 1e-4 relative to their size, with and without active constraints."""
    model, data, arm = panda
    osqp_tracker = QPTracker(arm, TrackerConfig(unconstrained_shortcut=False))
    daqp_tracker = QPTracker(arm, TrackerConfig(solver="qp:daqp"))
    rng = np.random.default_rng(4)
    n_active = 0
    for _ in range(30):
        inset = 0.1 if active else 0.7  # far from the joint limits and at rest: nothing binds
        data.qpos[:7] = rng.uniform(arm.q_min + inset, arm.q_max - inset)
        data.qvel[:7] = rng.uniform(-0.5, 0.5, 7) * arm.velocity_limits if active else 0.0
        mujoco.mj_forward(model, data)
        state = arm.read_state(data)
        step = 2.0 if active else 0.01
        target = TrackingTarget(state.q + rng.uniform(-step, step, 7))
        a = osqp_tracker.command(state, target)
        b = daqp_tracker.command(state, target)
        assert a.ok and b.ok
        scale = max(1.0, float(np.max(np.abs(b.qdd))))
        assert np.max(np.abs(a.qdd - b.qdd)) <= 1e-4 * scale
        n_active += not np.allclose(b.qdd, osqp_tracker.reference_acceleration(state, target) / (1 + 1e-6))
    assert (n_active > 20) if active else (n_active == 0)


def test_unconstrained_shortcut_gives_the_qp_optimum(panda):
    _model, data, arm = panda
    fast = QPTracker(arm)
    full = QPTracker(arm, TrackerConfig(unconstrained_shortcut=False))
    state = arm.read_state(data)
    target = TrackingTarget(HOME + 0.005)
    a, b = fast.command(state, target), full.command(state, target)
    assert a.status == "solved (unconstrained)" and b.status.startswith("solved")
    np.testing.assert_allclose(a.torques, b.torques, atol=1e-4)


def test_infeasible_problem_brakes_within_the_torque_limits(panda):
    """A joint racing at 20× its velocity limit cannot be brought into range in one step
    within the torque limits. The tracker brakes: the torque-feasible q̈ nearest to the
    velocity and braking bounds, so the velocities after the step are closer to ones that can
    still stop in range than under the damped fallback (which ``brake_when_infeasible=False``
    gives, as before)."""
    model, data, arm = panda
    data.qvel[:7] = 20 * arm.velocity_limits
    mujoco.mj_forward(model, data)
    state = arm.read_state(data)
    for config in (TrackerConfig(), TrackerConfig(solver="qp:daqp")):
        tracker = QPTracker(arm, config)
        cmd = tracker.command(state, TrackingTarget(HOME))
        assert cmd.ok and cmd.status.startswith("braking (solver")
        assert np.all(np.abs(cmd.torques) <= arm.tau_max + 1e-9)
        problem = tracker.build(state, TrackingTarget(HOME))
        safe = np.clip(tracker.reference_acceleration(state, TrackingTarget(HOME)), problem.lb, problem.ub)
        limp = QPTracker(arm, dataclasses.replace(config, brake_when_infeasible=False))
        fallback = limp.command(state, TrackingTarget(HOME))
        assert fallback.status.startswith("fallback")
        expected = np.clip(state.bias - config.fallback_damping * state.qd, -arm.tau_max, arm.tau_max)
        np.testing.assert_allclose(fallback.torques, expected)
        limp_qdd = np.linalg.solve(state.mass_matrix, fallback.torques - state.bias)
        assert np.linalg.norm(cmd.qdd - safe) < np.linalg.norm(limp_qdd - safe)  # the optimum of the two
    # and the next feasible step is solved again
    data.qvel[:] = 0
    mujoco.mj_forward(model, data)
    assert tracker.command(arm.read_state(data), TrackingTarget(HOME)).status.startswith("solved")


class _NeverSolves(Solver):
    name = "never"

    def solve(self, problem: QPProblem) -> Solution:
        return Solution(np.full(problem.n, np.nan), False, "not found", 0, 0.0)

    def reset(self) -> None:
        pass


def test_a_solver_that_finds_nothing_falls_back_to_damped_gravity_compensation(panda):
    _model, data, arm = panda
    state = arm.read_state(data)
    config = TrackerConfig()
    cmd = QPTracker(arm, config, solver=_NeverSolves()).command(state, TrackingTarget(HOME + 0.1, gripper=0.02))
    assert cmd.status == "fallback: solver never: not found; braking: not found"
    expected = np.clip(state.bias - config.fallback_damping * state.qd, -arm.tau_max, arm.tau_max)
    np.testing.assert_allclose(cmd.torques, expected)
    assert cmd.gripper_force != 0.0 and np.all(np.isnan(cmd.qdd))
