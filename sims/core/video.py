"""Writing closed-loop videos (atomically), and the plain camera view of a suite without a plan view."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np


class View(Protocol):
    """Makes the video frames of an episode: ``frame(driver)`` every ``every`` control steps."""

    every: int
    fps: float

    def frame(self, driver: Any) -> np.ndarray | None: ...
    def close(self) -> None: ...


class ObservationView:
    """The policy's own camera (``agentview_rgb`` of the newest observation), one frame per frame."""

    def __init__(self, env: Any, fps: float) -> None:
        self.env, self.every, self.fps = env, 1, fps

    def frame(self, driver: Any) -> np.ndarray | None:
        return self.env.observe().get("agentview_rgb")

    def close(self) -> None:
        pass


def write_video(path: str | Path, frames: list[Any], fps: float = 20.0) -> None:
    """Atomically: a temporary file renamed over ``path``."""
    import imageio.v2 as imageio

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    imageio.mimsave(tmp, frames, fps=fps, macro_block_size=1)
    tmp.replace(out)
