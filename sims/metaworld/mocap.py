"""Meta-World tasks behind the project's observation layout: ``metaworld:<task>-v3``.

Any Meta-World v3 task (its Sawyer arm, its scripted expert, its own success test)
becomes an environment odeplan can record, train on and plan in, without forking
Meta-World:

- observations: ``joint_states`` (the Sawyer's 7 joint positions right_j0…6, passive
  under the mocap weld but real), ``gripper_states`` (the two finger joints),
  ``ee_pos`` (the hand's position, what the mocap moves), ``object_state`` (Meta-World's
  object positions and orientations and its goal position) and, when ``image_size``
  > 0, ``agentview_rgb`` from the 'corner' camera (rotated by 180°: Meta-World's corner
  camera is mounted upside down), rendered with shadows and reflections off;
- targets (the action): the hand's position target [m] and the gripper command in
  [−1, 1] (−1 open, 1 closed). The position target is where the hand should be
  ``TARGET_STEPS`` control steps (0.125 s) from now at the commanded speed; it is turned
  into Meta-World's own mocap action ``(target − hand) / (action_scale · TARGET_STEPS)``
  clipped to [−1, 1] — way (a) of driving the arm. The scripted expert's actions are
  recorded in the same form, so the inverse-dynamics head learns hand targets relative to
  the hand (``ACTION_LAYOUT``). Aiming 0.125 s ahead rather than one step keeps a
  millimetre of error in a learnt target from becoming a large velocity command (with a
  one-step target, 5 mm of error was half the hand's top speed);
- seeds: episode ``seed`` draws the object and goal positions from Meta-World's own
  random reset space with that seed (reproducible);
- the scripted expert: Meta-World's own policy for the task, except where
  ``sims.metaworld.experts`` gives one that a learnt policy's states do not defeat
  (door-open-v3);
- the goal observation is the state (and frame) the scripted expert reaches from the
  same seed, a few steps after Meta-World reports success — privileged, as the goal
  images of the project's own tasks are.

Needs the optional extra: ``pip install -e ".[metaworld]"``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from sims.core.goal import Goal, GoalMemo
from sims.core.render import Renderer
from sims.core.tracked_step import TrackingStats
from sims.exceptions import InvalidActionError, MissingDependencyError, UnknownTaskError
from sims.metaworld.experts import expert_for

PREFIX = "metaworld:"
CAMERA = "corner"
ACTION_LAYOUT = {"dim": 4, "relative_to": "ee_pos", "relative_dims": 3}
TARGET_STEPS = 10  # the position target leads the hand by this many control steps
GOAL_SETTLE_STEPS = 5  # steps the expert keeps acting after success before the goal is taken
MAX_STEPS = 500  # Meta-World's own episode length (6.25 s at 80 Hz)


def _environments() -> dict[str, Any]:
    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    except ImportError as e:
        raise MissingDependencyError(
            'Meta-World tasks need the metaworld package: pip install -e ".[metaworld]"'
        ) from e
    return dict(ALL_V3_ENVIRONMENTS)


def task_names() -> list[str]:
    """Every Meta-World v3 task, as ``metaworld:<name>``."""
    return [PREFIX + name for name in _environments()]


def metaworld_name(task: str) -> str:
    """The Meta-World name of ``metaworld:<name>``; a clear error for an unknown one."""
    name = task.removeprefix(PREFIX)
    known = _environments()
    if name not in known:
        close = [k for k in known if name.split("-")[0] in k][:5]
        hint = f" (did you mean {', '.join(PREFIX + k for k in close)}?)" if close else ""
        raise UnknownTaskError(
            f"unknown Meta-World task {task!r}{hint}; there are {len(known)} tasks, e.g. metaworld:push-v3"
        )
    return name


class MetaWorldEnv:
    """One Meta-World task; ``reset(seed)`` → observation dict, ``step(target)``; ``goal`` after reset."""

    def __init__(self, task: str, image_size: int = 64, max_steps: int = MAX_STEPS) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        self.name = metaworld_name(task)
        self.task = PREFIX + self.name
        self.env = _environments()[self.name]()
        self.env._partially_observable = False  # the goal position is part of the observation
        self.env.__dict__.pop("sawyer_observation_space", None)  # its bounds (cached) clip the goal otherwise
        self.env._set_task_called = True
        self.env.max_path_length = max_steps
        self.max_steps = max_steps
        self.policy = expert_for(self.name, ENV_POLICY_MAP[self.name]())  # type: ignore[abstract]
        self.image_size = image_size
        self.renderer = Renderer(self.env.model, image_size, CAMERA) if image_size else None
        self.dt = float(self.env.dt)  # 5 physics steps of 2.5 ms
        self.frame_rate = 1.0 / self.dt
        self.instruction = f"{self.name.removesuffix('-v3').replace('-', ' ')} (Meta-World)"
        self.goal: Goal | None = None
        self._goals = GoalMemo(self._expert_goal)  # a seed played again keeps its goal
        self.steps = 0
        self._raw = np.zeros(39)

    @property
    def time(self) -> float:
        return self.steps * self.dt

    @property
    def model(self) -> Any:
        return self.env.model

    @property
    def data(self) -> Any:
        return self.env.data

    # --- episodes -----------------------------------------------------------------
    def _reset_raw(self, seed: int) -> np.ndarray:
        env = self.env
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.seed(int(seed))
        raw, _ = env.reset()
        env._freeze_rand_vec = True
        self.steps = 0
        self._raw = np.asarray(raw, dtype=np.float64)
        return self._raw

    def reset(self, seed: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start episode ``seed``; the first time, runs the scripted expert from it to find the goal."""
        with self._quiet():
            self.goal = self._goals(seed)
            self._reset_raw(seed)
        return self.observe(), {"seed": seed}

    def start(self, seed: int) -> dict[str, np.ndarray]:
        """Episode ``seed``'s first observation, without the expert's run to its goal."""
        with self._quiet():
            self._reset_raw(seed)
        return self.observe()

    def _expert_goal(self, seed: int) -> Goal:
        self._reset_raw(seed)
        settle: int | None = None  # steps left once Meta-World reports success
        for _ in range(self.max_steps - 1):
            success, truncated = self._expert_step()
            if settle is None and success:
                settle = GOAL_SETTLE_STEPS
            elif settle is not None:
                settle -= 1
            if settle == 0 or truncated:
                break
        obs = self.observe()
        image = obs.pop("agentview_rgb", None)
        return Goal(image, obs, self.instruction)

    def _expert_step(self) -> tuple[bool, bool]:
        """One step of the scripted expert, its action sent as it is: (success, truncated)."""
        raw, _, _, truncated, info = self.env.step(self.policy.get_action(self._raw.copy()))
        self.steps += 1
        self._raw = np.asarray(raw, dtype=np.float64)
        return bool(info["success"]), bool(truncated)

    def step(self, target: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Follow ``target`` (hand position [m], gripper command) for one step of 12.5 ms.

        terminated: Meta-World's success test; truncated: its episode length reached."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (4,) or not np.all(np.isfinite(target)):
            raise InvalidActionError(f"a Meta-World target is 4 finite values (hand xyz [m], gripper), got {target}")
        with self._quiet():
            raw, reward, _, truncated, info = self.env.step(self.action(target).astype(np.float32))
        self.steps += 1
        self._raw = np.asarray(raw, dtype=np.float64)
        return self.observe(), float(reward), bool(info["success"]), bool(truncated), dict(info)

    def action(self, target: np.ndarray) -> np.ndarray:
        """Meta-World's mocap action (4,) in [−1, 1] that moves the hand toward ``target``."""
        delta = (target[:3] - self._raw[:3]) / (self.env.action_scale * TARGET_STEPS)
        return np.clip(np.concatenate([delta, target[3:4]]), -1.0, 1.0)

    def expert_target(self) -> np.ndarray:
        """The scripted expert's action at the current state, as a target (the recorded form)."""
        with self._quiet():
            a = np.clip(self.policy.get_action(self._raw.copy()), -1.0, 1.0)
        return np.concatenate([self._raw[:3] + a[:3] * self.env.action_scale * TARGET_STEPS, a[3:4]])

    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Meta-World's mocap box for the hand, and the gripper command's [−1, 1]."""
        return np.concatenate([self.env.mocap_low, [-1.0]]), np.concatenate([self.env.mocap_high, [1.0]])

    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs["ee_pos"], [-1.0]])  # the hand where it is, gripper open

    def target_error(self, target: np.ndarray, obs: dict[str, np.ndarray]) -> float:
        """Distance [m] from the hand to its target."""
        return float(np.linalg.norm(target[:3] - obs["ee_pos"]))

    def tracking(self) -> TrackingStats:
        return TrackingStats()  # the mocap moves the hand; no tracker of the project's runs

    def env_args(self) -> dict[str, Any]:
        return {
            "env_name": self.task,
            "type": "metaworld",
            "env_kwargs": {"task": self.task, "image_size": self.image_size},
            "frame_rate": self.frame_rate,
            "action": "hand position target [m] (3) and gripper command in [-1, 1], sent as Meta-World's mocap action",
            "action_layout": ACTION_LAYOUT,
        }

    def observe(self) -> dict[str, np.ndarray]:
        raw, qpos = self._raw, self.env.data.qpos
        obs = {
            "joint_states": qpos[:7].astype(np.float64).copy(),
            "gripper_states": qpos[7:9].astype(np.float64).copy(),
            "ee_pos": raw[:3].copy(),
            "object_state": np.concatenate([raw[3:18], raw[36:39]]),  # gripper gap, objects, goal
        }
        if self.renderer is not None:
            obs["agentview_rgb"] = self.renderer(self.env.data)[::-1, ::-1].copy()
        return obs

    def disturbable(self) -> set[str]:
        return {"arm"}  # no object displacement or goal change on Meta-World here

    def shove_body(self) -> int:
        return int(self.env.model.body("hand").id)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()

    @staticmethod
    @contextmanager
    def _quiet() -> Iterator[None]:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Meta-World's observation-space and gain warnings, every step
            yield
