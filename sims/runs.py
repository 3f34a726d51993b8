"""``odeplan run`` and ``odeplan collect`` for every suite: environments from the registry,
drivers from the core, the one closed loop (``sims.core.loop.run_episode``)."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from odeplan.data import EpisodeReader
from odeplan.episode_writer import EpisodeWriter
from sims import registry
from sims.core.disturbances import make_disturbances
from sims.core.drivers import (
    POLICIES,
    ExpertDriver,
    Labelled,
    checkpoint_image_size,
    checkpoint_mode,
    checkpoint_obs,
    make_driver,
    shipped_checkpoint,
)  # fmt: skip
from sims.core.loop import EpisodeResult, check_target_noise, run_episode, summarise
from sims.core.recording import record_demos
from sims.core.seeds import parse_conditions, select_seeds, write_seeds
from sims.core.video import write_video
from sims.exceptions import MissingCheckpointError, SimConfigError


def default_checkpoint(task: str, obs: str = "state") -> Path:
    """The checkpoint odeplan ships for ``task`` reading ``obs`` ('state' or 'pixels')."""
    name = registry.shipped_name(task)
    if name is None:
        raise MissingCheckpointError(
            f"odeplan ships no checkpoint for {task!r}: pass --checkpoint (world/, idm-*/, bc/)"
        )
    return shipped_checkpoint(name, obs)


def run(
    task: str = "push", policy: str = "planner", episodes: int = 50, seed: int = 1000,
    checkpoint: str | Path | None = None, mode: str | None = None, video: str | None = None,
    progress: bool = True, on_divergence: str = "fault", envs: int = 1, backend: str = "torch", gather: str = "auto",
    device: str = "cpu", **planner_kw: Any,
) -> dict[str, Any]:  # fmt: skip
    """Closed-loop episodes on seeds ``seed …``; returns the summary with per-episode records.
    ``tracking_error`` is the environment's own target error (the Panda and Pusher: the largest
    joint error in rad; Meta-World by its mocap: metres from the hand to its target).
    ``envs`` > 1: that many environments in worker processes, planned for in one batched call
    (``sims.core.vector``; ``gather``: 'all', 'ready' or 'auto', see ``VectorLoop``); ``backend``: the
    planner's, 'torch' or 'onnxruntime'; ``device``: where its torch networks run; ``mode``:
    the planner's head, by default the checkpoint's own (``checkpoint_mode``)."""
    if policy not in POLICIES:
        raise SimConfigError(f"policy must be one of {POLICIES}, got {policy!r}")
    task = registry.check_task(task)
    if checkpoint is None and policy != "expert":
        checkpoint = default_checkpoint(task)
    mode = mode or checkpoint_mode(checkpoint)
    obs_kind = "state" if checkpoint is None else checkpoint_obs(checkpoint)
    # Pixel models need the camera; so do videos, except the Panda's (its plan view renders its own).
    camera = obs_kind == "pixels" or (bool(video) and registry.suite_of(task).name != "panda")
    if camera and not registry.has_camera(task):
        raise SimConfigError(f"{task} has no camera here: it runs state models only, without --video")
    image_size = checkpoint_image_size(checkpoint) if checkpoint and obs_kind == "pixels" else 64 if camera else 0
    if envs > 1:
        if video:
            raise SimConfigError("--video records one environment: run it with --envs 1")
        kw = {"gather": gather, "device": device, **planner_kw}
        results, gather = _run_vector(task, policy, episodes, seed, checkpoint, mode, progress, on_divergence, envs,
                                      image_size, backend, kw)  # fmt: skip
    else:
        results = _run_one(task, policy, episodes, seed, checkpoint, mode, video, progress, on_divergence, image_size,
                           backend, {"device": device, **planner_kw})  # fmt: skip
    return {
        "task": task, "policy": policy, "mode": mode if policy in ("planner", "open-loop") else None,
        "obs": obs_kind, "checkpoint": str(checkpoint) if checkpoint else None, "seed": seed, "envs": envs,
        **({"gather": gather} if envs > 1 else {}),
        **summarise(results), "video": video, "episodes_detail": [r.record() for r in results],
    }  # fmt: skip


def _run_vector(
    task: str, policy: str, episodes: int, seed: int, checkpoint: Any, mode: str, progress: bool,
    on_divergence: str, envs: int, image_size: int, backend: str, planner_kw: dict[str, Any],
) -> tuple[list[EpisodeResult], str]:  # fmt: skip
    """The episodes, and how their plans were gathered ('auto' resolved)."""
    from sims.core.vector import VectorLoop

    loop = VectorLoop(task, policy, checkpoint, mode, envs, image_size, backend, on_divergence, **planner_kw)
    bar = tqdm(total=episodes, desc=f"{policy} {task} ×{envs}", disable=not progress)
    done: list[EpisodeResult] = []

    def tick(result: EpisodeResult) -> None:
        done.append(result)
        bar.update(1)
        bar.set_postfix(success=f"{sum(x.success for x in done)}/{len(done)}")

    try:
        return loop.run(range(seed, seed + episodes), on_result=tick), loop.gather
    finally:
        bar.close()


def _run_one(
    task: str, policy: str, episodes: int, seed: int, checkpoint: Any, mode: str, video: str | None,
    progress: bool, on_divergence: str, image_size: int, backend: str, planner_kw: dict[str, Any],
) -> list[EpisodeResult]:  # fmt: skip
    env = registry.make_env(task, image_size=image_size)  # state models need no camera
    results: list[EpisodeResult] = []
    try:
        extra: dict[str, Any] = {"decode": True} if video else {}
        driver, world = make_driver(policy, env, checkpoint, mode, backend, **extra, **planner_kw)
        view = registry.make_view(env, world) if video else None
        bar = tqdm(range(episodes), desc=f"{policy} {task}", disable=not progress)
        for k in bar:
            results.append(run_episode(env, driver, seed + k, view=view, on_divergence=on_divergence))
            bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
        if view is not None:
            frames = [f for r in results for f in (r.frames + r.frames[-1:] * 10)]
            if frames:
                write_video(video or "", frames, fps=view.fps)
            view.close()
    finally:
        env.close()
    return results


def collect(
    task: str, episodes: int, out: str | Path, image_size: int = 64, seed: int = 0, keep_failures: bool = False,
    max_attempts: int | None = None, progress: bool = True, target_noise: float = 0.0,
    frame_rate: float | None = None, driver: str = "expert", checkpoint: str | Path | None = None,
    mode: str = "velocity", disturbances: str | None = None, takeover: tuple[float, float] | None = None,
    latency_ms: float | None = None, settle_frames: int = 0, seeds: Sequence[int] | None = None,
    target_noise_after: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Record ``episodes`` scripted-expert demonstrations of ``task`` into ``out`` (resumes a
    partial file; refuses one recorded with other settings). Attempt j uses seed ``seed + j``;
    failed attempts are skipped unless ``keep_failures``, diverged ones always. ``target_noise``
    > 0: DART demonstrations (see ``run_episode``), recorded in the file's ``env_args``;
    ``target_noise_after``: that noise from each episode's disturbance event on (with
    ``disturbances``), recorded beside it.
    ``frame_rate`` [Hz]: the Panda tasks' recording rate (20 by default); benchmark tasks
    record at their own. ``driver`` 'planner' or 'bc' (from ``checkpoint``, head ``mode``):
    the learnt policy drives and the scripted expert's targets at the states it reaches are
    recorded (DAgger); every episode is kept, failed ones too, since their states are the point.
    ``disturbances`` (comma-separated names of ``sims.core.disturbances``): episode k meets the
    (k mod n)-th of them, so the demonstrations show the expert recovering from each.
    ``takeover`` (a, b) [s], with a learnt ``driver``: the expert takes control at a time drawn
    uniformly in [a, b] for each seed and finishes the episode from the learner's states; those
    episodes are demonstrations again, so failed ones are skipped unless ``keep_failures``.
    ``latency_ms``: the compute time charged to each of the learner's plans instead of the
    measured one, so that the same seeds give the same file on any machine and load.
    ``settle_frames``: frames recorded after each episode's success, the driver going on (see
    ``run_episode``), so the demonstrations show the state held at the goal; in ``env_args``.
    ``seeds``: the attempts' seeds, strictly increasing, in place of ``seed, seed + 1, …`` (more
    demonstrations where a learnt policy fails: ``choose_seeds`` finds them by the start state)."""
    if seeds is not None:
        seeds = [int(s) for s in seeds]
        if not seeds or any(b <= a for a, b in itertools.pairwise(seeds)):
            raise SimConfigError(f"seeds must be a non-empty, strictly increasing list, got {seeds[:8]}…")
    if settle_frames < 0:
        raise SimConfigError(f"settle_frames counts frames recorded after success: >= 0, got {settle_frames}")
    check_target_noise(target_noise, target_noise_after)
    if target_noise_after is not None and not disturbances:
        raise SimConfigError(f"target_noise_after {target_noise_after} sets the noise after a disturbance's event: "
                             "give disturbances too")  # fmt: skip
    if takeover is not None:
        if driver == "expert":
            raise SimConfigError("takeover hands control from a learnt driver to the expert: give driver planner or bc")
        takeover = _takeover_window(takeover)
    if latency_ms is not None and (driver == "expert" or not (np.isfinite(latency_ms) and latency_ms >= 0)):
        raise SimConfigError(f"latency_ms charges a learnt driver's plans a fixed time >= 0 [ms]; got {latency_ms} "
                             f"with driver {driver!r}")  # fmt: skip
    task = registry.check_task(task)
    if image_size and not registry.has_camera(task):
        raise SimConfigError(f"{task} has no camera here: collect it with --image-size 0")
    kw: dict[str, Any] = {}
    if frame_rate is not None:
        if registry.suite_of(task).name != "panda":
            raise SimConfigError(f"{task} records at its own frame rate; leave out --frame-rate (got {frame_rate})")
        kw["frame_rate"] = frame_rate
    env = registry.make_env(task, image_size=image_size, **kw)
    try:
        env_args = {**env.env_args(), "target_noise": float(target_noise)}
        if target_noise_after is not None:  # absent otherwise, as in files written before the option
            env_args["target_noise_after"] = float(target_noise_after)
        if settle_frames:  # absent otherwise, as in files written before the option
            env_args["settle_frames"] = int(settle_frames)
        acting: Any = ExpertDriver(env)
        if driver != "expert":
            if driver not in ("planner", "bc"):
                raise SimConfigError(f"driver must be 'expert', 'planner' or 'bc', got {driver!r}")
            fixed: dict[str, Any] = {} if latency_ms is None else {"charged_latency_s": latency_ms / 1e3}
            learner, _ = make_driver(driver, env, checkpoint or default_checkpoint(task), mode, **fixed)
            acting, keep_failures = Labelled(learner, acting), keep_failures or takeover is None
            env_args["labelled"] = {"driver": driver, "mode": mode, "checkpoint": str(checkpoint or "shipped")}
            if latency_ms is not None:  # measured otherwise, as in files written before the option
                env_args["labelled"]["latency_ms"] = float(latency_ms)
            if takeover is not None:
                env_args["labelled"]["takeover_s"] = list(takeover)
        chosen = make_disturbances(disturbances) if disturbances else []
        if chosen:
            env_args["disturbances"] = [{"name": d.name, **d.describe()} for d in chosen]
        writer = EpisodeWriter(out, env_args, {"language_instruction": env.instruction, "task": env.task})

        def play(k: int) -> EpisodeResult:
            disturbance = chosen[k % len(chosen)] if chosen else None
            if takeover is not None:
                acting.takeover_s = takeover_time(k, takeover)
            return run_episode(env, acting, k, record=True, target_noise=target_noise, disturbance=disturbance,
                               settle_frames=settle_frames, target_noise_after=target_noise_after)  # fmt: skip

        desc = f"collect {task}" + (f" ({driver}, expert labels)" if driver != "expert" else "")
        return record_demos(play, writer, episodes, seed, keep_failures, max_attempts, progress, desc, seeds)
    finally:
        env.close()


