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
  positions);
- targets (the action): 7 joint positions [rad] for the tracker (``ACTION_LAYOUT``:
  learnt relative to the joint positions);
- success: the object within 5 cm of the goal at the end of the episode (5 s);
- the goal observation is the state the scripted expert ends in from the same seed
  (privileged, as for the other tasks).

The scripted expert (``PusherExpert``) reads the object and goal positions. Pusher's
hand is a fork: a bar across the wrist and two prongs forward, the only parts that
touch the object. The expert puts the object in the corner between the bar and one
prong, turned 45° so that the two walls push it along the line to the goal (a single
wall, frictionless as every contact here is, lets the object slide off it), and pushes
it there a fixed depth into the contact. Depth matters: the object is nearly massless
and its contacts are soft, so it moves at a speed set by how far the fork presses into
it (about 6–8 cm/s at 3.5 cm), and a fork pushed faster passes through it.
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
# Decelerations [rad/s²] the tracker plans with near the joint ranges: what ±2 Nm can give,
# halved. The shoulder carries the whole arm (up to 0.95 kg m² about the pan axis over the
# demonstrations: 2.1 rad/s² at full torque); with the tracker's default 5 rad/s² its QP
# became infeasible near the pan joint's range and the fallback let the joint pass it.
BRAKING = (1.0, 1.5, 5.0, 5.0, 10.0, 10.0, 10.0)
FRAME_STEPS = 5  # physics steps (10 ms) per observation, as Pusher-v5's frame skip
EPISODE_FRAMES = 100  # 5 s, Pusher-v5's episode length
SUCCESS_RADIUS = 0.05  # [m] object to goal at the end of the episode
ACTION_LAYOUT = {"dim": 7, "relative_to": "joint_states", "relative_dims": 7}


# The scripted expert (privileged: it reads the object and goal positions).
FORK_BODY = "r_wrist_roll_link"  # carries the bar (along its y axis) and the prongs (along x)
PUSH_DEPTH = 0.035  # [m] how far the fork presses into the object while pushing
APPROACH_GAP = 0.01  # [m] clearance to the object while the fork comes down beside it
LIFT = 0.12  # [m] the fork comes down from this far above its pushing pose
TRANSIT_FRAMES, DESCEND_FRAMES = 8, 5  # frames to swing over the object, to come down
HOLD_RADIUS = 0.03  # [m] the fork stops pressing once the object is this close to the goal
MAX_TILT = 0.5  # [rad] pitch and roll of the fork allowed before the IK is penalised
CORNERS = (1, -1)  # which prong (local y = ±offset) the object sits against


