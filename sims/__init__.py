"""MuJoCo tasks for a torque-controlled Panda as gymnasium environments.

Registered ids: ``odeplan/Reach-v0``, ``odeplan/Push-v0``, ``odeplan/PickPlace-v0``,
``odeplan/Drawer-v0`` (torque actions at 500 Hz). ``make_env(task)`` gives the
same environment wrapped by ``TargetTracking`` (proprioceptive targets at frame
rate, followed by the QP tracker).
"""

from __future__ import annotations

import os

# Off-screen rendering without a display; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any

import gymnasium as gym

from sims.env import Goal, PandaEnv
from sims.exceptions import EpisodeFileError, InvalidActionError, SimError, UnknownTaskError
from sims.tasks import TASKS, make_task
from sims.tracking import TargetTracking

ENV_IDS = {
    "reach": "odeplan/Reach-v0",
    "push": "odeplan/Push-v0",
    "pickplace": "odeplan/PickPlace-v0",
    "drawer": "odeplan/Drawer-v0",
}

for _task, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="sims.env:PandaEnv", kwargs={"task": _task})


def make_env(task: str, image_size: int = 64, frame_rate: float = 20.0, **kwargs: Any) -> TargetTracking:
    """The task's environment taking proprioceptive targets (see ``TargetTracking``)."""
    return TargetTracking(PandaEnv(task, image_size=image_size, **kwargs), frame_rate=frame_rate)


__all__ = [
    "ENV_IDS",
    "TASKS",
    "EpisodeFileError",
    "Goal",
    "InvalidActionError",
    "PandaEnv",
    "SimError",
    "TargetTracking",
    "UnknownTaskError",
    "make_env",
    "make_task",
]