def choose_seeds(
    task: str, where: str, first: int, count: int, scan: int, out: str | Path, progress: bool = True
) -> list[int]:  # fmt: skip
    """Seeds of ``task`` from ``first`` on whose first observation meets ``where``
    (``"KEY[i]<v,…"``, see ``sims.core.seeds``), written to ``out`` for ``collect(seeds=…)``."""
    conditions = parse_conditions(where)
    env = registry.make_env(registry.check_task(task), image_size=0)
    try:
        seeds, last = select_seeds(env, conditions, first, count, scan, progress)
    finally:
        env.close()
    rule = ",".join(str(c) for c in conditions)
    write_seeds(out, seeds, f"{task}: {len(seeds)} of seeds {first}-{last} whose first observation has {rule}")
    return seeds


def takeover_time(seed: int, window: tuple[float, float]) -> float:
    """When the expert takes over in episode ``seed`` of a ``collect --takeover A:B`` run [s]."""
    return float(np.random.default_rng([seed, 11]).uniform(*window))


def after_handover(src: str | Path, out: str | Path, min_frames: int = 20) -> int:
    """The episodes of a ``collect --takeover`` file from the expert's handover on, each
    re-timed to start at 0, into ``out``; episodes with fewer than ``min_frames`` frames left
    are dropped. Before the handover the frames hold the expert's labels at the learner's
    states (DAgger's); after it, the expert's own recovery from them. Returns the count."""
    reader = EpisodeReader(src)
    window = (_recorded(reader, "labelled") or {}).get("takeover_s")
    if window is None:
        raise SimConfigError(f"{src} was not recorded with collect --takeover: no handover to cut at")
    return _cut(reader, out, "after_handover", lambda ep: takeover_time(ep.seed, tuple(window)), "left", min_frames)