def _turn(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class PusherExpert:
    """Pushes the object to the goal with the corner of the fork; joint targets by IK.

    Phases: swing (joint-space interpolation, 0.4 s) to a pose ``LIFT`` above the pushing
    pose, come down beside the object, then push: every frame the fork is posed so that
    the object sits in its corner ``PUSH_DEPTH`` deep, the corner's bisector along the
    line from the object to the goal; within ``HOLD_RADIUS`` of the goal it only touches.
    The pose is solved by bounded least squares on the joint positions (position of the
    fork, the yaw of its prongs; pitch and roll up to ``MAX_TILT`` are free), warm-started
    from the last solution so that the arm stays on one IK branch; at reset the corner
    (of the two) whose pose the arm reaches best is chosen from a few random starts."""

    def __init__(self, model: mujoco.MjModel, arm: Arm) -> None:
        self.model = model
        self.data = mujoco.MjData(model)  # scratch data for forward kinematics
        self.body = model.body(FORK_BODY).id
        self.qpos_idx = arm.qpos_idx
        self.lo, self.hi = arm.q_min + 0.02, arm.q_max - 0.02
        fork = [g for g in range(model.ngeom) if model.geom_bodyid[g] == self.body and model.geom_contype[g]]
        self.bar_radius = float(model.geom_size[fork[0], 0])
        self.prong_offset = float(max(abs(model.geom_pos[g, 1]) for g in fork))
        obj = next(g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body("object").id)
        self.object_radius = float(model.geom_size[obj, 0])
        self.reset_state(np.zeros(7), 0)

    def reset_state(self, q: np.ndarray, corner: int) -> None:
        self.q_start, self.q, self.q_above = q.copy(), q.copy(), q.copy()
        self.corner, self.phase, self.k, self.ik_cost = corner, "swing", 0, 0.0

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and rotation matrix of the fork at joint positions ``q``."""
        self.data.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self.body].copy(), self.data.xmat[self.body].reshape(3, 3).copy()

    def _residual(self, q: np.ndarray, xy: np.ndarray, axis: np.ndarray, height: float, lift: float) -> np.ndarray:
        x, rot = self.forward(q)
        # The bar at the object's mid-height, lower when the prongs tilt up and higher when
        # they tilt down, so that neither the prong tips reach the table nor the bar rides over.
        z = height + float(np.clip(-0.05 * rot[2, 0], -0.02, 0.02)) + lift
        prongs = rot[:, 0]
        return np.concatenate([
            10.0 * (x - [xy[0], xy[1], z]),
            [3.0 * (prongs[0] * axis[1] - prongs[1] * axis[0]), 3.0 * min(0.0, prongs[:2] @ axis)],
            [3.0 * max(0.0, abs(rot[2, 0]) - MAX_TILT), 3.0 * max(0.0, abs(rot[2, 1]) - MAX_TILT)],
            [0.1 * rot[2, 0], 0.1 * rot[2, 1]],
        ])  # fmt: skip

    def solve(self, xy: np.ndarray, axis: np.ndarray, height: float, lift: float = 0.0,
              starts: list[np.ndarray] | None = None) -> tuple[np.ndarray, float]:  # fmt: skip
        """Joint positions that put the fork at (``xy``, the bar's height), prongs along ``axis``."""
        from scipy.optimize import least_squares

        best = None
        for start in starts or [self.q]:
            r = least_squares(self._residual, np.clip(start, self.lo, self.hi), bounds=(self.lo, self.hi),
                              args=(xy, axis, height, lift), max_nfev=200)  # fmt: skip
            if best is None or r.cost < best.cost:
                best = r
        assert best is not None
        return best.x, float(best.cost)

    def pose(
        self, obs: dict[str, np.ndarray], depth: float, corner: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(fork position xy, prong direction) with the object ``depth`` into the corner."""
        obj, goal = obs["object_state"][:2], obs["object_state"][3:5]
        line = goal - obj
        u = line / max(float(np.linalg.norm(line)), 1e-9)
        side = self.corner if corner is None else corner
        prongs = _turn(u, side * np.pi / 4)  # the corner's bisector along u
        reach = self.object_radius + self.bar_radius - depth
        lateral = side * (self.prong_offset - reach)
        return obj - reach * prongs - lateral * _turn(prongs, np.pi / 2), prongs

    def reset(self, obs: dict[str, np.ndarray], seed: int) -> None:
        rng = np.random.default_rng(seed)
        q = obs["joint_states"]
        height = float(obs["object_state"][2])
        starts = [q] + [rng.uniform(self.lo, self.hi) for _ in range(8)]
        options = []
        for corner in CORNERS:
            xy, axis = self.pose(obs, -APPROACH_GAP, corner)
            q_push, cost = self.solve(xy, axis, height, starts=starts)
            options.append((cost, corner, q_push, xy, axis))
        cost, corner, q_push, xy, axis = min(options, key=lambda o: o[0])
        self.reset_state(q, corner)
        self.ik_cost = cost
        self.q_above = self.solve(xy, axis, height, LIFT, starts=[q_push])[0]

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint targets for this frame."""
        height = float(obs["object_state"][2])
        self.k += 1
        if self.phase == "swing":
            w = min(1.0, self.k / TRANSIT_FRAMES)
            self.q = (1 - w) * self.q_start + w * self.q_above
            if w >= 1 and np.linalg.norm(obs["joint_states"] - self.q_above) < 0.1:
                self.phase, self.k = "descend", 0
            return self.q.copy()
        if self.phase == "descend":
            lift = max(0.0, LIFT * (1 - self.k / DESCEND_FRAMES))
            self.q = self.solve(*self.pose(obs, -APPROACH_GAP), height, lift)[0]
            if lift == 0:
                self.phase = "push"
            return self.q.copy()
        near = np.linalg.norm(obs["object_state"][3:5] - obs["object_state"][:2]) < HOLD_RADIUS
        self.phase = "hold" if near else "push"
        self.q = self.solve(*self.pose(obs, -0.005 if near else PUSH_DEPTH), height)[0]
        return self.q.copy()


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
        self.tracker = QPTracker(self.arm, TrackerConfig(dt=self.dt, kp=400.0, kd=40.0, braking=BRAKING))
        self.frame_rate = 1.0 / (self.dt * FRAME_STEPS)
        self.task = TASK
        self.image_size = 0
        self.instruction = "push the object to the goal (Gymnasium Pusher-v5)"
        self.goal: Goal | None = None
        self.frames = 0
        self.episode_return = 0.0
        self.qp_status: Counter[str] = Counter()
        self.limit_violations = 0
        self.expert = PusherExpert(self.model, self.arm)
        self._obs = self.observe()

    @property
    def time(self) -> float:
        return self.frames * FRAME_STEPS * self.dt

    def reset(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start episode ``seed``; first plays the scripted expert from it to find the goal."""
        self.goal = self._expert_goal(seed)
        return self._start(seed), {"seed": seed}

    def _start(self, seed: int) -> dict[str, np.ndarray]:
        self.env.reset(seed=int(seed))
        self.tracker.reset()
        self.frames = 0
        self.episode_return = 0.0
        self.qp_status = Counter()
        self.limit_violations = 0
        self._obs = self.observe()
        self.expert.reset(self._obs, seed)
        return self._obs

    def _expert_goal(self, seed: int) -> Goal:
        obs = self._start(seed)
        for _ in range(EPISODE_FRAMES):
            obs = self.step(self.expert.act(obs))[0]
        return Goal(None, obs, self.instruction)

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
            self.limit_violations += int(np.any(state.q < lo) or np.any(state.q > hi))
            reward = float(self.env.step(np.clip(cmd.torques, -self.arm.tau_max, self.arm.tau_max))[1])
        self.frames += 1
        self.episode_return += float(reward)  # Pusher's reward at the frame, as with frame skip 5
        truncated = self.frames >= EPISODE_FRAMES
        self._obs = self.observe()
        return self._obs, float(reward), False, truncated, {"success": self.object_to_goal() < SUCCESS_RADIUS}

    # --- what sims.external needs of an environment ------------------------------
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

    def tracker_report(self) -> tuple[Counter[str], int]:
        """The tracker's QP statuses and joint-limit violations this episode."""
        return Counter(self.qp_status), self.limit_violations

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

    def close(self) -> None:
        self.env.close()
