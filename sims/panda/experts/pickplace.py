"""PickPlace: the cube grasped, carried over the plate and released on it."""

from __future__ import annotations

import numpy as np

from sims.panda.experts.base import CLOSED, OPEN, SAFE_Z, Expert, Waypoint, near
from sims.panda.tasks.pickplace import HALF as CUBE_HALF
from sims.panda.tasks.pickplace import PLATE_TOP


def _grasp_yaw(yaw: float) -> float:
    """The gripper yaw in [−π/4, π/4] that lines the fingers up with a cube's faces."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


class PickPlaceExpert(Expert):
    """Above the cube, open, descend, close, lift, carry over the plate, lower, release."""

    first_phase = "above"

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee, grip = obs["object_state"], obs["ee_pos"], float(obs["gripper_states"].sum())
        cube, plate = s[:3], s[4:6]
        yaw = _grasp_yaw(float(s[3]))
        p = self.phase
        if p == "above":
            if near(ee[:2], cube[:2], 0.008) and self.timer > 3:
                self.go("descend")
            return Waypoint(np.array([*cube[:2], SAFE_Z]), yaw, OPEN)
        if p == "descend":
            if ee[2] < cube[2] + 0.008:
                self.go("grasp")
            return Waypoint(np.array([*cube[:2], cube[2]]), yaw, OPEN, speed=0.15)
        if p == "grasp":
            if self.timer > 8:
                self.go("lift")
            return Waypoint(np.array([*cube[:2], cube[2]]), yaw, CLOSED)
        held = grip > CUBE_HALF and cube[2] > CUBE_HALF + 0.01
        if p == "lift":
            if ee[2] > SAFE_Z - 0.01:
                self.go("carry" if held else "above")
            return Waypoint(np.array([*ee[:2], SAFE_Z + 0.03]), yaw, CLOSED, speed=0.2)
        if p == "carry":
            if not held:
                self.go("above")
            elif near(ee[:2], plate, 0.008):
                self.go("lower")
            return Waypoint(np.array([*plate, SAFE_Z + 0.03]), yaw, CLOSED)
        if p == "lower":
            if cube[2] < PLATE_TOP + CUBE_HALF + 0.006:
                self.go("release")
            return Waypoint(np.array([*plate, PLATE_TOP + CUBE_HALF + 0.002]), yaw, CLOSED, speed=0.15)
        if p == "release":
            if self.timer > 6:
                self.go("retreat")
            return Waypoint(np.array([*plate, PLATE_TOP + CUBE_HALF + 0.002]), yaw, OPEN)
        return Waypoint(np.array([*plate, SAFE_Z]), yaw, OPEN)