def after_goal_moved(src: str | Path, out: str | Path, min_frames: int = 20) -> int:
    """The episodes of a ``collect --disturbances goal`` file from the first frame after the
    goal moved on, each re-timed to start at 0, into ``out`` (fewer than ``min_frames`` frames
    left: dropped). A file records one goal per episode, where the expert ended; before the
    move the expert was heading for the old one, so those frames pair the recorded goal with
    motion toward another, and the goal position in the observed state jumps at the move.
    Returns the count."""
    reader = EpisodeReader(src)
    moved = [d for d in _recorded(reader, "disturbances") or [] if d.get("name") == "goal"]
    if not moved:
        raise SimConfigError(f"{src} was not recorded with collect --disturbances goal: no move to cut at")
    after = float(moved[0]["at_s"]) + 1e-6  # the frame at the move itself (recorded as 1.500000000000001 s) goes too
    return _cut(reader, out, "after_goal_moved", lambda ep: after, "right", min_frames)


def after_displaced(src: str | Path, out: str | Path, min_frames: int = 20) -> int:
    """The episodes of a ``collect --disturbances displace`` file from the frame that shows the
    object moved on (the expert's recovery), each re-timed to start at 0, into ``out``. The
    frames before it carry labels up to the head's horizon ahead, and those after the move
    are the expert's answer to a jump no observation before it shows. Returns the count."""
    reader = EpisodeReader(src)
    moved = [d for d in _recorded(reader, "disturbances") or [] if d.get("name") == "displace"]
    if not moved:
        raise SimConfigError(f"{src} was not recorded with collect --disturbances displace: no move to cut at")
    if reader.env_args.get("after_displaced"):
        raise SimConfigError(f"{src} is cut at the move already (after_displaced)")
    at = float(moved[0]["at_s"]) - 1e-6  # the frame at the move shows the object moved: it stays
    return _cut(reader, out, "after_displaced", lambda ep: at, "left", min_frames)


