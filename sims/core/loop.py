"""The closed loop: a driver (planner, baseline or expert), the environment's control and MuJoCo.

One loop for every suite. An environment (``LoopEnv``) advances one control step at a time
(the Panda: one 2 ms physics step with the QP tracker; a benchmark environment: one of its
own frames) and is evaluated once per frame. A driver is asked for a decision when it is
due (the planner every Δτ = 0.05; the expert every frame) and handed an observation only
then; between decisions the loop reads its target at every control step. A plan's compute
time is charged to simulated time by the planner itself (see ``odeplan.planner``).

The loop never raises on a driver or tracker fault: a driver that fails keeps the last good
target (or the environment's hold target) and the fault is counted. Diverged physics
(``sims.core.faults.DivergenceGuard``) ends the episode at once as a failed, faulted one
(``diverged`` in its record), or raises ``DivergedError`` if the caller asks; no episode
runs past the environment's hard cap of control steps, whatever ``data.time`` says.
"""

from __future__ import annotations

import time as _time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Protocol

import mujoco
import numpy as np

from odeplan.data import Episode
from sims.core.disturbances import Disturbance
from sims.core.drivers import Driver
from sims.core.faults import DivergenceGuard, FaultLog
from sims.core.goal import Goal
from sims.core.recording import EpisodeBuffer
from sims.core.tracked_step import TrackingStats
from sims.core.video import View
from sims.exceptions import DivergedError, InvalidActionError, SimConfigError


@dataclass(frozen=True)
class Outcome:
    """The environment's verdict at the end of a frame: reward, success, and whether the
    episode is over (success that ends it, or its time limit: ``limit``, after which the
    environment takes no more steps)."""

    reward: float
    success: bool
    done: bool
    limit: bool = False


