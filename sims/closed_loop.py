"""The closed-loop runner: a driver (planner, baseline or expert), the QP tracker and MuJoCo.

Physics and the tracker run at 500 Hz. A driver is asked for a new decision when
it is due (the planner every Δτ = 0.05, i.e. 0.125 s; the expert every frame) and
is given an observation only then; between decisions the tracker follows the
driver's targets, read at every control step (interpolated between subgoals for
the planner). A plan's compute time is charged to simulated time: it takes effect
that long after its observation, the previous plan serving meanwhile, so a slow
planner shows as late plans (missed deadlines) and never stalls the physics.

The loop never raises: a driver that fails keeps the last good targets (or holds
the start posture) and the fault is counted; a tracker fault gives its safe
fallback command. Per episode it records success, time to success, tracking
error, QP status counts, limit violations, replanning latency and missed deadlines.
"""

from __future__ import annotations

import time as _time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from controllers import ControllerError, QPTracker, TrackingTarget
from sims import scene
from sims.env import Goal, PandaEnv
from sims.experts import make_expert
from sims.external import is_external
from sims.robot import panda_tracker
from sims.tracking import VIOLATION_TOL
from sims.video import PlanView, write_video

POLICIES = ("planner", "bc", "expert", "open-loop")


class Driver(Protocol):
    """What drives the arm: decisions from observations, targets (8,) at any time."""

    name: str

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None: ...
    def due(self, time: float) -> bool: ...
    def step(self, obs: dict[str, np.ndarray], time: float) -> None: ...
    def target(self, time: float) -> np.ndarray: ...
    def report(self) -> dict[str, Any]: ...
    def defer(self, time: float) -> None: ...


class ExpertDriver:
    """The scripted expert at frame rate (the oracle)."""

    name = "expert"

    def __init__(self, env: PandaEnv, frame_rate: float = 20.0) -> None:
        self.expert = make_expert(env, frame_rate)
        self.period = 1.0 / frame_rate
        self.action = np.zeros(8)
        self.next = 0.0

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.expert.reset(obs)
        self.next = 0.0

    def due(self, time: float) -> bool:
        return time >= self.next - 1e-9

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        self.action = self.expert.act(obs)
        self.next += self.period

    def target(self, time: float) -> np.ndarray:
        return self.action

    def report(self) -> dict[str, Any]:
        return {}

    def defer(self, time: float) -> None:
        self.next = time + self.period


class PlannerDriver:
    """An ``odeplan.Planner`` (ODEWorld plans, or the behaviour-cloning head) for one env."""

    def __init__(self, planner: Any, name: str = "planner") -> None:
        self.planner, self.name = planner, name

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.planner.reset(goal_observation(goal))

    def due(self, time: float) -> bool:
        return bool(self.planner.due(time))

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        self.planner.step(obs, time)

    def target(self, time: float) -> np.ndarray:
        return np.asarray(self.planner.target(time))[0]

    def report(self) -> dict[str, Any]:
        p = self.planner
        return {"replan_ms": list(p.latencies_ms), "missed_deadlines": int(p.missed_deadlines)}

    def defer(self, time: float) -> None:
        self.planner.next_replan = time + self.planner.period_s

    def preview(self) -> Any:
        """The plan in force, for videos."""
        return self.planner.active


def goal_observation(goal: Goal) -> dict[str, np.ndarray]:
    obs = dict(goal.state)
    if goal.image is not None:
        obs["agentview_rgb"] = goal.image
    return obs


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    time_to_success: float | None  # [s]
    duration: float  # [s] simulated
    wall: float  # [s]
    tracking_error: float  # [rad] mean over control steps of the largest joint error
    qp_status: Counter[str]
    limit_violations: int
    faults: int
    fault_messages: list[str]
    replan_ms: list[float]
    missed_deadlines: int
    frames: list[np.ndarray] = field(default_factory=list, repr=False)
    env_return: float | None = None  # the environment's own return, where it has one (Pusher)

    def record(self) -> dict[str, Any]:
        lat = np.asarray(self.replan_ms)
        return {
            "seed": self.seed,
            "success": self.success,
            "time_to_success_s": self.time_to_success,
            "sim_seconds": self.duration,
            "wall_seconds": self.wall,
            "tracking_error_rad": self.tracking_error,
            "qp_status": dict(self.qp_status),
            "limit_violations": self.limit_violations,
            "faults": self.faults,
            "fault_messages": self.fault_messages[:5],
            "replans": len(lat),
            "replan_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "replan_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "missed_deadlines": self.missed_deadlines,
            **({"return": self.env_return} if self.env_return is not None else {}),
        }


MAX_FAULT_MESSAGES = 20


