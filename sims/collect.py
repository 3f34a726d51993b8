"""Rolling out a policy in a tracked Panda task, and recording demonstrations."""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims import scene
from sims.env import PandaEnv
from sims.experts import make_expert
from sims.external import is_external
from sims.recorder import Episode, EpisodeWriter
from sims.tracking import TargetTracking

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]


@dataclasses.dataclass
class Rollout:
    """A finished episode and what the control loop saw along it."""

    episode: Episode
    frames: list[np.ndarray]
    qp_status: Counter[str]
    limit_violations: int
    faults: int
    tracking_error: float  # [rad] mean over frames of the largest joint error
    solve_us: list[float]


class EpisodeBuffer:
    """The rows of one episode as it is played: ``step`` before each action is applied,
    ``outcome`` after it, ``finish`` with the terminal observation (recorded too, holding
    the last action, so the file shows the state the episode ended in)."""

    def __init__(self, obs: dict[str, np.ndarray]) -> None:
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in obs}
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.dones: list[bool] = []
        self.times: list[float] = []
        self.states: list[np.ndarray] = []

    def step(self, obs: dict[str, np.ndarray], time: float, state: np.ndarray, action: np.ndarray) -> None:
        for k, v in obs.items():
            self.rows[k].append(v)
        self.times.append(time)
        self.states.append(state)
        self.actions.append(action)

    def outcome(self, reward: float, done: bool) -> None:
        self.rewards.append(reward)
        self.dones.append(done)

    def finish(
        self, obs: dict[str, np.ndarray], time: float, state: np.ndarray, goal: Any, seed: int, success: bool
    ) -> Episode:
        """The Episode; ``goal`` is a ``sims.env.Goal`` (its state and image become the goal
        observation) or None."""
        self.step(obs, time, state, self.actions[-1])
        self.outcome(self.rewards[-1], True)
        goal_obs = dict(goal.state) if goal is not None else {}
        if goal is not None and goal.image is not None:
            goal_obs["agentview_rgb"] = goal.image
        return Episode(
            obs={k: np.stack(v) for k, v in self.rows.items()},
            actions=np.stack(self.actions),
            rewards=np.asarray(self.rewards, dtype=np.float64),
            dones=np.asarray(self.dones, dtype=np.uint8),
            timestamps=np.asarray(self.times, dtype=np.float64),
            states=np.stack(self.states),
            goal=goal_obs,
            seed=seed,
            success=bool(success),
        )


def rollout(env: TargetTracking, seed: int, policy: Policy | None = None, keep_frames: bool = False) -> Rollout:
    """One episode from ``seed``: the scripted expert drives unless ``policy`` is given.

    The terminal observation is recorded too (holding the last action), so the
    file shows the state the episode ended in."""
    base: PandaEnv = env.base
    obs, _ = env.reset(seed=seed)
    act: Policy
    if policy is None:
        expert = make_expert(base, env.frame_rate)
        expert.reset(obs)
        act = expert.act
    else:
        act = policy
    goal = base.goal
    buffer = EpisodeBuffer(obs)
    statuses: Counter[str] = Counter()
    violations = faults = 0
    errors: list[float] = []
    solve_us: list[float] = []
    frames: list[np.ndarray] = []
    info: dict[str, Any] = {"success": False}
    while True:
        action = np.asarray(act(obs), dtype=np.float64)
        if keep_frames:
            _keep_frame(frames, base, obs)
        buffer.step(obs, base.time, np.concatenate([base.data.qpos, base.data.qvel]), action)
        obs, reward, terminated, truncated, info = env.step(action)
        buffer.outcome(float(reward), bool(terminated))
        statuses.update(info["qp_status"])
        violations += info["limit_violations"]
        faults += info["fault"] is not None
        errors.append(info["tracking_error"])
        solve_us.extend(env.stats.solve_us)
        if terminated or truncated:
            break
    if keep_frames:
        _keep_frame(frames, base, obs)
    state = np.concatenate([base.data.qpos, base.data.qvel])
    episode = buffer.finish(obs, base.time, state, goal, seed, bool(info["success"]))
    return Rollout(
        episode, frames, statuses, violations, faults, float(np.nanmean(errors)) if errors else 0.0, solve_us
    )


def _keep_frame(frames: list[np.ndarray], base: PandaEnv, obs: dict[str, np.ndarray]) -> None:
    """The viewer's frame when the environment renders, else the camera observation."""
    frame = base.render() if base.render_mode == "rgb_array" else obs.get("agentview_rgb")
    if frame is not None:
        frames.append(frame)


def env_args(task: str, image_size: int, frame_rate: float) -> dict[str, Any]:
    return {
        "env_name": task,
        "type": "odeplan",
        "env_kwargs": {"task": task, "image_size": image_size},
        "frame_rate": frame_rate,
        "physics_rate": 1.0 / scene.PHYSICS_DT,
        "action": "joint position targets (7) [rad] and gripper opening [m], followed by the QP tracker",
    }


def collect(
    task: str,
    episodes: int,
    out: str | Path,
    image_size: int = 64,
    frame_rate: float = 20.0,
    seed: int = 0,
    keep_failures: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    target_noise: float = 0.0,
) -> dict[str, Any]:
    """Record ``episodes`` expert demonstrations into ``out`` (resumes a partial file).

    Attempt j uses seed ``seed + j``; failed attempts are skipped unless
    ``keep_failures``. Returns a summary (episodes in the file, attempts, successes).
    ``target_noise`` (benchmark tasks only): see ``sims.external.rollout``."""
    if is_external(task):  # a benchmark's own environment, recorded at its own control rate
        from sims import external

        return external.collect(task, episodes, out, image_size, seed, keep_failures, max_attempts, progress,
                                target_noise)  # fmt: skip
    if target_noise:
        raise ValueError(f"target_noise is for the benchmark tasks (metaworld:…, gym:…); {task!r} records without")
    env = TargetTracking(PandaEnv(task, image_size=image_size), frame_rate=frame_rate)
    writer = EpisodeWriter(
        out,
        env_args(env.base.task.name, image_size, env.frame_rate),
        {"language_instruction": env.base.task.instruction, "task": env.base.task.name},
    )
    try:
        return record_demos(lambda k: rollout(env, k).episode, writer, episodes, seed, keep_failures, max_attempts,
                            progress, f"collect {task}")  # fmt: skip
    finally:
        env.close()


def record_demos(
    play: Callable[[int], Episode], writer: EpisodeWriter, episodes: int, seed: int, keep_failures: bool,
    max_attempts: int | None, progress: bool, desc: str,
) -> dict[str, Any]:  # fmt: skip
    """Play episodes from seed ``seed`` on (after those ``writer`` already holds) until it holds
    ``episodes``; failed ones are skipped unless ``keep_failures``. The writer is closed."""
    attempts = successes = 0
    next_seed = max([seed - 1, *writer.seeds]) + 1
    limit = max_attempts if max_attempts is not None else 3 * episodes + 10
    bar = tqdm(total=episodes, initial=min(writer.count, episodes), desc=desc, disable=not progress)
    try:
        while writer.count < episodes and attempts < limit:
            episode = play(next_seed)
            attempts += 1
            next_seed += 1
            successes += episode.success
            if episode.success or keep_failures:
                writer.add(episode)
                bar.update(1)
            bar.set_postfix(success=f"{successes}/{attempts}")
    finally:
        bar.close()
        total = writer.close()
    return {"episodes": total, "attempts": attempts, "successes": successes, "path": str(writer.path)}
