"""Off-screen camera frames of a MuJoCo model, cheap enough for observations."""

from __future__ import annotations

import atexit
import weakref

import mujoco
import numpy as np

from sims.exceptions import SimError

_OPEN_RENDERERS: weakref.WeakSet[Renderer] = weakref.WeakSet()
_EXIT_HOOK: list[bool] = []


def _close_renderers() -> None:
    """Free GL contexts before the EGL display goes away at interpreter exit."""
    for r in list(_OPEN_RENDERERS):
        r.close()


class Renderer:
    """Frames (size, size, 3) uint8 from ``camera``, shadows, reflections and skybox off (for speed)."""

    def __init__(self, model: mujoco.MjModel, size: int, camera: str) -> None:
        try:
            self._renderer = mujoco.Renderer(model, size, size)
        except Exception as err:
            raise SimError(
                f"cannot create an off-screen renderer ({err}); set MUJOCO_GL=egl before mujoco is first "
                "imported, or pass image_size=0 for observations without images"
            ) from err
        _OPEN_RENDERERS.add(self)
        if not _EXIT_HOOK:  # after the GL back-end's own exit hook, so that ours runs first
            atexit.register(_close_renderers)
            _EXIT_HOOK.append(True)
        flags = self._renderer.scene.flags
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
        ):
            flags[flag] = 0
        self.camera = camera

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
        _OPEN_RENDERERS.discard(self)
