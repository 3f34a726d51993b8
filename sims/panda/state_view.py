"""Draw the Panda scene an observation describes: the arm at its joint and finger
positions, the objects and the goal where ``object_state`` puts them.

This is how a state-space prediction becomes something to look at: a world model that
predicts states (from the simulator's state, or from camera frames through an object
estimator) has no image decoder, but its predicted joints and object poses can be put
into the scene and rendered from the policy's camera, beside the frames it was given.
Only kinematics run (``mj_forward``): nothing is simulated, so a predicted state that
interpenetrates is drawn as it is.
"""

from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np

from sims.core.render import Renderer
from sims.exceptions import SimConfigError
from sims.panda import scene
from sims.panda.env import PandaEnv

KEYS = ("joint_states", "gripper_states", "object_state")


def render_states(
    task: str, states: Mapping[str, np.ndarray], size: int = 96, camera: str = scene.CAMERA
) -> np.ndarray:
    """Frames (T, size, size, 3) uint8 of ``task``'s scene in each of T states.

    ``states`` maps ``joint_states`` (T, 7) [rad], ``gripper_states`` (T, 2) [m] and
    ``object_state`` (T, object_state_dim) to their values, as the environment observes them.
    """
    missing = [k for k in KEYS if k not in states]
    if missing:
        raise SimConfigError(f"drawing a state needs the observation keys {list(KEYS)}; missing {missing}")
    env = PandaEnv(task, image_size=0)
    lengths = {k: np.shape(states[k])[0] for k in KEYS}
    if len(set(lengths.values())) != 1:
        raise SimConfigError(f"every key needs the same number of states, got {lengths}")
    widths = {"joint_states": 7, "gripper_states": 2, "object_state": env.task.object_state_dim}
    for key, width in widths.items():
        if np.ndim(states[key]) != 2 or np.shape(states[key])[1] != width:
            raise SimConfigError(f"{key} must be (T, {width}) for {task!r}, got {np.shape(states[key])}")
    data = mujoco.MjData(env.model)
    renderer = Renderer(env.model, size, camera)
    frames = np.empty((lengths["object_state"], size, size, 3), dtype=np.uint8)
    try:
        for t in range(frames.shape[0]):
            data.qpos[env.arm.qpos_idx] = states["joint_states"][t]
            data.qpos[env.arm.gripper_qpos_idx] = states["gripper_states"][t]
            if not env.task.pose_objects(env.model, data, np.asarray(states["object_state"][t], dtype=np.float64)):
                raise SimConfigError(f"task {task!r} cannot place its objects from an object_state")
            mujoco.mj_forward(env.model, data)
            frames[t] = renderer(data)
    finally:
        renderer.close()
        env.close()
    return frames
