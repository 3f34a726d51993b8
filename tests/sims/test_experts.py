"""Scripted experts: every task solved on a few seeds (deterministic), 100 in the benchmark."""

from __future__ import annotations

import pytest

from sims import make_env
from sims.collect import rollout

CI_SEEDS = range(3)


@pytest.mark.parametrize("task", ["reach", "push", "pickplace", "drawer"])
def test_expert_solves_the_task_within_its_time_limit(task):
    env = make_env(task, image_size=0)
    for seed in CI_SEEDS:
        result = rollout(env, seed)
        assert result.episode.success, f"{task} expert failed on seed {seed}"
        assert result.limit_violations == 0
        assert result.faults == 0
        assert not any(k.startswith("fallback") for k in result.qp_status)
    env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["reach", "push", "pickplace", "drawer"])
def test_expert_success_rate_is_at_least_95_percent(task, slow_seeds):
    env = make_env(task, image_size=0)
    wins = sum(rollout(env, seed).episode.success for seed in range(100, 100 + slow_seeds))
    env.close()
    assert wins / slow_seeds >= 0.95, f"{task}: {wins}/{slow_seeds}"
