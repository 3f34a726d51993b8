"""The Panda suite: a torque-controlled Franka Panda on a table, four tasks, scripted experts.

Registered gymnasium ids: ``odeplan/Reach-v0``, ``odeplan/Push-v0``, ``odeplan/PickPlace-v0``,
``odeplan/Drawer-v0`` (torque actions at 500 Hz). ``make_tracking_env(task)`` gives the same
environment wrapped by ``TargetTracking`` (proprioceptive targets at frame rate, followed
by the QP tracker); the closed loop drives ``loop_env.PandaLoop``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sims.panda.env import PandaEnv
from sims.panda.tasks import TASKS, make_task
from sims.panda.tracking import TargetTracking

ENV_IDS = {
    "reach": "odeplan/Reach-v0",
    "push": "odeplan/Push-v0",
    "pickplace": "odeplan/PickPlace-v0",
    "drawer": "odeplan/Drawer-v0",
}

for _task, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="sims.panda.env:PandaEnv", kwargs={"task": _task})


def make_tracking_env(task: str, image_size: int = 64, frame_rate: float = 20.0, **kwargs: Any) -> TargetTracking:
    """The task's gymnasium environment taking proprioceptive targets (see ``TargetTracking``)."""
    return TargetTracking(PandaEnv(task, image_size=image_size, **kwargs), frame_rate=frame_rate)


__all__ = ["ENV_IDS", "TASKS", "PandaEnv", "TargetTracking", "make_task", "make_tracking_env"]
