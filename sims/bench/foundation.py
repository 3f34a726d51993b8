"""Benchmarks of the foundation: the tracker per control step, the simulation's
real-time factor and rendering cost, and the scripted experts' success rates.

Each returns a dict of figures (what ``odeplan bench ... --json`` writes). The
backends are compared on the same arm and the same target sequence in one run.
"""

from __future__ import annotations

import importlib.util
import time
from collections import Counter
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from controllers import QPTracker, TrackerConfig, TrackingTarget
from sims.core.drivers import ExpertDriver
from sims.core.faults import DivergenceGuard
from sims.core.loop import run_episode
from sims.core.tracked_step import VIOLATION_TOL, TrackedStep
from sims.panda import scene
from sims.panda.env import PandaEnv
from sims.panda.loop_env import PandaLoop
from sims.panda.robot import HOME
from sims.panda.tasks import TASKS
from sims.panda.tracking import TargetTracking

BACKENDS = ("osqp", "osqp_no_shortcut", "daqp", "osqp_qpsolvers")


def target_sequence(steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint targets (steps, 7) [rad] and their rates [rad/s]: sinusoids about HOME at up to 72 % of
    the velocity limits, with two jumps of 0.6 rad so the torque and velocity limits become active."""
    t = np.arange(steps)[:, None] * dt
    freq = np.array([0.3, 0.4, 0.35, 0.45, 0.5, 0.45, 0.6])  # [Hz]
    amp = np.array([0.4, 0.25, 0.35, 0.35, 0.4, 0.4, 0.5])  # [rad]
    phase = np.linspace(0, np.pi, 7)
    q = HOME + amp * np.sin(2 * np.pi * freq * t + phase) - amp * np.sin(phase)
    qd = amp * 2 * np.pi * freq * np.cos(2 * np.pi * freq * t + phase)
    for k in (steps // 3, 2 * steps // 3):
        q[k:] += np.where(np.arange(7) % 2 == 0, 0.6, -0.6) * (1 if k == steps // 3 else -1)
    return q, qd


def _tracker(env: PandaEnv, backend: str) -> QPTracker:
    base = TrackerConfig(dt=scene.PHYSICS_DT)
    configs = {
        "osqp": base,
        "osqp_no_shortcut": TrackerConfig(dt=scene.PHYSICS_DT, unconstrained_shortcut=False),
        "daqp": TrackerConfig(dt=scene.PHYSICS_DT, solver="qp:daqp"),
        "osqp_qpsolvers": TrackerConfig(dt=scene.PHYSICS_DT, solver="qp:osqp"),
    }
    return QPTracker(env.arm, configs[backend])


def bench_tracker(steps: int = 2000, repeats: int = 3, progress: bool = True) -> dict[str, Any]:
    """Per control step: median and p99 time of state read + QP command for each back-end,
    limit violations and RMS tracking error along the same target sequence."""
    q_ref, qd_ref = target_sequence(steps, scene.PHYSICS_DT)
    results: dict[str, Any] = {}
    env = PandaEnv("reach", image_size=0)
    arm = env.arm
    for backend in tqdm(BACKENDS, desc="bench tracker", disable=not progress):
        times: list[float] = []
        errors: list[float] = []
        statuses: Counter[str] = Counter()
        violations = diverged = 0
        iterations: list[int] = []
        for _ in range(repeats):
            env.reset(seed=0)
            m, d = env.model, env.data
            d.qpos[arm.qpos_idx] = HOME
            d.qvel[:] = 0
            mujoco.mj_forward(m, d)
            step = TrackedStep(_tracker(env, backend))
            guard = DivergenceGuard()
            guard.start(d)
            targets = [TrackingTarget(q_ref[k], qd_ref[k], gripper=0.04) for k in range(steps)]
            for k in range(steps):
                mujoco.mj_step1(m, d)
                start = time.perf_counter()
                cmd = step.command(d, targets[k])
                times.append(time.perf_counter() - start)
                statuses[cmd.status.split(":")[0]] += 1
                step.tracker.apply(cmd, d)
                mujoco.mj_step2(m, d)
                if guard.check(d) is not None:
                    diverged += 1
                    break
                q, qd = d.qpos[arm.qpos_idx], d.qvel[arm.dof_idx]
                violations += int(
                    np.any(q < arm.q_min - VIOLATION_TOL)
                    or np.any(q > arm.q_max + VIOLATION_TOL)
                    or np.any(np.abs(qd) > arm.velocity_limits * 1.01)
                    or np.any(np.abs(cmd.torques) > arm.tau_max + 1e-9)
                )
                errors.append(float(np.sqrt(np.mean((q - q_ref[k]) ** 2))))
                iterations.append(cmd.iterations)
        us = np.array(times) * 1e6
        results[backend] = {
            "median_us": float(np.median(us)),
            "p99_us": float(np.percentile(us, 99)),
            "violations": violations,
            "diverged": diverged,
            "tracking_error_rad": float(np.sqrt(np.mean(np.square(errors)))),
            "status": dict(statuses),
            "mean_iterations": float(np.mean(iterations)),
        }
    mink = _bench_mink(env, q_ref, repeats) if importlib.util.find_spec("mink") else None
    if mink is not None:
        results["mink"] = mink
    results["diffik"] = _bench_diffik(env, q_ref, shortcut=True)
    results["diffik_no_shortcut"] = _bench_diffik(env, q_ref, shortcut=False)
    env.close()
    default = results["osqp"]
    return {
        "backends": results,
        "median_us": default["median_us"],
        "p99_us": default["p99_us"],
        "violations": default["violations"],
        "diverged": sum(r["diverged"] for r in results.values() if "diverged" in r),
        "tracking_error_rad": default["tracking_error_rad"],
        "steps": steps * repeats,
        "unconstrained_fraction": default["status"].get("solved (unconstrained)", 0) / (steps * repeats),
    }


def _site_poses(env: PandaEnv, q_ref: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    d = mujoco.MjData(env.model)
    site = env.model.site(scene.GRIP_SITE).id
    poses = []
    for q in q_ref:
        d.qpos[env.arm.qpos_idx] = q
        mujoco.mj_kinematics(env.model, d)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[site])
        poses.append((d.site_xpos[site].copy(), quat))
    return poses


def _bench_diffik(env: PandaEnv, q_ref: np.ndarray, shortcut: bool) -> dict[str, float]:
    """One differential-IK QP step of the task-space front-end toward each pose of the sequence,
    with the unconstrained shortcut (the default) or always through the solver."""
    from controllers import DiffIK, IKConfig, PoseTarget

    ik = DiffIK(env.arm, IKConfig(dt=scene.PHYSICS_DT, unconstrained_shortcut=shortcut))
    poses = _site_poses(env, q_ref)
    q = q_ref[0].copy()
    times = []
    unconstrained = 0
    for pos, quat in poses:
        start = time.perf_counter()
        result = ik.solve(q, PoseTarget(pos, quat), posture=HOME)
        times.append(time.perf_counter() - start)
        q = result.q
        unconstrained += result.status == "solved (unconstrained)"
    us = np.array(times) * 1e6
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "unconstrained_fraction": unconstrained / len(poses),
    }


def _bench_mink(env: PandaEnv, q_ref: np.ndarray, repeats: int) -> dict[str, float]:
    """mink's differential-IK step (daqp) on the same arm and pose sequence, as the reference."""
    import mink

    model = env.model
    poses = _site_poses(env, q_ref)
    times = []
    for _ in range(repeats):
        config = mink.Configuration(model)
        q0 = config.q.copy()
        q0[env.arm.qpos_idx] = q_ref[0]
        config.update(q0)
        frame = mink.FrameTask(scene.GRIP_SITE, "site", position_cost=1.0, orientation_cost=0.1)
        posture = mink.PostureTask(model, cost=1e-3)
        posture.set_target(q0)
        vmax = dict(zip(scene.ARM_JOINTS, scene.VELOCITY_LIMITS, strict=True))
        limits = [mink.ConfigurationLimit(model), mink.VelocityLimit(model, vmax)]
        for pos, quat in poses:
            frame.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(quat), pos))
            start = time.perf_counter()
            vel = mink.solve_ik(config, [frame, posture], scene.PHYSICS_DT, "daqp", damping=1e-5, limits=limits)
            config.integrate_inplace(vel, scene.PHYSICS_DT)
            times.append(time.perf_counter() - start)
    us = np.array(times) * 1e6
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}


