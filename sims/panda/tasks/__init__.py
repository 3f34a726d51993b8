"""The task registry: one file per task, looked up by name."""

from __future__ import annotations

from sims.exceptions import UnknownTaskError
from sims.panda.tasks.base import GoalPose, Task
from sims.panda.tasks.drawer import Drawer
from sims.panda.tasks.pickplace import PickPlace
from sims.panda.tasks.push import Push
from sims.panda.tasks.reach import Reach

TASKS: dict[str, type[Task]] = {"reach": Reach, "push": Push, "pickplace": PickPlace, "drawer": Drawer}


def make_task(name: str) -> Task:
    key = name.lower().replace("-", "").replace("_", "")
    if key not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}; expected one of {sorted(TASKS)}")
    return TASKS[key]()


__all__ = ["TASKS", "GoalPose", "Task", "make_task"]
