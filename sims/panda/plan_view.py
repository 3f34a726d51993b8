"""Videos of Panda closed-loop episodes: the scene beside what the plan in force shows.

``PlanView`` renders, for every video frame, the overview camera beside the arm posed at
the plan's last target (state models) or the frame decoded from the plan's last subgoal
(pixel models).
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from sims.core.render import Renderer
from sims.panda import scene
from sims.panda.env import PandaEnv


def _is_state(world: Any) -> bool:
    from odeplan.backbones.state import StateBackbone

    return isinstance(world.backbone, StateBackbone)


class PlanView:
    """Renders the arm where the plan in force puts it at its last subgoal, beside the camera."""

    def __init__(self, env: PandaEnv, world: Any = None, size: int = 128, fps: float = 20.0) -> None:
        self.env, self.world, self.size, self.fps = env, world, size, fps
        self.every = max(1, round(1.0 / (fps * scene.PHYSICS_DT)))  # control steps per video frame
        self.data = mujoco.MjData(env.model)
        self.camera = Renderer(env.model, size, scene.OVERVIEW)
        self.plan_view = Renderer(env.model, size, scene.OVERVIEW)

    def frame(self, driver: Any) -> np.ndarray:
        env, d, world = self.env, self.data, self.world
        live = self.camera(env.data)
        d.qpos[:] = env.data.qpos
        d.mocap_pos[:] = env.data.mocap_pos
        plan = driver.preview() if hasattr(driver, "preview") else None
        image = None
        if plan is not None and plan.decoded is not None and world is not None and not _is_state(world):
            import torch

            with torch.inference_mode():
                image = world.backbone.decode(plan.decoded[:1, -1]).cpu().numpy()[0]
                image = np.kron(image, np.ones((self.size // image.shape[0], self.size // image.shape[1], 1)))
                image = image.astype(np.uint8)
        if image is None:
            if plan is not None:
                target = plan.targets[0, -1]
                d.qpos[env.arm.qpos_idx] = target[:7]
                d.qpos[env.arm.gripper_qpos_idx] = target[7] / 2
            mujoco.mj_forward(env.model, d)
            image = self.plan_view(d)
        return np.concatenate([live, image], axis=1)

    def close(self) -> None:
        self.camera.close()
        self.plan_view.close()
