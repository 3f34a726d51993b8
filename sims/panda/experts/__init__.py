"""Scripted experts of the Panda tasks, one per task (see ``base`` for how they act)."""

from __future__ import annotations

from sims.exceptions import UnknownTaskError
from sims.panda.env import PandaEnv
from sims.panda.experts.base import Expert, Waypoint
from sims.panda.experts.drawer import DrawerExpert
from sims.panda.experts.pickplace import PickPlaceExpert
from sims.panda.experts.push import PushExpert
from sims.panda.experts.reach import ReachExpert

EXPERTS: dict[str, type[Expert]] = {
    "reach": ReachExpert,
    "push": PushExpert,
    "pickplace": PickPlaceExpert,
    "drawer": DrawerExpert,
}


def make_expert(env: PandaEnv, frame_rate: float = 20.0) -> Expert:
    """The scripted expert of ``env``'s task."""
    expert = EXPERTS.get(env.task.name)
    if expert is None:
        raise UnknownTaskError(f"no scripted expert for task {env.task.name!r}; experts exist for {sorted(EXPERTS)}")
    return expert(env, frame_rate)


__all__ = [
    "EXPERTS",
    "DrawerExpert",
    "Expert",
    "PickPlaceExpert",
    "PushExpert",
    "ReachExpert",
    "Waypoint",
    "make_expert",
]
