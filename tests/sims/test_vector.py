"""Many environments at once (``sims.core.vector``): the same episodes as one environment,
plans batched, and failures that say what went wrong instead of hanging."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from sims.core.loop import EpisodeResult
from sims.core.vector import EpisodeSpec, PlanServer, VectorLoop, WorkerError, run_many
from sims.exceptions import SimConfigError
from sims.runs import run

FIXED = {"charged_latency_s": 0.004}


def _outcomes(summary: dict) -> list[tuple]:
    return [(e["seed"], e["success"], e["time_to_success_s"], e["control_steps"], e["tracking_error"])
            for e in summary["episodes_detail"]]  # fmt: skip


def test_an_episode_depends_on_its_seed_alone():
    """Seed 1001 after seed 1000 in the same environment and planner is seed 1001 alone: the
    goal's IK once kept OSQP's warm start from the episode before, so every goal, and the
    planner's whole episode, depended on which episodes ran first."""
    after = run("push", "bc", 2, 1000, progress=False, **FIXED)
    alone = run("push", "bc", 1, 1001, progress=False, **FIXED)
    assert _outcomes(after)[1] == _outcomes(alone)[0]


def test_experts_in_workers_give_the_episodes_of_one_environment():
    one = run("push", "expert", 3, 1000, progress=False)
    many = run("push", "expert", 3, 1000, progress=False, envs=2)
    assert many["envs"] == 2 and many["gather"] == "ready"  # 'auto', resolved
    assert _outcomes(many) == _outcomes(one)


def test_bench_envs_times_the_cores_own_ceiling_on_the_same_episodes():
    """Beside N environments in workers, ``bench envs`` times as many plain one-environment
    processes as asked, sharing nothing: the same seeds give the same episodes there too, so
    the two speed-ups are over the same work."""
    from sims.bench.vector import bench_envs

    result = bench_envs("reach", "expert", envs=(1, 2), episodes=3, gathers=("ready",), progress=False, independent=2)
    rows = result["rows"]
    assert set(rows) == {"1", "2 ready", "2 independent"}
    for row in rows.values():
        assert row["same_as_one_env"] == 3 and row["episodes_per_min"] > 0 and row["speedup"] > 0
    assert rows["2 independent"]["gather"] == "independent"
    assert rows["1"]["speedup"] == pytest.approx(1.0)


def test_an_independent_process_that_fails_raises_instead_of_hanging():
    from sims.bench.vector import independent_processes
    from sims.exceptions import SimError

    with pytest.raises(SimError, match="independent one-environment process failed"):
        independent_processes(("no-such-task", "expert", "sequential", None, "torch", {}, 0), [1, 2], 2)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None, reason="the onnx extra is not installed")
def test_batched_plans_on_onnxruntime_give_exactly_the_episodes_of_one_environment():
    """ONNX Runtime's rows do not depend on the batch, so with a fixed charged latency three
    environments in workers reproduce one environment bit for bit, and the plans were batched."""
    one = run("push", "planner", 3, 1000, mode="sequential", progress=False, backend="onnxruntime", **FIXED)
    from sims.runs import default_checkpoint

    loop = VectorLoop(
        "push", "planner", default_checkpoint("push"), "sequential", 3, backend="onnxruntime", gather="all", **FIXED
    )
    results = loop.run(range(1000, 1003))
    got = [(r.seed, r.success, r.time_to_success, r.control_steps, r.tracking_error) for r in results]
    assert got == _outcomes(one)
    assert loop.server is not None and max(loop.server.batches) == 3
    loop.gather = "ready"  # batches of whoever waits: other batches, the same rows
    results = loop.run(range(1000, 1003))
    assert [(r.seed, r.success, r.time_to_success, r.control_steps, r.tracking_error) for r in results] == got


def test_torch_plans_for_many_equal_each_plan_alone_to_float32_rounding():
    from odeplan.planner import Planner
    from sims import registry
    from sims.runs import default_checkpoint

    root = default_checkpoint("push")
    planner = Planner.load(root / "world", root / "idm-sequential")
    env = registry.make_env("push")
    observations, goals = [], []
    for seed in range(3):
        observations.append(env.reset(1000 + seed))
        assert env.goal is not None
        goals.append(env.goal.observation())
    env.close()
    plans = planner.plan_many(observations, [planner.goal_tokens(g) for g in goals], [0.0, 0.5, 1.0])
    for obs, goal, plan, t in zip(observations, goals, plans, (0.0, 0.5, 1.0), strict=True):
        alone = planner.plan(obs, goal=goal, time=t)
        assert np.max(np.abs(plan.targets - alone.targets)) < 1e-5  # [rad, m]
        assert np.array_equal(plan.times, alone.times) and plan.time == t


class _Failing:
    """A planner whose every batch fails: the episodes' faults, not the run's."""

    def goal_tokens(self, goal):
        return None

    def plan_many(self, *args):
        raise RuntimeError("the batch failed")


class _NoGoal(_Failing):
    """A planner that cannot read the goal it is given."""

    def goal_tokens(self, goal):
        raise ValueError("this goal lacks 'object_state'")


def test_an_unusable_goal_fails_that_episodes_plans_not_the_run():
    spec = EpisodeSpec("reach", "planner", period_s=0.125)
    results = run_many(spec, [1000], 1, PlanServer(_NoGoal()))
    assert results[0].faults > 0 and any("object_state" in m for m in results[0].fault_messages)


def test_a_failing_plan_is_the_episodes_fault_and_the_run_goes_on():
    spec = EpisodeSpec("reach", "planner", period_s=0.125)
    results = run_many(spec, [1000, 1001], 2, PlanServer(_Failing()))
    assert [r.seed for r in results] == [1000, 1001]
    assert all(isinstance(r, EpisodeResult) and r.faults > 0 and not r.success for r in results)
    assert any("the batch failed" in m for m in results[0].fault_messages)


def test_a_worker_that_fails_raises_a_clear_error_instead_of_hanging():
    spec = EpisodeSpec("reach", "expert", on_divergence="explode")
    with pytest.raises(WorkerError, match=r"seed 5 failed: .*on_divergence"):
        run_many(spec, [5, 6], 2)


def test_bad_settings_are_refused_before_any_worker_starts():
    with pytest.raises(SimConfigError, match="num_envs"):
        run_many(EpisodeSpec("reach", "expert"), [1], 0)
    with pytest.raises(SimConfigError, match="differ"):
        run_many(EpisodeSpec("reach", "expert"), [1, 1], 2)
    with pytest.raises(SimConfigError, match="--envs 1"):
        run("push", "planner", 2, 1000, progress=False, envs=2, video="x.mp4")
    with pytest.raises(SimConfigError, match="open-loop"):
        VectorLoop("push", "open-loop", None)
    with pytest.raises(SimConfigError, match="gather"):
        VectorLoop("push", "expert", gather="sometimes")


def test_plans_are_gathered_from_whoever_waits_on_the_cpu_by_default():
    from sims.runs import default_checkpoint

    assert VectorLoop("push", "bc", default_checkpoint("push"), num_envs=2).gather == "ready"
    assert VectorLoop("push", "expert", num_envs=2).gather == "ready"
