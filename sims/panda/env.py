"""The torque-level gymnasium environment of a Panda task.

``PandaEnv.step`` takes the 7 joint torques [Nm] and the gripper force [N] and
advances one control period (one 2 ms physics step at 500 Hz), so any
controller can drive it; ``sims.panda.tracking.TargetTracking`` wraps it to take
proprioceptive targets at frame rate. Physics accessors (``begin_control_step``,
``end_control_step``, ``observe``) are public so a wrapper can run its own
controller between physics steps without building an observation each time.

Observations (a dict): ``agentview_rgb`` (H, W, 3) uint8 (left out when
``image_size`` is 0), ``joint_states`` (7,) [rad], ``joint_vel`` (7,) [rad/s],
``gripper_states`` (2,) finger positions [m], ``ee_pos`` (3,) [m], ``ee_ori`` (4,)
quaternion (w, x, y, z), ``object_state`` (task-specific, privileged).
Each episode's goal (an image, the observation at the goal, the instruction)
is ``env.goal`` after ``reset``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from controllers import PoseTarget
from sims.core.goal import Goal
from sims.core.render import Renderer
from sims.exceptions import InvalidActionError, SimConfigError
from sims.panda import scene
from sims.panda.robot import HOME, down_with_yaw, panda_arm, panda_ik
from sims.panda.tasks import Task, make_task

INIT_NOISE = 0.05  # [rad] uniform noise on the start posture


class PandaEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """A Panda task driven by joint torques; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # noqa: RUF012 (gymnasium's convention)

    def __init__(
        self,
        task: str | Task = "push",
        image_size: int = 64,
        render_mode: str | None = None,
        episode_seconds: float | None = None,
        camera: str = scene.CAMERA,
    ) -> None:
        self.task = make_task(task) if isinstance(task, str) else task
        if image_size < 0 or (0 < image_size < 16) or image_size > 1024:
            raise SimConfigError(f"image_size must be 0 (no image) or in [16, 1024], got {image_size}")
        if render_mode not in (None, "rgb_array"):
            raise SimConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.episode_seconds = float(episode_seconds or self.task.episode_seconds)
        self.model = scene.build_model(self.task.name, self.task.objects_xml(), max(self.image_size, 256))
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self.arm = panda_arm(self.model)
        self._site = self.model.site(scene.GRIP_SITE).id
        self._camera = camera
        self._renderer: Renderer | None = None
        self._view: Renderer | None = None
        self._ik = panda_ik(self.arm, dt=0.2)
        self.goal: Goal | None = None
        self._ctrl_limit = np.concatenate([self.arm.tau_max, [self.arm.gripper_force]])
        self.action_space = gym.spaces.Box(-self._ctrl_limit, self._ctrl_limit, dtype=np.float64)
        spaces: dict[str, gym.spaces.Space[Any]] = {}
        if self.image_size:
            spaces["agentview_rgb"] = gym.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        inf = np.inf
        spaces.update(
            joint_states=gym.spaces.Box(-inf, inf, (7,), np.float64),
            joint_vel=gym.spaces.Box(-inf, inf, (7,), np.float64),
            gripper_states=gym.spaces.Box(-inf, inf, (2,), np.float64),
            ee_pos=gym.spaces.Box(-inf, inf, (3,), np.float64),
            ee_ori=gym.spaces.Box(-inf, inf, (4,), np.float64),
            object_state=gym.spaces.Box(-inf, inf, (self.task.object_state_dim,), np.float64),
        )
        self.observation_space = gym.spaces.Dict(spaces)  # type: ignore[assignment]

    # --- physics accessors -------------------------------------------------
    def begin_control_step(self) -> None:
        """Compute the state-dependent quantities (mass matrix, bias forces) of this instant."""
        mujoco.mj_step1(self.model, self.data)

    def end_control_step(self, ctrl: np.ndarray) -> None:
        """Apply ``ctrl`` (8,) and integrate one physics step."""
        self.data.ctrl[:] = ctrl
        mujoco.mj_step2(self.model, self.data)

    def observe(self, data: mujoco.MjData | None = None) -> dict[str, np.ndarray]:
        data = self.data if data is None else data
        mujoco.mj_forward(self.model, data)
        arm = self.arm
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site_xmat[self._site])
        obs: dict[str, np.ndarray] = {}
        if self.image_size:
            obs["agentview_rgb"] = self._camera_frame(data)
        obs.update(
            joint_states=data.qpos[arm.qpos_idx].copy(),
            joint_vel=data.qvel[arm.dof_idx].copy(),
            gripper_states=data.qpos[arm.gripper_qpos_idx].copy(),
            ee_pos=data.site_xpos[self._site].copy(),
            ee_ori=quat,
            object_state=self.task.object_state(self.model, data).astype(np.float64),
        )
        return obs

    def _camera_frame(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            self._renderer = Renderer(self.model, self.image_size, self._camera)
        return self._renderer(data)

    @property
    def camera(self) -> str:
        """The name of the camera the observed frames come from."""
        return self._camera

    @property
    def time(self) -> float:
        return float(self.data.time)

    def evaluate(self) -> tuple[float, bool, bool, dict[str, Any]]:
        """(reward, terminated, truncated, info) of the current state: a sparse reward of 1
        on success, which ends the episode; the time limit truncates it."""
        success = self.task.success(self.model, self.data)
        truncated = self.time >= self.episode_seconds - 1e-9
        return float(success), success, bool(truncated and not success), {"success": success, "time": self.time}

    # --- gymnasium API ------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        rng = self.np_random
        d.qpos[self.arm.qpos_idx] = HOME + rng.uniform(-INIT_NOISE, INIT_NOISE, 7)
        d.qpos[self.arm.gripper_qpos_idx] = 0.04
        self.task.reset(m, d, rng)
        mujoco.mj_forward(m, d)
        self.goal = self._make_goal()
        return self.observe(), {"instruction": self.task.instruction, "success": False, "time": 0.0}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        ctrl = np.asarray(action, dtype=np.float64)
        if ctrl.shape != (8,) or not np.all(np.isfinite(ctrl)):
            raise InvalidActionError(
                f"action must be 8 finite values (7 torques [Nm], gripper force [N]), got {action!r}"
            )
        ctrl = np.clip(ctrl, -self._ctrl_limit, self._ctrl_limit)
        self.begin_control_step()
        self.end_control_step(ctrl)
        obs = self.observe()
        reward, terminated, truncated, info = self.evaluate()
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._view is None:
            self._view = Renderer(self.model, 256, scene.OVERVIEW)
        return self._view(self.data)

    def close(self) -> None:
        for r in (self._renderer, self._view):
            if r is not None:
                r.close()
        self._renderer = self._view = None

    # --- goals --------------------------------------------------------------
    def refresh_goal(self) -> Goal:
        """The goal made anew from the current state (after the goal itself moved)."""
        self.goal = self._make_goal()
        return self.goal

    def _make_goal(self) -> Goal:
        """Objects in their goal configuration, the arm posed there by IK; rendered."""
        goal = mujoco.MjData(self.model)
        goal.qpos[:] = self.data.qpos
        goal.mocap_pos[:] = self.data.mocap_pos
        mujoco.mj_forward(self.model, goal)
        pose = self.task.apply_goal(self.model, goal)
        target = PoseTarget(pose.position, down_with_yaw(pose.yaw))
        q = HOME.copy()
        self._ik.reset()  # the goal depends on this episode alone, not on the goals before it
        for _ in range(60):
            result = self._ik.solve(q, target, posture=HOME)
            q = result.q
            if result.position_error < 1e-3 and result.orientation_error < 1e-2:
                break
        goal.qpos[self.arm.qpos_idx] = q
        goal.qpos[self.arm.gripper_qpos_idx] = pose.opening / 2
        goal.qvel[:] = 0
        state = self.observe(goal)
        image = state.pop("agentview_rgb", None)
        return Goal(image, state, self.task.instruction)