def bench_sim(task: str = "push", seconds: float = 20.0, renders: int = 200, progress: bool = True) -> dict[str, Any]:
    """Real-time factor of ``task`` with the tracker at 500 Hz and no rendering, and the time
    of one 64×64 camera frame.

    ``realtime_factor`` replays recorded expert targets, so it measures the environment
    (physics, tracker, observations) alone; ``realtime_factor_with_expert`` includes the
    scripted expert's differential IK, as when collecting demonstrations."""
    loop = PandaLoop(task)
    expert = ExpertDriver(loop)
    env = TargetTracking(PandaEnv(task, image_size=0))
    sim_time = wall_expert = 0.0
    recorded: list[tuple[int, np.ndarray]] = []
    seed = diverged = 0
    bar = tqdm(total=round(2 * seconds, 1), desc=f"bench sim {task}", disable=not progress, unit="sim s")
    while sim_time < seconds:
        start = time.perf_counter()
        result = run_episode(loop, expert, seed, record=True)
        wall_expert += time.perf_counter() - start
        diverged += result.diverged is not None
        if result.episode is not None:
            sim_time += float(result.episode.timestamps[-1])
            recorded.append((seed, result.episode.actions[:-1]))
            bar.update(round(float(result.episode.timestamps[-1]), 1))
        seed += 1
    loop.close()
    wall_replay = 0.0
    for seed, actions in recorded:
        env.reset(seed=seed)
        start = time.perf_counter()
        for action in actions:
            if env.step(action)[3]:  # truncated: diverged
                break
        wall_replay += time.perf_counter() - start
        bar.update(round(len(actions) / env.frame_rate, 1))
    bar.close()
    env.close()
    shown = PandaEnv(task, image_size=64)
    shown.reset(seed=0)
    for _ in range(5):
        shown.observe()
    render_times = []
    for _ in range(renders):
        start = time.perf_counter()
        shown._camera_frame(shown.data)
        render_times.append(time.perf_counter() - start)
    shown.close()
    return {
        "task": task,
        "realtime_factor": sim_time / wall_replay,
        "realtime_factor_with_expert": sim_time / wall_expert,
        "sim_seconds": sim_time,
        "diverged": diverged,
        "render_ms": float(np.median(render_times) * 1e3),
        "render_ms_p99": float(np.percentile(render_times, 99) * 1e3),
    }


def bench_experts(tasks: list[str] | None = None, seeds: int = 100, progress: bool = True) -> dict[str, Any]:
    """Success rate of each task's scripted expert over ``seeds`` seeds (0 … seeds − 1)."""
    out: dict[str, Any] = {"success": {}, "time_to_success_s": {}, "limit_violations": {}, "diverged": {},
                           "seeds": seeds}  # fmt: skip
    for task in tasks or list(TASKS):
        env = PandaLoop(task)
        expert = ExpertDriver(env)
        wins, times, violations, diverged = 0, [], 0, 0
        for seed in tqdm(range(seeds), desc=f"expert {task}", disable=not progress):
            result = run_episode(env, expert, seed)
            violations += result.limit_violations
            diverged += result.diverged is not None
            if result.success:
                wins += 1
                times.append(float(result.duration))
        env.close()
        out["success"][task] = wins / seeds
        out["time_to_success_s"][task] = float(np.mean(times)) if times else float("nan")
        out["limit_violations"][task] = violations
        out["diverged"][task] = diverged
    return out
