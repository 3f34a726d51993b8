"""Benchmarks the project did not write, behind one interface: Meta-World (its mocap, or its
Sawyer torque-driven by the QP tracker) and Gymnasium's Pusher.

An environment here (``sims.metaworld.MetaWorldEnv``, ``sims.pusher.PusherEnv``) keeps its
own control, expert and success test; this module records its expert, drives it in
closed loop with the project's drivers and reports the same summary as the Panda tasks.
What it needs of an environment:

- ``reset(seed)`` → (observation, info), after which ``goal`` is set; ``step(target)`` →
  (observation, reward, terminated, truncated, info with ``success``);
- ``expert_target()``: the scripted expert's target at the current step;
- ``target_bounds()``, ``hold_target(obs)`` (the safe target: stay where you are),
  ``target_error(target, obs)``, ``tracker_report()`` (QP statuses, limit violations);
- ``env_args()`` (with the ``action_layout`` of its targets), ``task``, ``instruction``,
  ``frame_rate``, ``time``, ``data`` (MuJoCo's), ``image_size``, ``close()``.

An episode ends when the environment terminates (Meta-World's success) or at its length;
success is the environment's own test at that step.
"""

from __future__ import annotations

import time as _time
from typing import Any

import numpy as np

from sims.env import Goal
from sims.exceptions import SimError, UnknownTaskError

METAWORLD_PREFIXES = ("metaworld:", "metaworld-torque:")  # by its mocap; torque-driven (way (b))
GYM_PREFIX = "gym:"
GYM_TASKS = ("Pusher-v5",)
SHIPPED = {"gym:Pusher-v5": "pusher"}  # benchmark tasks with a checkpoint in odeplan/checkpoints/<name>-state


def is_external(task: str) -> bool:
    return task.startswith((*METAWORLD_PREFIXES, GYM_PREFIX))


def has_camera(task: str) -> bool:
    return task.startswith(METAWORLD_PREFIXES)


def check_task(task: str) -> str:
    """``task`` itself if it names a benchmark environment; a clear error otherwise."""
    if task.startswith(METAWORLD_PREFIXES):
        from sims.metaworld import check_task as check_metaworld

        check_metaworld("metaworld:" + task.split(":", 1)[1])
        return task
    if task.startswith(GYM_PREFIX) and task.removeprefix(GYM_PREFIX) in GYM_TASKS:
        return task
    raise UnknownTaskError(
        f"unknown benchmark task {task!r}; expected metaworld:<task>-v3, metaworld-torque:<task>-v3 or one of "
        f"{', '.join(GYM_PREFIX + t for t in GYM_TASKS)}"
    )


def make_env(task: str, image_size: int = 0) -> Any:
    check_task(task)
    if task.startswith("metaworld:"):
        from sims.metaworld import MetaWorldEnv

        return MetaWorldEnv(task, image_size=image_size)
    if task.startswith("metaworld-torque:"):
        from sims.metaworld_torque import TorqueSawyerEnv

        return TorqueSawyerEnv(task, image_size=image_size)
    from sims.pusher import PusherEnv

    return PusherEnv(image_size=image_size)


def rollout(env: Any, seed: int, policy: Any = None, target_noise: float = 0.0) -> Any:
    """One episode from ``seed`` at the environment's control rate, its scripted expert driving
    unless ``policy`` (observation dict → target) is given; the final observation is recorded.

    ``target_noise`` > 0: the target executed at each step is the recorded one plus Gaussian
    noise of that standard deviation on its position part (the first ``relative_dims`` values
    of the environment's action layout), so that the demonstrations show the expert correcting
    the errors a learnt policy makes (DART); the expert's own, clean targets are recorded."""
    from sims.collect import EpisodeBuffer

    obs, _ = env.reset(seed)
    buffer = EpisodeBuffer(obs)
    success = False
    rng = np.random.default_rng([seed, 7])
    position_dims = int(env.env_args()["action_layout"]["relative_dims"])
    while True:
        target = env.expert_target() if policy is None else np.asarray(policy(obs), dtype=np.float64)
        buffer.step(obs, env.time, np.concatenate([env.data.qpos, env.data.qvel]), target)
        executed = target.copy()
        if target_noise > 0:
            executed[:position_dims] += rng.normal(0.0, target_noise, position_dims)
            executed = np.clip(executed, *env.target_bounds())
        obs, reward, terminated, truncated, info = env.step(executed)
        success = bool(info["success"])
        buffer.outcome(reward, terminated or (truncated and success))
        if terminated or truncated:
            break
    state = np.concatenate([env.data.qpos, env.data.qvel])
    return buffer.finish(obs, env.time, state, env.goal, seed, success)


