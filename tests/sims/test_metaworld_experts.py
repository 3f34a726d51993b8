"""The project's door-open expert: it gets out of the state that traps Meta-World's own policy
(fingers pressed on the handle's front face) and solves the seeds that policy fails."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")  # in the dev and metaworld extras: CI has it

from sims.core.drivers import ExpertDriver
from sims.core.frame_env import FrameLoop
from sims.core.loop import run_episode
from sims.metaworld.experts import FRONT, DoorOpenExpert
from sims.metaworld.mocap import MetaWorldEnv


@pytest.fixture(scope="module")
def door():
    env = MetaWorldEnv("metaworld:door-open-v3", image_size=0)
    yield env
    env.close()


def _pressed_on_the_handle(env: MetaWorldEnv, seed: int) -> np.ndarray:
    """Drive the hand low in front of the handle and into it, as the planner did on seed 1027."""
    obs, _ = env.reset(seed)
    handle = obs["object_state"][1:4].copy()
    for _ in range(40):
        obs, *_ = env.step(np.r_[handle + np.array([-0.08, 0.0, 0.05]), 1.0])
    for _ in range(30):
        obs, *_ = env.step(np.r_[handle + np.array([0.03, 0.02, -0.04]), 1.0])
    assert obs["ee_pos"][0] < obs["object_state"][1] - FRONT  # stopped in front of the handle
    return handle


def _finish(env: MetaWorldEnv, steps: int = 300) -> bool:
    for _ in range(steps):
        _, _, success, _, _ = env.step(env.expert_target())
        if success:
            return True
    return False


def test_from_fingers_pressed_on_the_handle_only_the_project_expert_opens_the_door(door):
    assert isinstance(door.policy, DoorOpenExpert)
    project = door.policy
    try:
        door.policy = project.base  # Meta-World's own policy: forward and down, for 3.75 s
        _pressed_on_the_handle(door, 1027)
        assert not _finish(door)
        door.policy = project
        _pressed_on_the_handle(door, 1027)
        action = project.get_action(door._raw)
        assert action[2] > 0.5 and project.base.get_action(door._raw.copy())[2] < 0  # up, where the other goes down
        assert _finish(door)
    finally:
        door.policy = project


def test_behind_the_handle_it_is_meta_worlds_policy_and_the_observation_is_left_alone(door):
    door.reset(1003)
    raw = door._raw.copy()
    raw[:3] = raw[4:7] + np.array([0.01, 0.02, 0.1])  # above and just behind the handle: dropping onto it
    before = raw.copy()
    np.testing.assert_array_equal(door.policy.get_action(raw), door.policy.base.get_action(raw.copy()))
    np.testing.assert_array_equal(raw, before)  # Meta-World's policy shifts the handle in the array it gets


def test_it_solves_the_seeds_meta_worlds_policy_fails():
    loop = FrameLoop(MetaWorldEnv("metaworld:door-open-v3", image_size=0))
    try:
        for seed in (1011, 1015, 1036):  # Meta-World's policy fails these three of the choice seeds
            assert run_episode(loop, ExpertDriver(loop), seed).success, seed
    finally:
        loop.close()
