"""``odeplan bench envs``: closed-loop throughput against the number of environments.

The same seeds run with one environment in the main process (``--envs 1``, the loop of
``odeplan run``) and then with N environments in worker processes, planned for in batches
(``sims.core.vector``). Per N: episodes per minute of wall time, the speed-up over one
environment (timed before and after the others, their mean), the success rate, the mean
batch size of the plans and how many episodes equal their one-environment run exactly (the
same control steps, success, time and tracking error, bit for bit), for plans gathered from
every environment ('all') and from those ready ('ready'). Beside them, the ceiling of this
machine: as many plain one-environment processes as it has CPU cores, sharing nothing, on the
same seeds ('independent'). On two cores that is not 2×: each loop runs slower while the
other core is busy too.
A fixed charged latency (``latency_ms``) keeps the episodes independent
of the machine's load; on ONNX Runtime they then match one environment exactly.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.core.loop import EpisodeResult, summarise
from sims.exceptions import SimConfigError, SimError


def _same(a: EpisodeResult, b: EpisodeResult) -> bool:
    return (a.success, a.time_to_success, a.control_steps, a.tracking_error) == (
        b.success, b.time_to_success, b.control_steps, b.tracking_error,
    )  # fmt: skip


def _ticker(bar: Any) -> Any:
    return lambda _result: bar.update(1)


def _independent_share(
    spec: tuple[str, str, str, Any, str, dict[str, Any], int], seeds: list[int], start: Any, out: Any
) -> None:  # fmt: skip
    """One of the independent processes: set up, wait for the others, run ``seeds`` with one
    environment and send back (wall time, results)."""
    from sims import registry
    from sims.core.drivers import make_driver
    from sims.core.loop import run_episode

    task, policy, mode, checkpoint, backend, fixed, image_size = spec
    env = registry.make_env(task, image_size=image_size)
    try:
        driver, _ = make_driver(policy, env, checkpoint, mode, backend, **fixed)
        start.wait(timeout=600)  # a sibling that failed to start breaks the barrier instead of hanging it
        begin = time.perf_counter()
        results = [run_episode(env, driver, s) for s in seeds]
        for r in results:
            r.frames = []
        out.put((time.perf_counter() - begin, results))
    finally:
        env.close()


def independent_processes(
    spec: tuple[str, str, str, Any, str, dict[str, Any], int], seeds: list[int], processes: int
) -> tuple[float, list[EpisodeResult]]:  # fmt: skip
    """The machine's own ceiling for N environments: ``processes`` plain one-environment loops
    (``odeplan run`` each, its seeds dealt round-robin), nothing shared, started together once
    each has built its environment and planner. (The slowest one's wall time [s], the results
    in seed order.)"""
    ctx = mp.get_context("spawn")  # a fresh interpreter each: no torch state carried over a fork
    start, out = ctx.Barrier(processes), ctx.Queue()
    shares = [seeds[i::processes] for i in range(processes)]
    procs = [ctx.Process(target=_independent_share, args=(spec, share, start, out)) for share in shares if share]
    for proc in procs:
        proc.start()
    parts: list[tuple[float, list[EpisodeResult]]] = []
    try:
        while len(parts) < len(procs):
            try:
                parts.append(out.get(timeout=2))
            except queue.Empty:
                dead = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise SimError(f"an independent one-environment process failed (exit code {dead[0]})") from None
    finally:
        for proc in procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
    by_seed = {r.seed: r for _, results in parts for r in results}
    return max(w for w, _ in parts), [by_seed[s] for s in seeds]


def bench_envs(
    task: str = "push", policy: str = "planner", mode: str | None = None, checkpoint: str | Path | None = None,
    envs: tuple[int, ...] = (1, 8, 32), episodes: int = 32, seed: int = 1000, latency_ms: float | None = 4.0,
    backend: str = "torch", gathers: tuple[str, ...] = ("all", "ready"), progress: bool = True,
    independent: int | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Episodes per minute for each N in ``envs``, with each way of gathering plans in
    ``gathers`` (``sims.core.vector.run_many``), on seeds ``seed …`` (see the module docstring),
    and the ceiling the cores give: ``independent`` plain one-environment processes sharing
    nothing (one per CPU core by default; 0: not timed)."""
    from sims import registry
    from sims.core.drivers import checkpoint_image_size, checkpoint_mode, make_driver
    from sims.core.loop import run_episode
    from sims.core.vector import VectorLoop
    from sims.runs import default_checkpoint

    if not envs or min(envs) < 1:
        raise SimConfigError(f"envs must be environment counts >= 1, got {envs}")
    task = registry.check_task(task)
    if checkpoint is None and policy != "expert":
        checkpoint = default_checkpoint(task)
    mode = mode or checkpoint_mode(checkpoint)
    image_size = 0 if checkpoint is None else checkpoint_image_size(checkpoint)
    fixed: dict[str, Any] = {} if latency_ms is None else {"charged_latency_s": latency_ms / 1e3}
    seeds = list(range(seed, seed + episodes))
    rows: dict[str, Any] = {}
    reference: list[EpisodeResult] | None = None
    # One environment first and again last: this machine's speed drifts by tens of per cent
    # within minutes, so the speed-ups are against the mean of the two.
    runs = [(1, "all")] + [(n, g) for n in sorted(set(envs) - {1}) for g in gathers] + [(1, "again")]
    one_walls: list[float] = []
    for n, gather in runs:
        bar = tqdm(total=episodes, desc=f"{policy} {task} ×{n} {gather}", disable=not progress)
        start = time.perf_counter()
        batches: list[int] = []
        if n == 1:
            env = registry.make_env(task, image_size=image_size)
            try:
                driver, _ = make_driver(policy, env, checkpoint, mode, backend, **fixed)
                results = []
                for s in seeds:
                    results.append(run_episode(env, driver, s))
                    bar.update(1)
            finally:
                env.close()
        else:
            loop = VectorLoop(task, policy, checkpoint, mode, n, image_size, backend=backend, gather=gather, **fixed)
            results = loop.run(seeds, on_result=_ticker(bar))
            batches = [] if loop.server is None else loop.server.batches
        wall = time.perf_counter() - start
        bar.close()
        if n == 1:
            one_walls.append(wall)
            if reference is not None:  # the second baseline: its episodes are the first's
                rows["1"]["wall_s_again"] = wall
                rows["1"]["same_again"] = sum(_same(a, b) for a, b in zip(results, reference, strict=True))
                continue
        reference = reference or results
        summary = summarise(results)
        rows["1" if n == 1 else f"{n} {gather}"] = {
            "envs": n,
            "gather": gather if n > 1 else None,
            "wall_s": wall,
            "episodes_per_min": episodes / wall * 60.0,
            "success_rate": summary["success_rate"],
            "mean_batch": float(np.mean(batches)) if batches else 1.0,
            "same_as_one_env": sum(_same(a, b) for a, b in zip(results, reference, strict=True)),
        }
    cores = (os.cpu_count() or 1) if independent is None else independent
    if cores > 1:
        spec = (task, policy, mode, checkpoint, backend, fixed, image_size)
        wall, results = independent_processes(spec, seeds, cores)
        assert reference is not None
        rows[f"{cores} independent"] = {
            "envs": cores, "gather": "independent", "wall_s": wall, "episodes_per_min": episodes / wall * 60.0,
            "success_rate": summarise(results)["success_rate"], "mean_batch": 1.0,
            "same_as_one_env": sum(_same(a, b) for a, b in zip(results, reference, strict=True)),
        }  # fmt: skip
    rows["1"]["episodes_per_min"] = one = episodes / float(np.mean(one_walls)) * 60.0
    for row in rows.values():
        row["speedup"] = row["episodes_per_min"] / one
    return {
        "task": task, "policy": policy, "mode": mode if policy != "expert" else None, "backend": backend,
        "episodes": episodes, "seed": seed, "latency": "measured" if latency_ms is None else f"fixed {latency_ms} ms",
        "rows": rows,
    }  # fmt: skip
