"""Finite-difference checks of every Jacobian the controllers use."""

from __future__ import annotations

import mujoco
import numpy as np

from controllers import DiffIK
from controllers.ik import orientation_error
from sims.panda.robot import HOME


def _random_q(arm, rng):
    return rng.uniform(arm.q_min + 0.2, arm.q_max - 0.2)


def central_differences(f, q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Columns f(q, j, ε) / 2ε, where f returns the change between q + ε e_j and q − ε e_j."""
    return np.column_stack([f(q, j, eps) / (2 * eps) for j in range(q.shape[0])])


def test_site_position_jacobian_matches_finite_differences(panda):
    _, _, arm = panda
    ik = DiffIK(arm)
    rng = np.random.default_rng(0)

    def diff(q, j, eps):
        dq = np.eye(7)[j] * eps
        return ik.forward(q + dq)[0] - ik.forward(q - dq)[0]

    for _ in range(10):
        q = _random_q(arm, rng)
        np.testing.assert_allclose(ik.forward(q)[2], central_differences(diff, q), atol=1e-7)


def test_site_rotation_jacobian_matches_finite_differences(panda):
    """J_r maps joint rates to the world-frame angular velocity of the site: the
    rotation vector from quat(q − ε e_j) to quat(q + ε e_j) is 2ε J_r[:, j]."""
    _, _, arm = panda
    ik = DiffIK(arm)
    rng = np.random.default_rng(1)

    def diff(q, j, eps):
        dq = np.eye(7)[j] * eps
        return orientation_error(ik.forward(q + dq)[1], ik.forward(q - dq)[1])

    for _ in range(10):
        q = _random_q(arm, rng)
        np.testing.assert_allclose(ik.forward(q)[3], central_differences(diff, q), atol=1e-7)


def test_torque_rows_are_the_inverse_dynamics(panda):
    """The tracker's torque rows use τ = M q̈ + h; MuJoCo's own inverse dynamics agree, and
    ∂τ/∂q̈ (by finite differences of mj_inverse) is the mass matrix M."""
    model, data, arm = panda
    rng = np.random.default_rng(2)
    for _ in range(5):
        data.qpos[:7] = _random_q(arm, rng)
        data.qvel[:7] = rng.uniform(-1, 1, 7)
        mujoco.mj_forward(model, data)
        state = arm.read_state(data)
        qacc = rng.uniform(-5, 5, 7)

        def tau(acc: np.ndarray) -> np.ndarray:
            data.qacc[:] = 0
            data.qacc[:7] = acc
            mujoco.mj_inverse(model, data)
            # qfrc_inverse: what the motors must add to the passive forces to produce qacc
            return data.qfrc_inverse[:7].copy()

        np.testing.assert_allclose(state.mass_matrix @ qacc + state.bias, tau(qacc), atol=1e-8)
        eps = 1e-4
        fd = np.column_stack([(tau(qacc + eps * e) - tau(qacc - eps * e)) / (2 * eps) for e in np.eye(7)])
        np.testing.assert_allclose(fd, state.mass_matrix, atol=1e-7)


def test_home_pose_points_the_gripper_down(panda):
    _, _, arm = panda
    pos, quat, _, _ = DiffIK(arm).forward(HOME)
    assert abs(pos[2] - 0.47) < 0.01 and abs(pos[0] - 0.40) < 0.01
    assert np.linalg.norm(orientation_error(np.array([0.0, 1.0, 0.0, 0.0]), quat)) < 1e-3
