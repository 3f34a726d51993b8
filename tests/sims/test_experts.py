"""Scripted experts: every task solved on a few seeds (deterministic), 100 in the benchmark."""

from __future__ import annotations

import pytest

from sims.core.drivers import ExpertDriver
from sims.core.loop import run_episode
from sims.panda.loop_env import PandaLoop

CI_SEEDS = range(3)


@pytest.mark.parametrize("task", ["reach", "push", "pickplace", "drawer"])
def test_expert_solves_the_task_within_its_time_limit(task):
    env = PandaLoop(task)
    expert = ExpertDriver(env)
    for seed in CI_SEEDS:
        result = run_episode(env, expert, seed)
        assert result.success, f"{task} expert failed on seed {seed}"
        assert result.limit_violations == 0
        assert result.faults == 0
        assert not any(k.startswith("fallback") for k in result.qp_status)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["reach", "push", "pickplace", "drawer"])
def test_expert_success_rate_is_at_least_95_percent(task, slow_seeds):
    env = PandaLoop(task)
    expert = ExpertDriver(env)
    wins = sum(run_episode(env, expert, seed).success for seed in range(100, 100 + slow_seeds))
    env.close()
    assert wins / slow_seeds >= 0.95, f"{task}: {wins}/{slow_seeds}"
