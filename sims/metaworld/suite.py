"""The two Meta-World drivings as the registry sees them: ``metaworld:<task>-v3`` (its mocap)
and ``metaworld-torque:<task>-v3`` (joint torques from the QP tracker)."""

from __future__ import annotations

from typing import Any

from sims.exceptions import UnknownTaskError

MOCAP, TORQUE = "metaworld:", "metaworld-torque:"
SHIPPED: dict[str, str] = {}  # no Meta-World checkpoint ships


def check_task(task: str) -> str:
    from sims.metaworld.mocap import metaworld_name

    for prefix in (TORQUE, MOCAP):
        if task.startswith(prefix):
            metaworld_name(MOCAP + task.removeprefix(prefix))
            return task
    raise UnknownTaskError(
        f"unknown Meta-World task {task!r}; expected metaworld:<task>-v3 or metaworld-torque:<task>-v3"
    )


def has_camera(task: str) -> bool:
    return True


def make_env(task: str, image_size: int = 0) -> Any:
    from sims.core.frame_env import FrameLoop

    check_task(task)
    if task.startswith(TORQUE):
        from sims.metaworld.torque import TorqueSawyerEnv

        return FrameLoop(TorqueSawyerEnv(task, image_size=image_size))
    from sims.metaworld.mocap import MetaWorldEnv

    return FrameLoop(MetaWorldEnv(task, image_size=image_size))


def make_view(env: Any, world: Any) -> Any:
    """The video of a closed-loop episode: the policy's camera."""
    from sims.core.video import ObservationView

    return ObservationView(env, fps=env.frame_rate / 2)
