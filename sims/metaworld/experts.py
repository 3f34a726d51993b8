"""Scripted experts for Meta-World tasks: Meta-World's own policies, except where one of them
leads a learnt policy into a state it cannot leave.

door-open-v3. Meta-World's policy flies toward a point 20 cm above the handle and starts
down as soon as the hand is within 12 cm (horizontally) of a point 5 cm in front of it,
aiming 1 cm behind the handle. The hand then descends while still up to 7 cm in front of
the handle, and clears it only because it is moving fast and high. A learnt policy whose
hand runs 3–4 cm lower on the way (the planner on the seeds whose handle starts in the
corner x < 0.215 m, y > 0.705 m of its range) lands its fingers on the handle's front face
and stays pressed there, and from that state Meta-World's policy also says "forward and
down", so its labels cannot teach a way out. ``DoorOpenExpert`` flies to the approach point
until the hand is within ``FRONT`` of the handle's x, from any state in front of the handle
(so from the pressed one it goes up and over); from there on (dropping behind the handle,
then pulling the door with the hand hooked on its far side, at most 2.3 cm short of
the handle's x once the door moves, over the 1000 demonstrations of the robust recipe) it is
Meta-World's policy unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

FRONT = 0.04  # [m] the hand counts as in front of the handle when its x is this far short of it
ABOVE = np.array([0.01, 0.02, 0.2])  # [m] Meta-World's approach point, from the handle
GAIN = 25.0  # Meta-World's proportional gain from position error to mocap action


class DoorOpenExpert:
    """Meta-World's door-open policy with the approach kept above the handle (module doc)."""

    def __init__(self, base: Any) -> None:
        self.base = base

    def get_action(self, raw: np.ndarray) -> np.ndarray:
        raw = np.array(raw, dtype=np.float64)  # Meta-World's policies shift the handle in the array they get
        hand, handle = raw[:3], raw[4:7]
        if hand[0] >= handle[0] - FRONT:
            return np.asarray(self.base.get_action(raw), dtype=np.float64)
        action = np.empty(4)
        action[:3] = GAIN * (handle + ABOVE - hand)
        action[3] = 1.0
        return action


def expert_for(name: str, base: Any) -> Any:
    """The scripted expert of Meta-World task ``name`` (e.g. 'door-open-v3'), built on ``base``,
    Meta-World's own policy for it."""
    if name == "door-open-v3":
        return DoorOpenExpert(base)
    return base