def collect(
    task: str, episodes: int, out: Any, image_size: int = 0, seed: int = 0, keep_failures: bool = False,
    max_attempts: int | None = None, progress: bool = True, target_noise: float = 0.0,
) -> dict[str, Any]:  # fmt: skip
    """Record ``episodes`` scripted-expert demonstrations of ``task`` into ``out`` (resumes a
    partial file, as ``sims.collect.collect`` does for the project's own tasks);
    ``target_noise``: see ``rollout``, recorded in the file's ``env_args``."""
    from sims.collect import record_demos
    from sims.recorder import EpisodeWriter

    if not (np.isfinite(target_noise) and target_noise >= 0):
        raise ValueError(f"target_noise must be a finite standard deviation >= 0, got {target_noise}")
    env = make_env(task, image_size)
    env_args = {**env.env_args(), "target_noise": float(target_noise)}
    writer = EpisodeWriter(out, env_args, {"language_instruction": env.instruction, "task": env.task})
    try:
        return record_demos(lambda k: rollout(env, k, target_noise=target_noise), writer, episodes, seed,
                            keep_failures, max_attempts, progress, f"collect {task}")  # fmt: skip
    finally:
        env.close()


class ExpertDriver:
    """The environment's scripted expert at every control step (the oracle), as a driver."""

    name = "expert"

    def __init__(self, env: Any) -> None:
        self.env = env

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        pass

    def due(self, time: float) -> bool:
        return False

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        pass

    def target(self, time: float) -> np.ndarray:
        return np.asarray(self.env.expert_target())

    def report(self) -> dict[str, Any]:
        return {}

    def defer(self, time: float) -> None:
        pass


def run_episode(env: Any, driver: Any, seed: int, keep_frames: bool = False) -> Any:
    """One closed-loop episode; never raises on a driver fault (the last good target is held,
    the fault counted). The result also carries the environment's return."""
    from sims.closed_loop import _fault, checked_target, decide, episode_result

    obs, _ = env.reset(seed)
    assert env.goal is not None
    faults: list[str] = []
    last = env.hold_target(obs)
    lo, hi = env.target_bounds()
    try:
        driver.reset(obs, env.goal)
    except Exception as err:
        _fault(faults, f"reset: {type(err).__name__}: {err}")
    errors: list[float] = []
    frames: list[np.ndarray] = []
    success_time, episode_return = None, 0.0
    start = _time.perf_counter()
    while True:
        t = env.time
        decide(driver, lambda o=obs: o, t, faults)  # the observation this step already made
        last = checked_target(driver, t, lo, hi, last, faults)
        errors.append(env.target_error(last, obs))
        obs, reward, terminated, truncated, info = env.step(last)
        episode_return += reward
        if keep_frames and "agentview_rgb" in obs:
            frames.append(obs["agentview_rgb"])
        if terminated or truncated:
            success_time = env.time if info["success"] else None
            break
    statuses, violations = env.tracker_report()
    result = episode_result(seed, success_time, env.time, start, errors, statuses, violations, faults, driver, frames)
    result.env_return = float(episode_return)
    return result


def run(
    task: str, policy: str = "planner", episodes: int = 50, seed: int = 1000, checkpoint: Any = None,
    mode: str = "sequential", video: str | None = None, progress: bool = True, **planner_kw: Any,
) -> dict[str, Any]:  # fmt: skip
    """``odeplan run`` for a benchmark task: the same drivers and summary as the Panda tasks.
    tracking_error_rad is the environment's own target error (Meta-World: metres from the
    hand to its target; Pusher: the largest joint error in rad)."""
    from tqdm import tqdm

    from sims.closed_loop import POLICIES, checkpoint_obs, make_driver, summarise
    from sims.video import write_video

    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy != "expert" and checkpoint is None:
        if task not in SHIPPED:
            raise FileNotFoundError(
                f"odeplan ships no checkpoint for {task!r}: pass --checkpoint (world/, idm-*/, bc/)"
            )
        from sims.closed_loop import default_checkpoint

        checkpoint = default_checkpoint(SHIPPED[task])
    obs_kind = "state" if policy == "expert" else checkpoint_obs(checkpoint)
    camera = obs_kind == "pixels" or bool(video)
    if camera and not has_camera(task):
        raise SimError(f"{task} has no camera here: it runs state models only, without --video")
    env = make_env(task, image_size=64 if camera else 0)
    try:
        driver: Any = (
            ExpertDriver(env) if policy == "expert" else make_driver(policy, env, checkpoint, mode, **planner_kw)[0]
        )
        results = []
        bar = tqdm(range(episodes), desc=f"{policy} {task}", disable=not progress)
        for k in bar:
            results.append(run_episode(env, driver, seed + k, keep_frames=bool(video)))
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
        frames = [f for r in results for f in (r.frames + r.frames[-1:] * 10)]
        if video and frames:
            write_video(video, frames, fps=env.frame_rate / 2)
    finally:
        env.close()
    return {
        "task": task, "policy": policy, "mode": mode if policy in ("planner", "open-loop") else None,
        "obs": obs_kind, "checkpoint": str(checkpoint) if checkpoint else None, "seed": seed,
        **summarise(results), "video": video, "episodes_detail": [r.record() for r in results],
    }  # fmt: skip