def with_object_velocity(src: str | Path, out: str | Path) -> int:
    """The episodes of a Pusher file recorded before Pusher observed ``object_vel``, with it
    added from the recorded object positions as the environment computes it
    (``sims.gym.pusher.object_velocity``), into ``out``. Only for files whose episodes start
    at their first frame (cut ones, ``after_goal_moved``, lack the frames before the cut: add
    the velocity first, then cut). Returns the count."""
    from sims.gym.pusher import TASK, object_velocity

    reader = EpisodeReader(src)
    cut = [tag for tag in CUT_TAGS if reader.env_args.get(tag)]
    if reader.env_args.get("env_name") != TASK or cut:
        raise SimConfigError(f"{src}: with_object_velocity takes an uncut {TASK} file (got {cut or 'another task'})")
    if Path(out).exists():
        raise SimConfigError(f"{out} exists: with_object_velocity writes a new file")
    frame_s = 1.0 / float(reader.env_args["frame_rate"])
    for ep in reader.episodes():  # checked before anything is written
        if ep.timestamps[0] != 0.0 or not np.allclose(np.diff(ep.timestamps), frame_s):
            raise SimConfigError(f"{src}: episode of seed {ep.seed} does not start at 0 s or skips frames")
    writer = EpisodeWriter(out, dict(reader.env_args), reader.problem_info)
    for ep in reader.episodes():
        vel = object_velocity(ep.obs["object_state"][:, :2], frame_s).astype(ep.obs["object_state"].dtype)
        writer.add(dataclasses.replace(ep, obs={**ep.obs, "object_vel": vel}))
    return writer.close()


