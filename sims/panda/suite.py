"""The Panda suite as the registry sees it: task names without a prefix (``push``, …)."""

from __future__ import annotations

from typing import Any

from sims.exceptions import UnknownTaskError
from sims.panda.tasks import TASKS

# Tasks with a checkpoint shipped in odeplan/checkpoints/<name>-state.
SHIPPED = {"push": "push", "pickplace": "pickplace"}


def check_task(task: str) -> str:
    if task not in TASKS:
        raise UnknownTaskError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
    return task


def has_camera(task: str) -> bool:
    return True


def make_env(task: str, image_size: int = 0, frame_rate: float = 20.0) -> Any:
    from sims.panda.loop_env import PandaLoop

    return PandaLoop(check_task(task), image_size=image_size, frame_rate=frame_rate)


def make_view(env: Any, world: Any) -> Any:
    """The video of a closed-loop episode: the scene beside where the plan in force puts the arm."""
    from sims.panda.plan_view import PlanView

    return PlanView(env.env, world)
