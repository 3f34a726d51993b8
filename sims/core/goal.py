"""An episode's goal, as every suite gives it after ``reset``."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sims.exceptions import SimConfigError


@dataclass(frozen=True)
class Goal:
    """image: (H, W, 3) uint8 or None; state: the observation dict at the goal; instruction."""

    image: np.ndarray | None
    state: dict[str, np.ndarray]
    instruction: str

    def observation(self) -> dict[str, np.ndarray]:
        """The goal as an observation dict (its image under ``agentview_rgb``)."""
        obs = dict(self.state)
        if self.image is not None:
            obs["agentview_rgb"] = self.image
        return obs


class GoalMemo:
    """Goals found by playing the scripted expert from a seed, kept by seed.

    Benchmarks play the same seeds once per disturbance family; a suite whose goal is the
    state its expert ends in (Pusher, Meta-World) would otherwise replay a whole expert
    episode at every reset. The expert's episode from a seed is deterministic, so a kept
    goal is the one it would find again. Each call returns a copy: a goal moved
    mid-episode leaves the kept one as the expert found it. The ``size`` newest are kept.
    """

    def __init__(self, find: Callable[[int], Goal], size: int = 256) -> None:
        if size < 1:
            raise SimConfigError(f"a goal memo keeps at least one goal, got size {size}")
        self.find, self.size = find, size
        self._goals: OrderedDict[int, Goal] = OrderedDict()

    def __call__(self, seed: int) -> Goal:
        seed = int(seed)
        goal = self._goals.get(seed)
        if goal is None:
            goal = self._goals[seed] = _copy(self.find(seed))
            while len(self._goals) > self.size:
                self._goals.popitem(last=False)
        else:
            self._goals.move_to_end(seed)
        return _copy(goal)


def _copy(goal: Goal) -> Goal:
    image = None if goal.image is None else goal.image.copy()
    return Goal(image, {k: np.array(v, copy=True) for k, v in goal.state.items()}, goal.instruction)
