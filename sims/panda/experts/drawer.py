"""Drawer: the handle grasped from above and pulled toward the robot."""

from __future__ import annotations

import numpy as np

from sims.panda.experts.base import CLOSED, HANDLE_OPEN, Expert, Waypoint, near

ABOVE_HANDLE = np.array([0.0, 0.0, 0.08])  # [m]
PULL = np.array([-0.06, 0.0, 0.0])  # [m] lead of the pull waypoint, toward the robot


class DrawerExpert(Expert):
    """Over the handle with the fingers across the bar, down, close, pull back."""

    first_phase = "approach"
    yaw = np.pi / 2

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee = obs["object_state"], obs["ee_pos"]
        handle = s[:3]
        p = self.phase
        if p == "approach":
            if near(ee, handle + ABOVE_HANDLE, 0.01) and abs(self.yaw_cmd - self.yaw) < 0.05:
                self.go("descend")
            return Waypoint(handle + ABOVE_HANDLE, self.yaw, HANDLE_OPEN)
        if p == "descend":
            if near(ee, handle, 0.008) or (self.timer > 30 and near(ee, handle, 0.015)):
                self.go("grasp")
            return Waypoint(handle, self.yaw, HANDLE_OPEN, speed=0.1)
        if p == "grasp":
            if self.timer > 8:
                self.go("pull")
            return Waypoint(handle, self.yaw, CLOSED)
        if not near(ee, handle, 0.03):  # slipped off the handle: start over
            self.go("approach")
        return Waypoint(handle + PULL, self.yaw, CLOSED, speed=0.12)