class LoopEnv(Protocol):
    """What the closed loop needs of an environment (each suite adapts its own)."""

    task: str
    control_dt: float  # [s] one control step
    frame_steps: int  # control steps per frame (the observation and evaluation period)
    max_control_steps: int  # hard cap per episode, independent of data.time
    position_dims: int  # leading target dimensions that are positions (DART noise goes there)

    @property
    def time(self) -> float: ...
    @property
    def goal(self) -> Goal | None: ...
    @property
    def data(self) -> mujoco.MjData: ...
    def reset(self, seed: int) -> dict[str, np.ndarray]: ...
    def start(self, seed: int) -> dict[str, np.ndarray]: ...  # episode seed's first observation, no goal search
    def observe(self) -> dict[str, np.ndarray]: ...
    def expert_target(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...
    def target_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...
    def hold_target(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...
    def target_error(self, target: np.ndarray) -> float: ...
    def control_step(self, target: np.ndarray) -> None: ...
    def evaluate(self) -> Outcome: ...
    def tracking(self) -> TrackingStats: ...
    def physics_state(self) -> np.ndarray: ...
    def close(self) -> None: ...
    # what disturbances need (``sims.core.disturbances``)
    def observation_units(self) -> dict[str, tuple[str, ...]]: ...
    def disturbable(self) -> set[str]: ...
    def displace_object(self, offset: np.ndarray) -> bool: ...
    def move_goal(self, offset: np.ndarray) -> Goal | None: ...
    def shove_body(self) -> int: ...

    # with camera frames, for ``CameraShift``: ``observed_camera() -> (MjModel, camera id)``, ``reobserve()``


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    time_to_success: float | None  # [s]
    duration: float  # [s] simulated
    wall: float  # [s]
    tracking_error: float  # mean over control steps of the environment's target error
    qp_status: Counter[str]
    limit_violations: int
    faults: int
    fault_messages: list[str]
    replan_ms: list[float]
    missed_deadlines: int
    diverged: str | None = None  # what happened, when the physics diverged
    control_steps: int = 0
    frames: list[np.ndarray] = field(default_factory=list, repr=False)
    env_return: float = 0.0  # the sum of the environment's reward over frames
    episode: Episode | None = field(default=None, repr=False)  # the recording, when asked for
    events: list[str] = field(default_factory=list)  # what the disturbance did, and when

    def record(self) -> dict[str, Any]:
        lat = np.asarray(self.replan_ms)
        return {
            "seed": self.seed,
            "success": self.success,
            "time_to_success_s": self.time_to_success,
            "sim_seconds": self.duration,
            "wall_seconds": self.wall,
            "tracking_error": self.tracking_error,
            "qp_status": dict(self.qp_status),
            "limit_violations": self.limit_violations,
            "faults": self.faults,
            "fault_messages": self.fault_messages[:5],
            "diverged": self.diverged,
            "control_steps": self.control_steps,
            "replans": len(lat),
            "replan_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "replan_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "missed_deadlines": self.missed_deadlines,
            "return": self.env_return,
            "events": self.events,
        }


def decide(driver: Driver, observe: Any, t: float, faults: FaultLog) -> None:
    """Give the driver the newest observation (``observe()``) if it is due; a failure is a
    counted fault and the driver is deferred to its next period."""
    if driver.due(t):
        try:
            driver.step(observe(), t)
        except Exception as err:
            faults.error("driver", t, err)
            driver.defer(t)


def checked_target(
    driver: Driver, t: float, lo: np.ndarray, hi: np.ndarray, last: np.ndarray, faults: FaultLog
) -> np.ndarray:
    """The driver's target at ``t`` clipped to [lo, hi]; ``last`` (and a counted fault) when it
    fails or gives values of the wrong shape or non-finite ones."""
    try:
        target = np.asarray(driver.target(t), dtype=np.float64)
        if target.shape != lo.shape or not np.all(np.isfinite(target)):
            raise InvalidActionError(f"targets must be {lo.size} finite values, got {target}")
        return np.clip(target, lo, hi)
    except Exception as err:
        faults.error("target", t, err)
        return last


ON_DIVERGENCE = ("fault", "raise")


def check_target_noise(target_noise: float, after: float | None = None) -> None:
    """DART noise's standard deviations (before and from a disturbance's event on) are finite and >= 0."""
    for name, value in (("target_noise", target_noise), ("target_noise_after", after)):
        if value is not None and not (np.isfinite(value) and value >= 0):
            raise SimConfigError(f"{name} must be a finite standard deviation >= 0, got {value}")


def run_episode(
    env: LoopEnv, driver: Driver, seed: int, *, view: View | None = None, record: bool = False,
    target_noise: float = 0.0, on_divergence: str = "fault", disturbance: Disturbance | None = None,
    settle_frames: int = 0, target_noise_after: float | None = None,
) -> EpisodeResult:  # fmt: skip
    """One closed-loop episode from ``seed``; never raises on a driver or tracker fault.

    ``view``: video frames; ``record``: keep the episode as a demonstration (a row per frame:
    the observation, the target in force, MuJoCo's state; the terminal observation too);
    ``target_noise`` > 0: the executed target is the driver's plus Gaussian noise of that
    standard deviation on its position dimensions, drawn once per frame, while the clean
    target is recorded (DART); ``target_noise_after``: that noise's standard deviation from the
    disturbance's first event on (the object moved, the arm shoved, the goal moved; None: as
    before it), so that the expert's recovery runs closer to clean while its states still vary
    before the event; ``on_divergence``: 'fault' ends a diverged episode as a failed
    one, 'raise' raises ``DivergedError``; ``disturbance``: what goes wrong during the episode
    (``sims.core.disturbances``; the same for every policy on the same seed);
    ``settle_frames`` > 0, recording: after the success that ends the episode the driver goes
    on for that many frames (up to the time limit), recorded, so that a demonstration also
    shows the state held at the goal; success and its time stay those of the first success."""
    disturbance = disturbance or Disturbance()
    disturbance.check(env)
    with disturbance.episode(env, driver) as disturbed:
        return _run_episode(env, disturbed, seed, view, record, (target_noise, target_noise_after), on_divergence,
                            disturbance, settle_frames)  # fmt: skip


def _run_episode(
    env: LoopEnv, driver: Driver, seed: int, view: View | None, record: bool,
    target_noise: tuple[float, float | None], on_divergence: str, disturbance: Disturbance, settle_frames: int = 0,
) -> EpisodeResult:  # fmt: skip
    if on_divergence not in ON_DIVERGENCE:
        raise SimConfigError(f"on_divergence must be one of {ON_DIVERGENCE}, got {on_divergence!r}")
    if settle_frames < 0 or (settle_frames and not record):
        raise SimConfigError(f"settle_frames records frames after success: >= 0 and only when recording, got "
                             f"{settle_frames} with record={record}")  # fmt: skip
    check_target_noise(*target_noise)
    std, after = target_noise  # the noise in force, and from the disturbance's first event on
    noisy = std > 0 or bool(after)
    obs = env.reset(seed)
    if env.goal is None:
        raise SimConfigError(f"{env.task}: reset set no goal")
    disturbance.reset(env, seed)
    seen = disturbance.observe(obs, env.time)
    start = _time.perf_counter()
    guard = DivergenceGuard()
    guard.start(env.data)
    faults = FaultLog()
    lo, hi = env.target_bounds()
    last = env.hold_target(obs)
    try:
        driver.reset(seen, env.goal)
    except Exception as err:
        faults.error("reset", env.time, err)
    events: list[str] = []

    def observe() -> dict[str, np.ndarray]:
        return disturbance.observe(env.observe(), env.time)

    buffer = EpisodeBuffer(obs) if record else None
    rng = np.random.default_rng([seed, 7])
    noise = np.zeros_like(last)
    frames: list[np.ndarray] = []
    errors: list[float] = []
    success, success_time, diverged, episode_return = False, None, None, 0.0
    settle: int | None = None  # frames still to record after the first success
    frame_steps, step = env.frame_steps, 0
    while step < env.max_control_steps:
        t = env.time
        event = disturbance.act(env, t)
        if event is not None:
            events.append(event.message)
            std = std if after is None else after
            if event.goal is not None:
                try:
                    driver.set_goal(event.goal)
                except Exception as err:
                    faults.error("set_goal", t, err)
        decide(driver, observe, t, faults)
        last = checked_target(driver, t, lo, hi, last, faults)
        frame_start = step % frame_steps == 0
        if frame_start and noisy:
            noise[: env.position_dims] = rng.normal(0.0, std, env.position_dims)
        if buffer is not None and frame_start:
            labeller = getattr(driver, "label", None)  # DAgger (``Labelled``): the expert's target is recorded
            buffer.step(env.observe(), t, env.physics_state(), last if labeller is None else labeller(t))
        errors.append(env.target_error(last))
        env.control_step(np.clip(last + noise, lo, hi) if noisy else last)
        step += 1
        diverged = guard.check(env.data)
        if diverged is not None:
            faults.add(f"diverged: {diverged}")
            if on_divergence == "raise":
                raise DivergedError(f"{env.task}, seed {seed}: {diverged}")
            break
        if view is not None and step % view.every == 0:
            frame = view.frame(driver)
            if frame is not None:
                frames.append(frame)
        if step % frame_steps == 0:
            outcome = env.evaluate()
            episode_return += outcome.reward
            if settle is None and outcome.done:
                success = outcome.success
                success_time = env.time if success else None
                settle = settle_frames if success else 0
            elif settle is not None:
                settle -= 1
            if buffer is not None:
                buffer.outcome(outcome.reward, settle == 0 and success)
            if settle == 0 or outcome.limit:
                break
    else:
        if settle is None:
            faults.add(f"episode stopped at its cap of {env.max_control_steps} control steps")
    report = driver.report()
    tracking = env.tracking()
    duration = guard.last_time if diverged is not None else env.time  # MuJoCo's reset set data.time back
    result = EpisodeResult(
        seed, success, success_time, duration, _time.perf_counter() - start,
        float(np.mean(errors)) if errors else 0.0, Counter(tracking.qp_status), tracking.limit_violations,
        faults.count, faults.messages, list(report.get("replan_ms", [])), int(report.get("missed_deadlines", 0)),
        diverged, step, frames, float(episode_return), events=events,
    )  # fmt: skip
    if buffer is not None and diverged is None:
        if not buffer.rewards:  # stopped before its first frame ended (a cap below one frame)
            buffer.outcome(0.0, False)
        result.episode = buffer.finish(env.observe(), env.time, env.physics_state(), env.goal, seed, success)
    return result


def summarise(results: list[EpisodeResult]) -> dict[str, Any]:
    lat = np.concatenate([np.asarray(r.replan_ms) for r in results]) if results else np.zeros(0)
    sim = sum(r.duration for r in results)
    wall = sum(r.wall for r in results)
    times = [r.time_to_success for r in results if r.time_to_success is not None]
    status: Counter[str] = Counter()
    for r in results:
        status.update(r.qp_status)
    return {
        "episodes": len(results),
        "success_rate": float(np.mean([r.success for r in results])) if results else 0.0,
        "time_to_success_s": float(np.median(times)) if times else None,
        "tracking_error": float(np.mean([r.tracking_error for r in results])) if results else 0.0,
        "limit_violations": int(sum(r.limit_violations for r in results)),
        "faults": int(sum(r.faults for r in results)),
        "diverged": int(sum(r.diverged is not None for r in results)),
        "missed_deadlines": int(sum(r.missed_deadlines for r in results)),
        "replan_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "replan_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "qp_status": dict(status),
        "sim_seconds": sim,
        "wall_seconds": wall,
        "realtime_factor": sim / wall if wall > 0 else None,
        "return_mean": float(np.mean([r.env_return for r in results])) if results else None,
    }
