"""Every suite by task prefix: the one place ``run``, ``collect``, ``bench suite`` and the
benchmarks find a task's environment.

A suite is a folder with a ``suite`` module offering ``check_task(task) -> str`` (the
canonical name, or ``UnknownTaskError``), ``make_env(task, image_size) -> LoopEnv`` (see
``sims.core.loop``), ``has_camera(task)``, ``make_view(env, world)`` (the video of an
episode) and ``SHIPPED`` (task → the name of its checkpoint in ``odeplan/checkpoints``).
Adding a suite is a folder plus one entry below; suite modules are imported only when a
task of theirs is asked for, so an optional dependency (Meta-World) costs nothing otherwise.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from sims.exceptions import UnknownTaskError


@dataclass(frozen=True)
class Suite:
    """name; prefix of its task names ('' for the Panda tasks); module: its ``suite`` module;
    tasks: the default set of ``bench suite``."""

    name: str
    prefix: str
    module: str
    tasks: tuple[str, ...]

    def load(self) -> ModuleType:
        return importlib.import_module(self.module)


SUITES = {
    "panda": Suite("panda", "", "sims.panda.suite", ("reach", "push", "pickplace", "drawer")),
    "metaworld": Suite(
        "metaworld",
        "metaworld:",
        "sims.metaworld.suite",
        ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "door-open-v3", "button-press-v3"),
    ),
    # Way (b): the tasks whose scripted policy still succeeds with the hand torque-driven.
    "metaworld-torque": Suite(
        "metaworld-torque", "metaworld-torque:", "sims.metaworld.suite", ("reach-v3", "drawer-open-v3")
    ),
    "gym": Suite("gym", "gym:", "sims.gym.suite", ("Pusher-v5",)),
}
TASK_HELP = "push, pickplace, reach, drawer, metaworld:<task>-v3, metaworld-torque:<task>-v3 or gym:Pusher-v5"


def suite_of(task: str) -> Suite:
    """The suite a task name belongs to, by its prefix (none: the Panda tasks)."""
    if ":" not in task:
        return SUITES["panda"]
    prefix = task.split(":", 1)[0] + ":"
    for suite in SUITES.values():
        if suite.prefix == prefix:
            return suite
    known = ", ".join(s.prefix for s in SUITES.values() if s.prefix)
    raise UnknownTaskError(f"unknown task {task!r}: no suite has the prefix {prefix!r} (known: {known}); {TASK_HELP}")


def check_task(task: str) -> str:
    """``task``'s canonical name; ``UnknownTaskError`` saying what exists otherwise."""
    suite = suite_of(task)
    try:
        name: str = suite.load().check_task(task)
    except UnknownTaskError as err:
        if suite.prefix:
            raise
        others = "metaworld:<task>-v3, metaworld-torque:<task>-v3 or gym:Pusher-v5"
        raise UnknownTaskError(f"{err} (the Panda tasks), or a task of another suite: {others}") from None
    return name


def make_env(task: str, image_size: int = 0, **kw: Any) -> Any:
    """The task's environment as the closed loop drives it (``sims.core.loop.LoopEnv``);
    ``kw``: settings of that suite's environments (the Panda's ``frame_rate``)."""
    return suite_of(task).load().make_env(check_task(task), image_size=image_size, **kw)


def has_camera(task: str) -> bool:
    return bool(suite_of(task).load().has_camera(task))


def shipped_name(task: str) -> str | None:
    """The name of the checkpoint odeplan ships for ``task``, if any."""
    shipped: dict[str, str] = suite_of(task).load().SHIPPED
    return shipped.get(task)


def make_view(env: Any, world: Any) -> Any:
    return suite_of(env.task).load().make_view(env, world)


def suite_tasks(suite: str, tasks: str | None = None) -> list[str]:
    """The task names of ``suite`` (comma-separated ``tasks``, or its default set), checked."""
    if suite not in SUITES:
        raise UnknownTaskError(f"unknown suite {suite!r}; expected one of {', '.join(SUITES)}")
    entry = SUITES[suite]
    names = [t.strip() for t in tasks.split(",") if t.strip()] if tasks else list(entry.tasks)
    names = [n if n.startswith(entry.prefix) else entry.prefix + n for n in names]
    for name in names:
        check_task(name)  # an unknown name fails here, before anything is trained
    return names
