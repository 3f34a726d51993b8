"""Gymnasium's Pusher-v5 (``gym:Pusher-v5``), its 7-DoF arm driven by the project's QP tracker.

The environment is Gymnasium's own: its model (the actuators named and a site added at
the fingertip through MjSpec, nothing else changed), its reset distribution (object
and goal drawn from ``seed``) and its reward. It is stepped one physics step (10 ms) at a
time so that the QP tracker runs at 100 Hz under the arm's joint ranges and its ±2 Nm
control range; observations and targets are taken every 5 steps (20 Hz, Pusher's own
frame rate), and the return reported is the sum of Pusher's reward at those frames,
as the standard environment (frame skip 5) computes it.

- observations: ``joint_states`` and ``joint_vel`` (7 each), ``gripper_states`` (empty:
  the arm has no fingers), ``ee_pos`` (the fingertip), ``object_state`` (object and goal
  positions);
- targets (the action): 7 joint positions [rad] for the tracker;
- success: the object within 5 cm of the goal at the end of the episode (5 s).

Not yet wired into ``collect`` and ``run``: a scripted expert is missing. Pusher's hand
is a fork (a bar across the wrist, two prongs forward) whose only colliding parts are on
the wrist link, and a first expert (fingertip behind the object on the line from the
goal, fork turned along it by differential IK, then pushing) did not reach its pushing
pose: the wrist roll and flex joints run into their ranges and the way round the object
sweeps it.
"""

from __future__ import annotations

import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from controllers import Arm, ControllerError, QPTracker, TrackerConfig, TrackingTarget
from sims.env import Goal
from sims.exceptions import InvalidActionError, SimError

TASK = "gym:Pusher-v5"
JOINTS = ("r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_upper_arm_roll_joint", "r_elbow_flex_joint",
          "r_forearm_roll_joint", "r_wrist_flex_joint", "r_wrist_roll_joint")  # fmt: skip
ACTUATORS = tuple(f"motor_{j}" for j in JOINTS)
TIP_SITE = "fingertip"
# Pusher's MJCF gives no velocity limits; the tracker needs some. 3 rad/s leaves the arm
# faster than the expert ever asks for while bounding what a learnt target can demand.
VELOCITY_LIMITS = np.full(7, 3.0)
FRAME_STEPS = 5  # physics steps (10 ms) per observation, as Pusher-v5's frame skip
EPISODE_FRAMES = 100  # 5 s, Pusher-v5's episode length
SUCCESS_RADIUS = 0.05  # [m] object to goal at the end of the episode
ACTION_LAYOUT = {"dim": 7, "relative_to": "joint_states", "relative_dims": 7}


def pusher_xml() -> str:
    """Pusher-v5's MJCF with named actuators and a fingertip site (what the tracker needs)."""
    import gymnasium

    spec = mujoco.MjSpec.from_file(str(Path(gymnasium.__file__).parent / "envs/mujoco/assets/pusher_v5.xml"))
    for actuator in spec.actuators:
        actuator.name = f"motor_{actuator.target}"
    spec.body("tips_arm").add_site(name=TIP_SITE)
    spec.compile()
    return str(spec.to_xml())


class PusherEnv:
    """Pusher-v5 with the QP tracker inside: ``step(q_target)`` advances one 20 Hz frame."""

    def __init__(self, image_size: int = 0) -> None:
        import gymnasium as gym

        if image_size:
            raise SimError(f"Pusher is state-only here (no camera of its own); got image_size {image_size}, expected 0")
        with tempfile.TemporaryDirectory() as tmp:
            xml = Path(tmp) / "pusher_odeplan.xml"
            xml.write_text(pusher_xml())
            env: Any = gym.make("Pusher-v5", xml_file=str(xml), frame_skip=1, max_episode_steps=None).unwrapped
        self.env = env
        self.model, self.data = env.model, env.data
        self.arm = Arm(self.model, JOINTS, ACTUATORS, VELOCITY_LIMITS, site=TIP_SITE)
        self.dt = float(self.model.opt.timestep)
        self.tracker = QPTracker(self.arm, TrackerConfig(dt=self.dt, kp=400.0, kd=40.0))
        self.frame_rate = 1.0 / (self.dt * FRAME_STEPS)
        self.task = TASK
        self.image_size = 0
        self.instruction = "push the object to the goal (Gymnasium Pusher-v5)"
        self.goal: Goal | None = None
        self.frames = 0
        self.episode_return = 0.0
        self.qp_status: Counter[str] = Counter()
        self.limit_violations = 0
        self.tracking_errors: list[float] = []

    @property
    def time(self) -> float:
        return self.frames * FRAME_STEPS * self.dt

    def reset(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self.env.reset(seed=int(seed))
        self.tracker.reset()
        self.frames = 0
        self.episode_return = 0.0
        self.qp_status = Counter()
        self.limit_violations = 0
        self.tracking_errors = []
        obs = self.observe()
        goal_state = {k: v.copy() for k, v in obs.items()}
        goal_state["object_state"][:3] = obs["object_state"][3:]  # the object on the goal; the arm as it is
        self.goal = Goal(None, goal_state, self.instruction)
        return obs, {"seed": seed}

    def observe(self) -> dict[str, np.ndarray]:
        d = self.data
        return {
            "joint_states": d.qpos[:7].copy(),
            "joint_vel": d.qvel[:7].copy(),
            "gripper_states": np.zeros(0),
            "ee_pos": d.site_xpos[self.arm.site_id].copy(),
            "object_state": np.concatenate([d.body("object").xpos, d.body("goal").xpos]),
        }

    def object_to_goal(self) -> float:
        return float(np.linalg.norm(self.data.body("object").xpos[:2] - self.data.body("goal").xpos[:2]))

    def step(self, target: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Track 7 joint targets for one frame (5 physics steps with the tracker at 100 Hz).

        terminated is never set (success is judged at the end); truncated after 100 frames."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (7,) or not np.all(np.isfinite(target)):
            raise InvalidActionError(f"a Pusher target is 7 finite joint positions [rad], got {target}")
        target = np.clip(target, self.arm.q_min, self.arm.q_max)
        reward = 0.0
        lo, hi = self.arm.q_min - 1e-3, self.arm.q_max + 1e-3
        for _ in range(FRAME_STEPS):
            mujoco.mj_forward(self.model, self.data)
            state = self.arm.read_state(self.data)
            try:
                cmd = self.tracker.command(state, TrackingTarget(target), validate=False)
            except ControllerError as err:
                cmd = self.tracker.fallback(state, f"tracker: {err}")
            self.qp_status[cmd.status] += 1
            self.tracking_errors.append(float(np.max(np.abs(target - state.q))))
            self.limit_violations += int(np.any(state.q < lo) or np.any(state.q > hi))
            reward = float(self.env.step(np.clip(cmd.torques, -self.arm.tau_max, self.arm.tau_max))[1])
        self.frames += 1
        self.episode_return += float(reward)  # Pusher's reward at the frame, as with frame skip 5
        truncated = self.frames >= EPISODE_FRAMES
        return self.observe(), float(reward), False, truncated, {"success": self.object_to_goal() < SUCCESS_RADIUS}

    def close(self) -> None:
        self.env.close()
