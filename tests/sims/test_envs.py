"""The gymnasium environments: API conformance, determinism, observations, goals."""

from __future__ import annotations

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sims import InvalidActionError, SimConfigError, UnknownTaskError
from sims.core.drivers import ExpertDriver
from sims.core.loop import run_episode
from sims.panda import ENV_IDS, PandaEnv, TargetTracking
from sims.panda import make_tracking_env as make_env
from sims.panda.loop_env import PandaLoop

TASKS = list(ENV_IDS)


@pytest.mark.parametrize("env_id", list(ENV_IDS.values()))
def test_check_env_on_every_registered_environment(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    env.close()


def test_check_env_on_the_target_tracking_wrapper():
    env = make_env("push")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_reset_and_step_give_finite_observations_of_the_declared_shapes(task):
    env = make_env(task, image_size=32)
    obs, info = env.reset(seed=3)
    assert info["instruction"]
    for _ in range(3):
        obs, _reward, _terminated, _truncated, info = env.step(np.concatenate([obs["joint_states"], [0.04]]))
    assert env.observation_space.contains(obs)
    assert obs["agentview_rgb"].shape == (32, 32, 3) and obs["agentview_rgb"].dtype == np.uint8
    assert obs["agentview_rgb"].std() > 5  # a real picture, not a blank
    for key, value in obs.items():
        assert np.all(np.isfinite(value)), key
    assert info["limit_violations"] == 0 and info["fault"] is None
    env.close()


def test_same_seed_gives_the_same_trajectory():
    env = PandaLoop("pickplace")
    expert = ExpertDriver(env)
    a, b, c = (run_episode(env, expert, seed, record=True).episode for seed in (11, 11, 12))
    assert a is not None and b is not None and c is not None
    for key in a.obs:
        np.testing.assert_array_equal(a.obs[key], b.obs[key])
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.obs["object_state"][0], c.obs["object_state"][0])
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_goal_configuration_satisfies_the_success_test(task):
    """The goal each episode carries (image, state) is a configuration the task calls solved."""
    env = PandaEnv(task, image_size=32)
    env.reset(seed=5)
    goal = env.goal
    assert goal is not None and goal.image.shape == (32, 32, 3) and goal.instruction
    data = mujoco.MjData(env.model)
    data.qpos[:] = env.data.qpos
    data.mocap_pos[:] = env.data.mocap_pos
    mujoco.mj_forward(env.model, data)
    env.task.apply_goal(env.model, data)
    data.qpos[env.arm.qpos_idx] = goal.state["joint_states"]
    mujoco.mj_forward(env.model, data)
    assert env.task.success(env.model, data)
    np.testing.assert_allclose(goal.state["ee_pos"], data.site_xpos[env.model.site("grip_site").id], atol=1e-9)
    env.close()


def test_bad_actions_and_names():
    env = PandaEnv("reach", image_size=0)
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="8 finite values"):
        env.step(np.full(8, np.nan))
    with pytest.raises(UnknownTaskError, match="expected one of"):
        PandaEnv("stack")
    with pytest.raises(SimConfigError, match="image_size"):
        PandaEnv("reach", image_size=5)


def test_tracking_wrapper_never_raises_on_a_bad_target_and_reports_the_fault():
    env = make_env("reach", image_size=0)
    obs, _ = env.reset(seed=0)
    obs, _, _, _, info = env.step(np.full(8, np.nan))
    assert info["fault"] and "bad target" in info["fault"]
    assert all(k.startswith("fallback") for k in info["qp_status"])
    obs, _, _, _, info = env.step(np.zeros(3))
    assert "bad target" in info["fault"]
    obs, _, _, _, info = env.step(np.concatenate([obs["joint_states"], [0.04]]))
    assert info["fault"] is None
    assert isinstance(env, TargetTracking)
    env.close()


def test_limit_violations_are_counted():
    """With MuJoCo's joint limits off and the arm started past a limit, the wrapper counts it."""
    env = make_env("reach", image_size=0)
    obs, _ = env.reset(seed=0)
    base = env.base
    base.model.jnt_limited[:7] = 0
    base.data.qpos[3] = base.arm.q_max[3] + 0.2  # joint 4 well past its upper limit
    mujoco.mj_forward(base.model, base.data)
    target = np.concatenate([obs["joint_states"], [0.04]])
    _, _, _, _, info = env.step(target)
    assert info["limit_violations"] > 0
    env.close()
