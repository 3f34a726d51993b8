"""An episode's goal, as every suite gives it after ``reset``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
