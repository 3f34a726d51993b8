"""The closed loop: it reproduces the expert, survives faulty drivers, counts late plans."""

from __future__ import annotations

import numpy as np
import pytest

from sims.core.drivers import ExpertDriver, PlannerDriver
from sims.core.loop import run_episode, summarise
from sims.panda.loop_env import PandaLoop


@pytest.fixture(scope="module")
def push_env():
    env = PandaLoop("push")
    yield env
    env.close()


def short(env: PandaLoop, seconds: float):
    """The episode length of ``env`` set to ``seconds`` until the block ends."""

    class Short:
        def __enter__(self):
            env.env.episode_seconds = seconds

        def __exit__(self, *exc):
            env.env.episode_seconds = env.env.task.episode_seconds

    return Short()


def test_expert_through_the_loop_succeeds_without_violations(push_env):
    results = [run_episode(push_env, ExpertDriver(push_env), seed) for seed in (1000, 1001)]
    summary = summarise(results)
    assert summary["success_rate"] == 1.0
    assert summary["limit_violations"] == 0 and summary["faults"] == 0 and summary["diverged"] == 0
    assert summary["time_to_success_s"] < 8.0
    assert results[0].tracking_error < 0.1


class Failing:
    """A driver whose every decision raises, or whose targets are not finite."""

    name = "failing"

    def __init__(self, how: str) -> None:
        self.how, self.next = how, 0.0

    def reset(self, obs, goal):
        self.q = obs["joint_states"].copy()

    def due(self, time):
        return time >= self.next

    def step(self, obs, time):
        if self.how == "raise":
            raise RuntimeError("planner exploded")
        self.next = time + 0.1

    def target(self, time):
        return np.full(8, np.nan)

    def defer(self, time):
        self.next = time + 0.1

    def report(self):
        return {}


@pytest.mark.parametrize("how", ["raise", "nan"])
def test_a_faulty_driver_never_raises_and_the_arm_is_held(push_env, how):
    q0 = push_env.reset(1000)["joint_states"].copy()
    with short(push_env, 1.0):
        result = run_episode(push_env, Failing(how), 1000)
    assert result.faults > 0 and not result.success and result.diverged is None
    assert result.limit_violations == 0
    assert np.max(np.abs(push_env.env.observe()["joint_states"] - q0)) < 0.05  # held at the start posture


class SlowPlanner:
    """Stands in for odeplan.Planner: constant targets, a chosen compute time per plan."""

    def __init__(self, delay_s: float, period_s: float = 0.125) -> None:
        self.delay_s, self.period_s = delay_s, period_s

    def reset(self, goal=None):
        self.next_replan, self.latencies_ms, self.missed_deadlines, self.active = 0.0, [], 0, None

    def due(self, time):
        return time >= self.next_replan

    def step(self, obs, time):
        self.latencies_ms.append(self.delay_s * 1e3)
        self.missed_deadlines += self.delay_s > self.period_s
        self.next_replan += self.period_s
        self.q = obs["joint_states"]

    def target(self, time):
        return np.concatenate([self.q, [0.08]])[None]


def test_late_plans_are_counted_and_reported(push_env):
    with short(push_env, 0.5):
        result = run_episode(push_env, PlannerDriver(SlowPlanner(0.3)), 1000)
    record = result.record()
    assert record["replans"] == 4 and record["missed_deadlines"] == 4
    assert record["replan_ms_p50"] == pytest.approx(300.0)


def test_recording_through_the_loop_matches_the_episode(push_env):
    result = run_episode(push_env, ExpertDriver(push_env), 1002, record=True)
    episode = result.episode
    assert episode is not None and episode.success == result.success
    # a row per 20 Hz frame, the terminal observation included
    assert len(episode) == round(result.duration * 20) + 1
    np.testing.assert_allclose(np.diff(episode.timestamps), 0.05, atol=1e-9)
    assert episode.dones[-1] and not episode.dones[:-2].any()


@pytest.mark.parametrize("extra_s", [0.0, 0.2])
def test_plan_latency_through_the_real_planner_is_charged_to_simulated_time(push_env, extra_s):
    """The shipped Push planner with a delay injected on top of its compute time: its plans take
    effect that much later, past the replanning period (0.125 s) every plan after the first
    misses its deadline and the next one starts only once the last is done (so plans still
    take effect rather than each being overtaken by the next); without the delay (compute of a
    few ms) none misses."""
    from sims.core.drivers import make_driver, shipped_checkpoint

    driver, _ = make_driver("planner", push_env, shipped_checkpoint("push"), "velocity", extra_latency_s=extra_s)
    planner = driver.planner
    observation = push_env.reset(1000)
    planner.reset(push_env.goal.observation())
    planner.plan(observation)  # the first plan prepares the inference weights: not timed below
    with short(push_env, 1.0):
        result = run_episode(push_env, driver, 1000)
    assert result.faults == 0 and min(result.replan_ms) >= extra_s * 1e3
    if extra_s:
        assert 4 <= len(result.replan_ms) < 8
        assert result.missed_deadlines == len(result.replan_ms) - 1  # the first plan has no deadline
        active = planner.active
        assert active.time > 0.5  # a late plan took effect,
        assert active.ready == pytest.approx(active.time + active.timing_ms["total"] / 1e3 + extra_s)  # this late
    else:
        assert len(result.replan_ms) == 8 and result.missed_deadlines == 0  # one plan per 0.125 s


def test_a_charged_latency_makes_the_run_independent_of_the_machine(push_env):
    """With a fixed compute time charged per plan, two runs of the same seed are the same."""
    from sims.core.drivers import make_driver, shipped_checkpoint

    runs = []
    for _ in range(2):
        driver, _ = make_driver("planner", push_env, shipped_checkpoint("push"), "velocity", charged_latency_s=0.004)
        with short(push_env, 1.0):
            runs.append(run_episode(push_env, driver, 1000, record=True))
    assert all(ms == pytest.approx(4.0) for ms in runs[0].replan_ms)
    # equal to round-off (torch's CPU kernels may sum in another order); timing would move them by far more
    np.testing.assert_allclose(runs[0].episode.obs["joint_states"], runs[1].episode.obs["joint_states"], atol=1e-5)
