"""Gymnasium's Pusher-v5 (``gym:Pusher-v5``), its 7-DoF arm driven by the project's QP tracker.

The environment is Gymnasium's own: its model (the actuators named and a site added at
the fingertip through MjSpec, nothing else changed), its reset distribution (object
drawn from ``seed``, the goal fixed) and its reward. It is stepped one physics step
(10 ms) at a time so that the QP tracker runs at 100 Hz under the arm's joint ranges and
its ±2 Nm control range; observations and targets are taken every 5 steps (20 Hz,
Pusher's own frame rate), and the return reported is the sum of Pusher's reward at those
frames, as the standard environment (frame skip 5) computes it.

- observations: ``joint_states`` and ``joint_vel`` (7 each), ``gripper_states`` (empty:
  the arm has no fingers), ``ee_pos`` (the fingertip), ``object_state`` (object and goal
  positions), ``object_vel`` (the object's planar velocity [m/s] over the last
  ``VELOCITY_FRAMES`` frames, as a tracker differencing its positions gives it:
  ``object_velocity``; no shipped model reads it);
- targets (the action): 7 joint positions [rad] for the tracker (``ACTION_LAYOUT``:
  learnt relative to the joint positions);
- success: the object within 5 cm of the goal at the end of the episode (5 s);
- the goal observation is the state the scripted expert ends in from the same seed
  (privileged, as for the other tasks); a goal moved mid-episode (``move_goal``) gets the
  state the expert ends in from that seed with the goal moved the same way at the same
  frame, played on a second environment, so that the arm and the object in it agree.

Its scripted expert is ``sims.gym.pusher_expert.PusherExpert``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from controllers import Arm, QPTracker, TrackerConfig, TrackingTarget
from sims.core.goal import Goal, GoalMemo
from sims.core.tracked_step import TrackedStep, TrackingStats
from sims.exceptions import InvalidActionError, SimConfigError
from sims.gym.pusher_expert import PusherExpert

TASK = "gym:Pusher-v5"
JOINTS = ("r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_upper_arm_roll_joint", "r_elbow_flex_joint",
          "r_forearm_roll_joint", "r_wrist_flex_joint", "r_wrist_roll_joint")  # fmt: skip
ACTUATORS = tuple(f"motor_{j}" for j in JOINTS)
TIP_SITE = "fingertip"
# Pusher's MJCF gives no velocity limits; the tracker needs some. 3 rad/s leaves the arm
# faster than the expert ever asks for while bounding what a learnt target can demand.
VELOCITY_LIMITS = np.full(7, 3.0)
# Decelerations [rad/s²] the tracker plans with near the joint ranges: what ±2 Nm can give,
# halved. The shoulder carries the whole arm (up to 0.95 kg m² about the pan axis over the
# demonstrations: 2.1 rad/s² at full torque); with the tracker's default 5 rad/s² its QP
# became infeasible near the pan joint's range and the fallback let the joint pass it.
BRAKING = (1.0, 1.5, 5.0, 5.0, 10.0, 10.0, 10.0)
FRAME_STEPS = 5  # physics steps (10 ms) per observation, as Pusher-v5's frame skip
EPISODE_FRAMES = 100  # 5 s, Pusher-v5's episode length
SUCCESS_RADIUS = 0.05  # [m] object to goal at the end of the episode
ACTION_LAYOUT = {"dim": 7, "relative_to": "joint_states", "relative_dims": 7}
VELOCITY_FRAMES = 3  # frames (0.15 s) the object's velocity is differenced over, as the expert's speed feedback


def object_velocity(xy: np.ndarray, frame_s: float) -> np.ndarray:
    """The object's velocity [m/s] at every frame of a trail of its positions ``xy`` (T, 2) [m],
    one per frame from an episode's first: the difference to ``VELOCITY_FRAMES`` frames before
    (to the first frame, early on), over their time; 0 at the first frame."""
    xy = np.asarray(xy, dtype=np.float64)
    k = np.arange(len(xy))
    ref = np.maximum(k - VELOCITY_FRAMES, 0)
    span = np.maximum(k - ref, 1)[:, None] * frame_s
    return (xy - xy[ref]) / span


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
            raise SimConfigError(
                f"Pusher is state-only here (no camera of its own); got image_size {image_size}, expected 0"
            )
        with tempfile.TemporaryDirectory() as tmp:
            xml = Path(tmp) / "pusher_odeplan.xml"
            xml.write_text(pusher_xml())
            env: Any = gym.make("Pusher-v5", xml_file=str(xml), frame_skip=1, max_episode_steps=None).unwrapped
        self.env = env
        self.model, self.data = env.model, env.data
        self.arm = Arm(self.model, JOINTS, ACTUATORS, VELOCITY_LIMITS, site=TIP_SITE)
        self.dt = float(self.model.opt.timestep)
        self.tracker = QPTracker(self.arm, TrackerConfig(dt=self.dt, kp=400.0, kd=40.0, braking=BRAKING))
        self.frame_rate = 1.0 / (self.dt * FRAME_STEPS)
        self.task = TASK
        self.image_size = 0
        self.instruction = "push the object to the goal (Gymnasium Pusher-v5)"
        self.goal: Goal | None = None
        self.frames = 0
        self.episode_return = 0.0
        self.tracked = TrackedStep(self.tracker)
        self.max_steps = EPISODE_FRAMES
        self.expert = PusherExpert(self.model, self.arm, frame_s=FRAME_STEPS * self.dt)
        self._goals = GoalMemo(self._expert_goal)  # a seed played again keeps its goal
        self._replay: PusherEnv | None = None  # plays the expert to a moved goal (``move_goal``)
        self._seed = 0
        self._trail: list[np.ndarray] = []  # the object's xy at the start of every frame so far
        self._obs = self.observe()

    @property
    def time(self) -> float:
        return self.frames * FRAME_STEPS * self.dt

    def reset(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start episode ``seed``; the first time, plays the scripted expert from it to find the goal."""
        self.goal = self._goals(seed)
        return self._start(seed), {"seed": seed}

    def start(self, seed: int) -> dict[str, np.ndarray]:
        """Episode ``seed``'s first observation, without the expert's run to its goal."""
        return self._start(seed)

    def _start(self, seed: int) -> dict[str, np.ndarray]:
        self.env.reset(seed=int(seed))
        self._seed = int(seed)
        self.tracked.reset()
        self.frames = 0
        self.episode_return = 0.0
        self._trail = []
        self._obs = self.observe()
        self.expert.reset(self._obs, seed)
        return self._obs

    def _expert_goal(self, seed: int, move: tuple[int, np.ndarray] | None = None) -> Goal:
        """The state the scripted expert ends in from ``seed``; ``move`` (frame, offset (2,) [m]):
        with the goal moved by ``offset`` at that frame."""
        obs = self._start(seed)
        for k in range(EPISODE_FRAMES):
            if move is not None and k == move[0]:
                self._slide("goal", move[1])
                obs = self._obs
            obs = self.step(self.expert.act(obs))[0]
        return Goal(None, obs, self.instruction)

    def observe(self) -> dict[str, np.ndarray]:
        d = self.data
        here = d.body("object").xpos[:2].copy()
        recent = self._trail[max(0, self.frames - VELOCITY_FRAMES) : self.frames]
        return {
            "joint_states": d.qpos[:7].copy(),
            "joint_vel": d.qvel[:7].copy(),
            "gripper_states": np.zeros(0),
            "ee_pos": d.site_xpos[self.arm.site_id].copy(),
            "object_state": np.concatenate([d.body("object").xpos, d.body("goal").xpos]),
            "object_vel": object_velocity(np.array([*recent, here]), FRAME_STEPS * self.dt)[-1],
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
        self._trail.append(self.data.body("object").xpos[:2].copy())  # where this frame starts (after any move)
        tracking = TrackingTarget(target)
        for _ in range(FRAME_STEPS):
            mujoco.mj_forward(self.model, self.data)
            cmd = self.tracked.command(self.data, tracking)
            reward = float(self.env.step(np.clip(cmd.torques, -self.arm.tau_max, self.arm.tau_max))[1])
        self.frames += 1
        self.episode_return += float(reward)  # Pusher's reward at the frame, as with frame skip 5
        truncated = self.frames >= EPISODE_FRAMES
        self._obs = self.observe()
        return self._obs, float(reward), False, truncated, {"success": self.object_to_goal() < SUCCESS_RADIUS}

    # --- what sims.core.frame_env.FrameLoop needs of an environment ------------------------------
    def expert_target(self) -> np.ndarray:
        """The scripted expert's joint targets at the current frame."""
        return self.expert.act(self._obs)

    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.arm.q_min.copy(), self.arm.q_max.copy()

    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return obs["joint_states"].copy()

    def target_error(self, target: np.ndarray, obs: dict[str, np.ndarray]) -> float:
        """Largest joint error [rad]."""
        return float(np.max(np.abs(target - obs["joint_states"])))

    def tracking(self) -> TrackingStats:
        """The tracker's QP statuses and joint-limit violations this episode."""
        return self.tracked.stats

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": TASK,
            "type": "gymnasium",
            "env_kwargs": {"task": TASK, "image_size": 0},
            "frame_rate": self.frame_rate,
            "physics_rate": 1.0 / self.dt,
            "action": "joint position targets (7) [rad], followed by the QP tracker at 100 Hz",
            "action_layout": ACTION_LAYOUT,
        }

    # --- what disturbances need ---------------------------------------------------
    def disturbable(self) -> set[str]:
        return {"object", "goal", "arm"}

    def _slide(self, body: str, offset: np.ndarray) -> None:
        """Move ``body`` (the object or the goal, each on two slide joints y, x) by ``offset`` (2,) [m]."""
        m, d = self.model, self.data
        for joint, delta in ((f"{body}_slidey", offset[1]), (f"{body}_slidex", offset[0])):
            j = m.joint(joint)
            lo, hi = m.jnt_range[j.id] if m.jnt_limited[j.id] else (-np.inf, np.inf)
            d.qpos[m.jnt_qposadr[j.id]] = np.clip(d.qpos[m.jnt_qposadr[j.id]] + delta, lo, hi)
            d.qvel[m.jnt_dofadr[j.id]] = 0.0
        mujoco.mj_forward(m, d)
        self._obs = self.observe()

    def displace_object(self, offset: np.ndarray) -> bool:
        self._slide("obj", offset)
        return True

    def move_goal(self, offset: np.ndarray) -> Goal | None:
        """Move the goal by ``offset`` (2,) [m] now; the new goal observation is where the
        scripted expert ends from this episode's seed with the goal moved the same way at the
        same frame, as the first one is where it ends with the goal left in place."""
        self._slide("goal", offset)
        if self.goal is None:
            return None
        self.goal = self._replayer()._expert_goal(self._seed, (self.frames, np.asarray(offset)))
        return self.goal

    def _replayer(self) -> PusherEnv:
        """A second environment for the expert's runs, so that this one's episode goes on untouched."""
        if self._replay is None:
            self._replay = PusherEnv()
        return self._replay

    def shove_body(self) -> int:
        return int(self.model.body("tips_arm").id)

    def close(self) -> None:
        if self._replay is not None:
            self._replay.close()
        self.env.close()