CUT_TAGS = ("after_handover", "after_goal_moved", "after_displaced")  # env_args flags of files cut by ``_cut``


def _recorded(reader: EpisodeReader, key: str) -> Any:
    """A collection's recording ``key`` (its disturbances, its labelling), which a cut reads;
    a merged file whose inputs recorded different ones cannot say which episode had which."""
    if key in (reader.env_args.get("per_input") or {}):
        raise SimConfigError(f"{reader.path} merges collections recorded with different {key}: "
                             "cut each collection before merging them")  # fmt: skip
    return reader.env_args.get(key)


def _cut(
    reader: EpisodeReader, out: str | Path, tag: str, start: Callable[[Any], float], side: Literal["left", "right"],
    min_frames: int,
) -> int:  # fmt: skip
    """Every episode of ``reader`` from its first frame at (``side`` 'left') or after ('right')
    the time ``start(episode)`` [s] on, re-timed to start at 0, into the new file ``out``."""
    assert tag in CUT_TAGS, tag
    if Path(out).exists():
        raise SimConfigError(f"{out} exists: {tag} writes a new file")
    writer = EpisodeWriter(out, {**reader.env_args, tag: True}, reader.problem_info)
    for ep in reader.episodes():
        i = int(np.searchsorted(ep.timestamps, start(ep), side=side))
        if len(ep) - i >= min_frames:
            writer.add(dataclasses.replace(
                ep, obs={k: v[i:] for k, v in ep.obs.items()}, actions=ep.actions[i:], rewards=ep.rewards[i:],
                dones=ep.dones[i:], timestamps=ep.timestamps[i:] - ep.timestamps[i],
                states=None if ep.states is None else ep.states[i:]))  # fmt: skip
    return writer.close()


def _takeover_window(window: tuple[float, float]) -> tuple[float, float]:
    a, b = (float(x) for x in window)
    if not (np.isfinite(a) and np.isfinite(b) and 0 <= a <= b):
        raise SimConfigError(f"takeover must be a window a:b of simulated seconds with 0 <= a <= b, got {window}")
    return a, b
