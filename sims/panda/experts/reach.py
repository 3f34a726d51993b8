"""Reach: the gripper to the target point."""

from __future__ import annotations

import numpy as np

from sims.panda.experts.base import Expert, Waypoint


class ReachExpert(Expert):
    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        return Waypoint(obs["object_state"][:3], speed=0.3)