def _fault(faults: list[str], message: str) -> None:
    """Count a fault; keep the text of the first few (a fault may repeat every control step)."""
    faults.append(message if len(faults) < MAX_FAULT_MESSAGES else "")


def decide(driver: Driver, observe: Any, t: float, faults: list[str]) -> None:
    """Give the driver the newest observation (``observe()``) if it is due; a failure is a
    counted fault and the driver is deferred to its next period."""
    if driver.due(t):
        try:
            driver.step(observe(), t)
        except Exception as err:
            _fault(faults, f"driver at {t:.3f} s: {type(err).__name__}: {err}")
            driver.defer(t)


def checked_target(driver: Driver, t: float, lo: np.ndarray, hi: np.ndarray, last: np.ndarray,
                   faults: list[str]) -> np.ndarray:  # fmt: skip
    """The driver's target at ``t`` clipped to [lo, hi]; ``last`` (and a counted fault) when it
    fails or gives values of the wrong shape or non-finite ones."""
    try:
        target = np.asarray(driver.target(t), dtype=np.float64)
        if target.shape != lo.shape or not np.all(np.isfinite(target)):
            raise ValueError(f"targets must be {lo.size} finite values, got {target}")
        return np.clip(target, lo, hi)
    except Exception as err:
        _fault(faults, f"target at {t:.3f} s: {type(err).__name__}: {err}")
        return last


def run_episode(
    env: PandaEnv, tracker: QPTracker, driver: Driver, seed: int, view: PlanView | None = None,
    world: Any = None, video_fps: float = 20.0,
) -> EpisodeResult:  # fmt: skip
    """One closed-loop episode from ``seed``; never raises on a driver or tracker fault."""
    arm = env.arm
    obs, _ = env.reset(seed=seed)
    tracker.reset()
    assert env.goal is not None
    faults: list[str] = []
    last = np.concatenate([obs["joint_states"], [scene.GRIPPER_MAX_OPENING]])
    lo = np.concatenate([arm.q_min, [0.0]])
    hi = np.concatenate([arm.q_max, [scene.GRIPPER_MAX_OPENING]])
    try:
        driver.reset(obs, env.goal)
    except Exception as err:
        _fault(faults, f"reset: {type(err).__name__}: {err}")
    statuses: Counter[str] = Counter()
    errors: list[float] = []
    violations = 0
    frames: list[np.ndarray] = []
    q_lo, q_hi = arm.q_min - VIOLATION_TOL, arm.q_max + VIOLATION_TOL
    frame_steps = max(1, round(1.0 / (video_fps * scene.PHYSICS_DT)))
    check_steps = max(1, round(0.05 / scene.PHYSICS_DT))  # success is checked at 20 Hz, as in the env
    success, success_time = False, None
    start = _time.perf_counter()
    step = 0
    while True:
        t = env.time
        decide(driver, env.observe, t, faults)
        last = checked_target(driver, t, lo, hi, last, faults)
        env.begin_control_step()
        state = arm.read_state(env.data)
        try:
            cmd = tracker.command(state, TrackingTarget(last[:7], gripper=float(last[7])), validate=False)
        except ControllerError as err:
            cmd = tracker.fallback(state, f"tracker: {err}")
        statuses[cmd.status] += 1
        errors.append(float(np.max(np.abs(last[:7] - state.q))))
        if np.any(state.q < q_lo) or np.any(state.q > q_hi):
            violations += 1
        env.end_control_step(np.concatenate([cmd.torques, [cmd.gripper_force]]))
        step += 1
        if view is not None and step % frame_steps == 0:
            frames.append(view.frame(driver, world))
        if step % check_steps == 0:
            _, success, truncated, _ = env.evaluate()
            if success:
                success_time = env.time
                break
            if truncated:
                break
    return episode_result(seed, success_time, env.time, start, errors, statuses, violations, faults, driver, frames)


def episode_result(
    seed: int, success_time: float | None, duration: float, start: float, errors: list[float],
    statuses: Counter[str], violations: int, faults: list[str], driver: Driver, frames: list[np.ndarray],
) -> EpisodeResult:  # fmt: skip
    """The record of a finished episode (``start``: its ``perf_counter`` at the beginning)."""
    report = driver.report()
    return EpisodeResult(
        seed, success_time is not None, success_time, duration, _time.perf_counter() - start,
        float(np.mean(errors)) if errors else 0.0, statuses, violations, len(faults), [f for f in faults if f],
        list(report.get("replan_ms", [])), int(report.get("missed_deadlines", 0)), frames,
    )  # fmt: skip


