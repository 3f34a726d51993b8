"""The goal memo: the scripted expert is played once per seed, and what it found stays as it was."""

from __future__ import annotations

import numpy as np
import pytest

from sims.core.goal import Goal, GoalMemo
from sims.exceptions import SimConfigError


def _finder(calls: list[int]):
    def find(seed: int) -> Goal:
        calls.append(seed)
        return Goal(None, {"object_state": np.full(3, float(seed))}, f"goal {seed}")

    return find


def test_each_seed_is_found_once_and_the_oldest_is_dropped_past_the_size():
    calls: list[int] = []
    memo = GoalMemo(_finder(calls), size=2)
    for seed in (1, 2, 1, 3, 1, 2):
        assert memo(seed).state["object_state"][0] == seed
    assert calls == [1, 2, 3, 2]  # 2 was the oldest when 3 came in; 1 was used again just before


def test_a_goal_changed_by_its_user_leaves_the_kept_one_as_it_was():
    memo = GoalMemo(_finder([]))
    memo(4).state["object_state"][:] = 0.0
    np.testing.assert_array_equal(memo(4).state["object_state"], np.full(3, 4.0))


def test_a_memo_must_keep_something():
    with pytest.raises(SimConfigError, match="size 0"):
        GoalMemo(_finder([]), size=0)
