"""The one-command demo: the ODEWorld planner on the shipped checkpoint, in closed loop.

A few episodes of the default task (Push): the planner replans every Δτ = 0.05 from
the newest observation, the inverse-dynamics head turns its subgoals into joint
and gripper targets, the QP tracker follows them at 500 Hz in MuJoCo. It prints
success and timing and writes a video (the scene beside where the current plan
puts the arm) and a JSON summary.
"""

from __future__ import annotations

from typing import Any

from sims.runs import run


def run_demo(
    task: str = "push", episodes: int = 3, video: str | None = "runs/demo.mp4", seed: int = 1000,
    checkpoint: str | None = None, progress: bool = True, mode: str | None = None,
) -> dict[str, Any]:  # fmt: skip
    """``mode``: how the head reads the plan; by default the checkpoint's own, the one its
    report-seed figures were measured with (``sims.core.drivers.checkpoint_mode``)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one core plans; small models gain nothing from more
    try:
        return run(task, "planner", episodes, seed, checkpoint, mode=mode, video=video, progress=progress)
    finally:
        torch.set_num_threads(threads)
