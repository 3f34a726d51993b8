"""The Gymnasium suite as the registry sees it: ``gym:Pusher-v5``."""

from __future__ import annotations

from typing import Any

from sims.exceptions import SimConfigError, UnknownTaskError

PREFIX = "gym:"
TASKS = ("Pusher-v5",)
SHIPPED = {"gym:Pusher-v5": "pusher"}


def check_task(task: str) -> str:
    if task.removeprefix(PREFIX) not in TASKS or not task.startswith(PREFIX):
        raise UnknownTaskError(
            f"unknown Gymnasium task {task!r}; expected one of {', '.join(PREFIX + t for t in TASKS)}"
        )
    return task


def has_camera(task: str) -> bool:
    return False


def make_env(task: str, image_size: int = 0) -> Any:
    from sims.core.frame_env import FrameLoop
    from sims.gym.pusher import PusherEnv

    check_task(task)
    return FrameLoop(PusherEnv(image_size=image_size))


def make_view(env: Any, world: Any) -> Any:
    raise SimConfigError(f"{env.task} has no camera here: it runs state models only, without --video")
