"""``odeplan bench robust``: closed-loop success under disturbances, beside the nominal run.

For one task and one policy (planner, behaviour cloning or the scripted expert), the same
seeds are run nominally and under each disturbance (``sims.core.disturbances``) through
the loop ``odeplan run`` uses; per disturbance the JSON has its magnitudes, success rate,
its ratio to the nominal one, time to success, limit violations, faults, diverged
episodes, missed deadlines and the events of the first episodes. A disturbance the task
cannot take (no goal to move on Meta-World) is listed as not applicable. A pixel checkpoint
meets the camera's families (brightness, a knocked camera) too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from sims import registry
from sims.core.disturbances import DEFAULT_SET, PIXEL_SET, Disturbance, NotApplicableError, make_disturbances
from sims.core.drivers import POLICIES, checkpoint_image_size, checkpoint_mode, checkpoint_obs, make_driver
from sims.core.loop import EpisodeResult, run_episode, summarise
from sims.core.video import write_video
from sims.exceptions import SimConfigError

KEPT = ("success_rate", "time_to_success_s", "limit_violations", "faults", "diverged", "missed_deadlines",
        "replan_ms_p50", "tracking_error", "episodes")  # fmt: skip


def bench_robust(
    task: str = "push", policy: str = "planner", mode: str | None = None, checkpoint: str | Path | None = None,
    disturbances: str | None = None, episodes: int = 50, seed: int = 1000, scale: float = 1.0,
    video_failures: str | Path | None = None, progress: bool = True, latency_ms: float | None = None,
    envs: int = 1, backend: str = "torch", gather: str = "auto",
) -> dict[str, Any]:  # fmt: skip
    """The nominal run and one run per disturbance on seeds ``seed …`` (see the module docstring);
    ``latency_ms``: charge that compute time to every plan instead of the measured one; ``envs``
    > 1: that many environments in worker processes, planned for in one batched call
    (``sims.core.vector``, ``gather`` as there); ``backend``: the planner's, 'torch' or
    'onnxruntime'; ``mode``: the planner's head, by default the checkpoint's own
    (``checkpoint_mode``)."""
    from sims.runs import default_checkpoint

    if policy not in POLICIES:
        raise SimConfigError(f"policy must be one of {POLICIES}, got {policy!r}")
    task = registry.check_task(task)
    if checkpoint is None and policy != "expert":
        checkpoint = default_checkpoint(task)
    mode = mode or checkpoint_mode(checkpoint)
    obs_kind = "state" if checkpoint is None else checkpoint_obs(checkpoint)
    if disturbances is None and obs_kind == "pixels":
        disturbances = ",".join((*DEFAULT_SET, *PIXEL_SET))
    chosen = make_disturbances(disturbances, scale)  # bad names or scale: said before any model loads
    if envs > 1 and video_failures:
        raise SimConfigError("--video-failures records one environment: run it with --envs 1")
    image_size = 0 if checkpoint is None else checkpoint_image_size(checkpoint)
    env = registry.make_env(task, image_size=image_size)
    out: dict[str, Any] = {"task": task, "policy": policy, "mode": mode if policy != "expert" else None,
                           "checkpoint": str(checkpoint) if checkpoint else None, "seed": seed,
                           "episodes": episodes, "scale": scale, "disturbances": {}, "envs": envs,
                           "latency": "measured" if latency_ms is None else f"fixed {latency_ms} ms"}  # fmt: skip
    fixed: dict[str, Any] = {} if latency_ms is None else {"charged_latency_s": latency_ms / 1e3}
    try:
        if envs > 1:
            from sims.core.vector import VectorLoop

            driver: Any = VectorLoop(
                task, policy, checkpoint, mode, envs, image_size, backend=backend, gather=gather, **fixed
            )
            view = None
        else:
            driver, world = make_driver(policy, env, checkpoint, mode, backend, **fixed)
            view = registry.make_view(env, world) if video_failures else None
        nominal = _run(env, driver, Disturbance(), episodes, seed, view, video_failures, progress, policy)
        out["nominal"] = nominal
        for d in chosen:
            try:
                d.check(env)
            except NotApplicableError as err:
                out["disturbances"][d.name] = {"applicable": False, "why": str(err)}
                continue
            row = _run(env, driver, d, episodes, seed, view, video_failures, progress, policy)
            base = nominal["success_rate"]
            row["ratio_to_nominal"] = row["success_rate"] / base if base > 0 else None
            out["disturbances"][d.name] = {"applicable": True, "magnitudes": d.describe(), **row}
        if view is not None:
            view.close()
    finally:
        env.close()
    return out


def _run(
    env: Any, driver: Any, disturbance: Disturbance, episodes: int, seed: int, view: Any,
    video_failures: str | Path | None, progress: bool, policy: str,
) -> dict[str, Any]:  # fmt: skip
    """The episodes of one disturbance; ``driver`` is a ``VectorLoop`` when they run in workers."""
    from sims.core.vector import VectorLoop

    results: list[EpisodeResult] = []
    bar = tqdm(total=episodes, desc=f"{policy} {env.task} {disturbance.name}", disable=not progress)

    def done(result: EpisodeResult) -> None:
        if video_failures and not result.success and result.frames:
            folder = Path(video_failures)
            write_video(folder / f"{env.task.replace(':', '_')}_{policy}_{disturbance.name}_{result.seed}.mp4",
                        result.frames + result.frames[-1:] * 10, fps=view.fps)  # fmt: skip
        result.frames = []
        results.append(result)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")

    seeds = range(seed, seed + episodes)
    if isinstance(driver, VectorLoop):
        driver.run(seeds, disturbance, on_result=done)
    else:
        for s in seeds:
            done(run_episode(env, driver, s, view=view, disturbance=disturbance))
    bar.close()
    results.sort(key=lambda r: r.seed)
    summary = summarise(results)
    row = {k: summary[k] for k in KEPT}
    row["events_by_seed"] = {r.seed: r.events for r in results if r.events}  # which moves failed, seed by seed
    row["failed_seeds"] = [r.seed for r in results if not r.success]
    row["violation_seeds"] = {r.seed: r.limit_violations for r in results if r.limit_violations}  # steps past a limit
    return row
