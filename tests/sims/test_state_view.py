"""Drawing an observed state: the scene put where an observation says gives that observation's frame."""

from __future__ import annotations

import numpy as np
import pytest

from sims import SimConfigError
from sims.core.drivers import ExpertDriver
from sims.core.loop import run_episode
from sims.panda import ENV_IDS, PandaEnv
from sims.panda.loop_env import PandaLoop
from sims.panda.state_view import KEYS, render_states


def _pixel_error(drawn: np.ndarray, frames: np.ndarray) -> tuple[float, float]:
    diff = np.abs(drawn.astype(np.int16) - frames.astype(np.int16))
    return float(diff.mean()), float(np.mean(diff > 8))


@pytest.mark.parametrize("task", list(ENV_IDS))
def test_drawing_the_start_and_goal_states_gives_their_camera_frames(task):
    """Every task's objects and goal (a mocap target, a plate, a cabinet that reset moved)
    are placed from object_state alone, in a fresh model: the frames equal the camera's."""
    env = PandaEnv(task, image_size=48)
    obs, _ = env.reset(seed=7)
    assert env.goal is not None
    states = {k: np.stack([obs[k], env.goal.state[k]]) for k in KEYS}
    drawn = render_states(task, states, size=48)
    mean, share = _pixel_error(drawn, np.stack([obs["agentview_rgb"], env.goal.image]))
    assert mean < 0.01 and share < 1e-4, (task, mean, share)
    moved = dict(states, object_state=states["object_state"] + 0.05)  # a 5 cm error is visible
    assert _pixel_error(render_states(task, moved, size=48), drawn)[0] > 0.1
    env.close()


def test_drawing_an_expert_pickplace_episode_follows_the_cube_in_the_hand():
    loop = PandaLoop("pickplace", image_size=48)
    result = run_episode(loop, ExpertDriver(loop), 3, record=True)
    assert result.success and result.episode is not None
    obs = result.episode.obs
    every = slice(None, None, 10)
    drawn = render_states("pickplace", {k: obs[k][every] for k in KEYS}, size=48)
    mean, share = _pixel_error(drawn, obs["agentview_rgb"][every])
    assert mean < 0.02 and share < 1e-3, (mean, share)  # the cube is drawn upright: a tilt in the grasp is lost


def test_bad_states_name_what_is_wrong():
    with pytest.raises(SimConfigError, match="missing"):
        render_states("push", {"joint_states": np.zeros((2, 7))})
    with pytest.raises(SimConfigError, match=r"object_state must be \(T, 6\)"):
        render_states("push", {"joint_states": np.zeros((2, 7)), "gripper_states": np.zeros((2, 2)),
                               "object_state": np.zeros((2, 4))})  # fmt: skip
    with pytest.raises(SimConfigError, match="same number"):
        render_states("push", {"joint_states": np.zeros((2, 7)), "gripper_states": np.zeros((3, 2)),
                               "object_state": np.zeros((2, 6))})  # fmt: skip
