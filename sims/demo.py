"""The closed-loop demo: episodes of a task with a video and a summary.

Until a trained world-model checkpoint ships, the demo drives the arm with
the scripted expert through the same path the planner will use: proprioceptive
targets at 20 Hz, the QP tracker at 500 Hz, MuJoCo physics.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.collect import rollout
from sims.env import PandaEnv
from sims.tracking import TargetTracking


def _label(frame: np.ndarray, success: bool) -> np.ndarray:
    """A coloured bar under the frame: green once the task is solved."""
    bar = np.zeros((8, frame.shape[1], 3), dtype=np.uint8)
    bar[:] = (40, 190, 60) if success else (90, 90, 90)
    return np.concatenate([frame, bar], axis=0)


def run_demo(
    task: str = "push", episodes: int = 3, video: str | None = "runs/demo.mp4", seed: int = 1000, progress: bool = True
) -> dict[str, Any]:
    env = TargetTracking(PandaEnv(task, image_size=64, render_mode="rgb_array" if video else None))
    records = []
    frames: list[np.ndarray] = []
    start = time.perf_counter()
    for k in tqdm(range(episodes), desc=f"demo {task}", disable=not progress):
        result = rollout(env, seed + k, keep_frames=bool(video))
        ep = result.episode
        records.append(
            {
                "seed": seed + k,
                "success": ep.success,
                "time_s": float(ep.timestamps[-1]),
                "limit_violations": result.limit_violations,
                "tracking_error_rad": result.tracking_error,
                "qp_status": dict(result.qp_status),
                "solve_us_median": float(np.median(result.solve_us)),
            }
        )
        if video:
            n = len(result.frames)
            frames += [_label(f, ep.success and i == n - 1) for i, f in enumerate(result.frames)]
            frames += [_label(result.frames[-1], ep.success)] * 10
    wall = time.perf_counter() - start
    env.close()
    if video and frames:
        import imageio.v2 as imageio

        out = Path(video)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.stem + ".tmp" + out.suffix)
        imageio.mimsave(tmp, list(np.stack(frames)), fps=20, macro_block_size=1)
        tmp.replace(out)
    sim = sum(r["time_s"] for r in records)
    return {
        "task": task,
        "policy": "expert",
        "episodes": episodes,
        "success_rate": float(np.mean([r["success"] for r in records])),
        "limit_violations": int(sum(r["limit_violations"] for r in records)),
        "sim_seconds": sim,
        "wall_seconds": wall,
        "realtime_factor": sim / wall,
        "video": str(video) if video else None,
        "episodes_detail": records,
    }
