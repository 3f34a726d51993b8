"""Meta-World's Sawyer driven by joint torques from the project's QP tracker (way (b)).

``metaworld-torque:<task>-v3`` is the Meta-World task of the same name with its mocap
weld switched off and seven joint motors added (through MjSpec, at the Sawyer's torque
limits); nothing of Meta-World is forked. Meta-World's own reset places the scene and
the hand (with the weld, motors off); then the weld is released and the QP tracker
carries the arm, at every physics step (400 Hz), under the joint ranges, the velocity
limits and the torque limits. Meta-World's step, observation and success test run
unchanged: only its ``do_simulation`` is replaced on the instance, so that the tracker's
torques are applied during its five physics steps.

- observations: as ``metaworld:`` (``sims.metaworld``);
- targets (the action): 7 joint positions [rad] and the gripper command in [−1, 1],
  the joints learnt relative to ``joint_states`` (``ACTION_LAYOUT``);
- the expert: Meta-World's scripted policy, its hand motion turned into joint targets by
  inverse kinematics (the hand ``LEAD_STEPS`` of its commanded steps ahead, its
  orientation held as Meta-World's reset left it), its gripper command passed on.

Where it works and where it does not: the scripted policies were written for a hand
that follows the mocap within a step. Reach and drawer-open work torque-driven. Push and
pick-place do not: the policies close the gripper on a schedule made for the mocap hand
(here closing waits until the lagging hand has caught up, so the fingers grasp the puck
instead of landing on it), and then the hand stops 6.3 cm above the table with
``right_j1`` at its upper limit on the IK branch that starts from Meta-World's reset
posture, while the policy waits for 4 cm before it moves to the goal (the mocap hand,
which the weld pulls, gets to 5.5 cm).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from controllers import Arm, QPTracker, TrackerConfig, TrackingTarget
from sims.core.render import Renderer
from sims.core.tracked_step import TrackedStep, TrackingStats
from sims.exceptions import InvalidActionError
from sims.metaworld.mocap import CAMERA, MetaWorldEnv, metaworld_name

PREFIX = "metaworld-torque:"
JOINTS = tuple(f"right_j{i}" for i in range(7))
# Rethink Robotics' Sawyer: peak joint torques [Nm] and speeds [rad/s].
TORQUE_LIMITS = np.array([80.0, 80.0, 40.0, 40.0, 9.0, 9.0, 9.0])
VELOCITY_LIMITS = np.array([1.74, 1.328, 1.957, 1.957, 3.485, 3.485, 4.545])
ACTION_LAYOUT = {"dim": 8, "relative_to": "joint_states", "relative_dims": 7}
LEAD_STEPS = 4  # the expert's hand target leads by this many of its commanded steps
HAND_SITE = "odeplan_hand"
IK_MARGIN = 0.05  # [rad] inside each joint range
CATCH_UP = 0.015  # [m] the hand this close to its target before the gripper may close


class TorqueSawyerEnv(MetaWorldEnv):
    """A Meta-World task with the Sawyer torque-driven by the QP tracker."""

    def __init__(self, task: str, image_size: int = 0, kp: float = 400.0) -> None:
        name = metaworld_name("metaworld:" + task.removeprefix(PREFIX))
        super().__init__("metaworld:" + name, image_size=0)
        self.task = PREFIX + name
        env = self.env
        spec = mujoco.MjSpec.from_file(env.model_name)
        for joint, limit in zip(JOINTS, TORQUE_LIMITS, strict=True):
            spec.add_actuator(name=f"motor_{joint}", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                              ctrllimited=True, ctrlrange=[-limit, limit])  # fmt: skip
        spec.body("hand").add_site(name=HAND_SITE)
        model = spec.compile()
        model.eq_data[:] = env.model.eq_data  # Meta-World sets the weld's relative pose at start-up
        env.model, env.data = model, mujoco.MjData(model)
        self.arm = Arm(model, JOINTS, tuple(f"motor_{j}" for j in JOINTS), VELOCITY_LIMITS, site=HAND_SITE)
        self.tracker = QPTracker(self.arm, TrackerConfig(dt=float(model.opt.timestep), kp=kp, kd=2.0 * kp**0.5))
        self.tracked = TrackedStep(self.tracker)
        self.fingers = np.array([i for i in range(model.nu) if i not in set(self.arm.actuator_idx.tolist())])
        self.image_size = image_size
        self.renderer = Renderer(model, image_size, CAMERA) if image_size else None
        self.hand = model.body("hand").id
        self.scratch = mujoco.MjData(model)  # forward kinematics for the expert's IK
        self.driving = False
        self.closing = False
        self.q_target = np.zeros(7)
        self.hand_rotation = np.eye(3)
        env.do_simulation = self._simulate  # the motors follow the tracker during Meta-World's step

    def _simulate(self, ctrl: Any, n_frames: int) -> None:
        m, d = self.model, self.data
        d.ctrl[self.fingers] = ctrl
        if not self.driving:  # Meta-World's own reset: the weld places the hand, motors off
            d.ctrl[self.arm.actuator_idx] = 0.0
            mujoco.mj_step(m, d, n_frames)
            return
        target = TrackingTarget(self.q_target)
        for _ in range(n_frames):
            mujoco.mj_forward(m, d)
            d.ctrl[self.arm.actuator_idx] = self.tracked.command(d, target).torques
            mujoco.mj_step(m, d)
        mujoco.mj_rnePostConstraint(m, d)

    # --- episodes -----------------------------------------------------------------
    def _reset_raw(self, seed: int) -> np.ndarray:
        self.driving = False
        super()._reset_raw(seed)  # Meta-World's reset, the weld on
        d = self.data
        d.eq_active[:] = 0  # released: from here the motors carry the arm
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)
        self.q_target = d.qpos[self.arm.qpos_idx].copy()
        self.hand_rotation = d.xmat[self.hand].reshape(3, 3).copy()
        self.tracked.reset()
        self.closing = False
        self.driving = True
        self._raw = np.asarray(self.env._get_obs(), dtype=np.float64)
        return self._raw

    def _expert_step(self) -> tuple[bool, bool]:
        _, _, success, truncated, _ = self.step(self.expert_target())
        return success, truncated

    def step(self, target: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Track 7 joint targets [rad] and send the gripper command for one step (12.5 ms)."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (8,) or not np.all(np.isfinite(target)):
            raise InvalidActionError(f"a torque-driven Sawyer target is 7 joint positions and a gripper command, "
                                     f"8 finite values; got {target}")  # fmt: skip
        self.q_target = np.clip(target[:7], self.arm.q_min, self.arm.q_max)
        with self._quiet():
            raw, reward, _, truncated, info = self.env.step(np.array([0.0, 0.0, 0.0, target[7]], dtype=np.float32))
        self.steps += 1
        self._raw = np.asarray(raw, dtype=np.float64)
        return self.observe(), float(reward), bool(info["success"]), bool(truncated), dict(info)

    def _forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.scratch
        d.qpos[:] = self.data.qpos
        d.qpos[self.arm.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        return d.xpos[self.hand].copy(), d.xmat[self.hand].reshape(3, 3)

    def joint_target(self, hand: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Joint positions putting the hand at ``hand`` with its reset orientation (bounded
        least squares, a light pull towards ``start`` keeping one IK branch)."""
        from scipy.optimize import least_squares

        lo, hi = self.arm.q_min + IK_MARGIN, self.arm.q_max - IK_MARGIN
        start = np.clip(start, lo, hi)

        def residual(q: np.ndarray) -> np.ndarray:
            x, rot = self._forward(q)
            return np.concatenate([10.0 * (x - hand), 0.5 * (rot - self.hand_rotation).ravel(), 0.05 * (q - start)])

        return np.asarray(least_squares(residual, start, bounds=(lo, hi), max_nfev=100).x)

    def expert_target(self) -> np.ndarray:
        """Meta-World's scripted policy at the current state, as joint targets and gripper."""
        with self._quiet():
            a = np.clip(self.policy.get_action(self._raw.copy()), -1.0, 1.0)
        env = self.env
        hand = np.clip(self.data.xpos[self.hand] + a[:3] * env.action_scale * LEAD_STEPS, env.mocap_low,
                       env.mocap_high)  # fmt: skip
        q = self.joint_target(hand, self.q_target)
        return np.concatenate([q, [self._gripper(a[3], hand)]])

    def _gripper(self, command: float, hand_target: np.ndarray) -> float:
        """The policy's gripper command, except that closing waits until the hand has caught up
        with where the policy sends it (the policies close on a schedule made for a mocap hand,
        which is there at once; the torque-driven hand lags, and fingers closed early land on
        the object). Once closed it stays so until the policy opens."""
        if command <= 0:
            self.closing = False
        elif not self.closing:
            self.closing = float(np.linalg.norm(hand_target - self.data.xpos[self.hand])) < CATCH_UP
        return float(command) if self.closing else -1.0

    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate([self.arm.q_min, [-1.0]]), np.concatenate([self.arm.q_max, [1.0]])

    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs["joint_states"], [-1.0]])

    def target_error(self, target: np.ndarray, obs: dict[str, np.ndarray]) -> float:
        """Largest joint error [rad]."""
        return float(np.max(np.abs(target[:7] - obs["joint_states"])))

    def tracking(self) -> TrackingStats:
        return self.tracked.stats

    def env_args(self) -> dict[str, Any]:
        return {
            **super().env_args(),
            "type": "metaworld-torque",
            "action": "joint position targets (7) [rad] for the QP tracker and the gripper command in [-1, 1]",
            "action_layout": ACTION_LAYOUT,
        }