def summarise(results: list[EpisodeResult]) -> dict[str, Any]:
    lat = np.concatenate([np.asarray(r.replan_ms) for r in results]) if results else np.zeros(0)
    sim = sum(r.duration for r in results)
    wall = sum(r.wall for r in results)
    times = [r.time_to_success for r in results if r.time_to_success is not None]
    status: Counter[str] = Counter()
    for r in results:
        status.update(r.qp_status)
    summary: dict[str, Any] = {
        "episodes": len(results),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "time_to_success_s": float(np.median(times)) if times else None,
        "tracking_error_rad": float(np.mean([r.tracking_error for r in results])) if results else 0.0,
        "limit_violations": int(sum(r.limit_violations for r in results)),
        "faults": int(sum(r.faults for r in results)),
        "missed_deadlines": int(sum(r.missed_deadlines for r in results)),
        "replan_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "replan_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "qp_status": dict(status),
        "sim_seconds": sim,
        "wall_seconds": wall,
        "realtime_factor": sim / wall if wall > 0 else None,
    }
    returns = [r.env_return for r in results if r.env_return is not None]
    if returns:
        summary["return_mean"] = float(np.mean(returns))
    return summary


def make_driver(
    policy: str, env: Any, checkpoint: str | Path | None = None, mode: str = "sequential", **planner_kw: Any
) -> tuple[Driver, Any]:
    """(driver, its world model or None) for ``policy`` (one of POLICIES). ``checkpoint`` is a
    folder with ``world/`` and one head folder per mode (``idm-<mode>/``, ``bc/``); ``env``
    (a ``PandaEnv``) is needed by the expert only, the planners read their checkpoint."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy == "expert":
        return ExpertDriver(env), None
    from odeplan.planner import Planner, PlannerConfig

    root = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    head = root / ("bc" if policy == "bc" else f"idm-{mode}")
    if not head.exists():
        raise FileNotFoundError(f"no head for policy {policy!r} at {head} (make one with odeplan train-idm)")
    config = PlannerConfig(open_loop=policy == "open-loop", **planner_kw)
    planner = Planner.load(root / "world", head, config)
    return PlannerDriver(planner, policy), planner.world


def checkpoint_obs(checkpoint: str | Path | None) -> str:
    """'state' or 'pixels': what the world model of a checkpoint folder reads."""
    import json

    config = Path(checkpoint or default_checkpoint()) / "world" / "config.json"
    if not config.exists():
        raise FileNotFoundError(f"no world model at {config.parent}")
    return "state" if json.loads(config.read_text())["backbone"].get("kind") == "state" else "pixels"


def default_checkpoint(task: str = "push", obs: str = "state") -> Path:
    """The checkpoint shipped with odeplan for ``task`` and observation kind."""
    import odeplan

    path = Path(odeplan.__file__).parent / "checkpoints" / f"{task}-{obs}"
    if not (path / "world").exists():
        raise FileNotFoundError(f"odeplan ships no {obs} checkpoint for {task!r} (looked in {path})")
    return path


def run(
    task: str = "push", policy: str = "planner", episodes: int = 50, seed: int = 1000,
    checkpoint: str | Path | None = None, mode: str = "sequential", video: str | None = None,
    progress: bool = True, **planner_kw: Any,
) -> dict[str, Any]:  # fmt: skip
    """Closed-loop episodes on seeds ``seed …``; returns the summary with per-episode records."""
    if is_external(task):
        from sims import external

        return external.run(task, policy, episodes, seed, checkpoint, mode, video, progress, **planner_kw)
    if checkpoint is None and policy != "expert":
        checkpoint = default_checkpoint(task)
    obs_kind = "state" if policy == "expert" else checkpoint_obs(checkpoint)
    env = PandaEnv(task, image_size=64 if obs_kind == "pixels" else 0)  # state models need no camera
    try:
        driver, world = make_driver(policy, env, checkpoint, mode, decode=bool(video), **planner_kw)
        tracker = panda_tracker(env.arm)
        view = PlanView(env) if video else None
        results = []
        bar = tqdm(range(episodes), desc=f"{policy} {task}", disable=not progress)
        for k in bar:
            r = run_episode(env, tracker, driver, seed + k, view, world)
            results.append(r)
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
        frames = [f for r in results for f in (r.frames + r.frames[-1:] * 10)]
        if video and frames:
            write_video(video, frames)
        if view is not None:
            view.close()
    finally:
        env.close()
    summary = summarise(results)
    return {
        "task": task, "policy": policy, "mode": mode if policy in ("planner", "open-loop") else None,
        "obs": obs_kind, "checkpoint": str(checkpoint) if checkpoint else None, "seed": seed,
        **summary, "video": video, "episodes_detail": [r.record() for r in results],
    }  # fmt: skip
