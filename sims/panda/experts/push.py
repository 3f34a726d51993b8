"""Push: the block to the target region, pushed from behind on the line to it."""

from __future__ import annotations

import numpy as np

from sims.panda.experts.base import SAFE_Z, Expert, Waypoint, near
from sims.panda.tasks.push import HALF as BLOCK_HALF
from sims.panda.tasks.push import HALF_HEIGHT as BLOCK_HALF_HEIGHT


class PushExpert(Expert):
    """Get behind the block on the line to the target, lower, push; realign when off the line."""

    first_phase = "approach"
    push_z = 0.02  # [m]
    standoff = BLOCK_HALF * np.sqrt(2) + 0.025  # [m] clear of the block's corners

    def waypoint(self, obs: dict[str, np.ndarray]) -> Waypoint:
        s, ee = obs["object_state"], obs["ee_pos"]
        block, target = s[:2], s[4:6]
        d = target - block
        u = d / max(float(np.linalg.norm(d)), 1e-9)
        behind = block - u * self.standoff
        # The hand is long along the finger axis: keep that axis across the push.
        yaw = float((np.arctan2(u[1], u[0]) + np.pi / 2) % np.pi - np.pi / 2)
        rel = ee[:2] - block
        along = float(rel @ u)
        lateral = float(np.linalg.norm(rel - along * u))
        if self.phase == "push":
            if lateral > 0.02 or along > -BLOCK_HALF or obs["object_state"][2] > 1.5 * BLOCK_HALF_HEIGHT:
                self.go("lift")
            else:
                return Waypoint(np.array([*(block + u * 0.05), self.push_z]), yaw, speed=0.1)
        if self.phase == "lift":
            if ee[2] > SAFE_Z - 0.02:
                self.go("approach")
            return Waypoint(np.array([*ee[:2], SAFE_Z]), yaw)
        if self.phase == "approach":
            if near(ee[:2], behind, 0.01) and abs(self.yaw_cmd - yaw) < 0.1:
                self.go("descend")
            return Waypoint(np.array([*behind, SAFE_Z]), yaw)
        # descend
        if ee[2] < self.push_z + 0.01:
            self.go("push")
        if not near(ee[:2], behind, 0.02):
            self.go("approach")
        return Waypoint(np.array([*behind, self.push_z]), yaw, speed=0.15)
