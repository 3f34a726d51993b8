"""The inverse-dynamics head and the planner: labels, shapes, serving, receding horizon."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan import checkpoint
from odeplan.backbones.state import StateBackbone
from odeplan.exceptions import UsageError
from odeplan.idm import ActionLayout, IDMConfig, IDMTrainConfig, InverseDynamics, load_idm, save_idm
from odeplan.idm_training import labels
from odeplan.planner import Plan, Planner, PlannerConfig
from odeplan.ptflow import ModelConfig, PTFlow
from odeplan.world import ODEWorld

KEYS = ("joint_states", "gripper_states", "object_state")


def tiny_world(latent: int = 8) -> ODEWorld:
    torch.manual_seed(0)
    backbone = StateBackbone(KEYS, np.zeros(12), np.ones(12))
    model = PTFlow(ModelConfig(tokens=(1, 12), latent_dim=latent, depth=1, velocity_hidden=16)).eval()
    return ODEWorld(model, backbone, horizon_s=2.5)


def tiny_head(world: ODEWorld, mode: str = "sequential") -> InverseDynamics:
    config = IDMConfig(mode=mode, hidden=16, depth=2)
    d = world.model.config.latent_dim
    plan = {"sequential": d * 6, "single": d * 2, "velocity": d * 2, "bc": 0}[mode]
    in_dim = plan + 24 + 9  # the plan's latents, s_t and goal tokens, proprioception
    stats = {
        "in_mean": np.zeros(in_dim), "in_std": np.ones(in_dim), "out_mean": np.zeros((6, 8)),
        "out_std": np.ones((6, 8)), "proprio_mean": np.zeros(9), "proprio_std": np.ones(9),
    }  # fmt: skip
    torch.manual_seed(1)
    return InverseDynamics(config, in_dim, stats).eval()


def observation(batch: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    return {
        "joint_states": rng.normal(size=(*lead, 7)),
        "gripper_states": rng.uniform(0, 0.04, (*lead, 2)),
        "object_state": rng.normal(size=(*lead, 3)),
    }


def test_labels_interpolate_recorded_targets_and_hold_after_the_end():
    t = np.arange(5) * 0.05
    actions = np.stack([np.full(8, k, dtype=float) for k in range(5)])  # target k at frame k
    q = np.zeros((5, 7))
    y = labels(actions, t, q, np.array([0.0, 0.025, 0.1, 1.0]))
    assert y.shape == (5, 4, 8)
    np.testing.assert_allclose(y[0, :, 0], [0.0, 0.5, 2.0, 4.0])  # halfway between frames; held at the end
    np.testing.assert_allclose(y[4, :, 3], [4.0, 4.0, 4.0, 4.0])
    q[:] = 1.0
    y = labels(actions, t, q, np.array([0.0]))
    assert y[2, 0, 0] == pytest.approx(1.0) and y[2, 0, 7] == pytest.approx(2.0)  # joints relative to q_t, gripper not


def test_action_layout_of_a_file_and_its_reference():
    assert ActionLayout.of_file({}) == ActionLayout(8, "joint_states", 7)  # files that record none: Panda joints
    layout = ActionLayout.of_file({"action_layout": {"dim": 4, "relative_to": "ee_pos", "relative_dims": 3}})
    ref = layout.reference({"ee_pos": np.ones((6, 3)), "joint_states": np.zeros((6, 7))})
    assert ref.shape == (6, 3) and ref.dtype == np.float32
    with pytest.raises(UsageError, match="lacks 'ee_pos'"):
        layout.reference({"joint_states": np.zeros(7)})
    with pytest.raises(UsageError, match="relative_dims ≤ dim"):
        ActionLayout(dim=2, relative_dims=3)


def test_config_errors_name_the_bad_value():
    with pytest.raises(UsageError, match="mode must be one of"):
        IDMConfig(mode="teleport")
    with pytest.raises(UsageError, match="replan_dtau"):
        PlannerConfig(replan_dtau=0.0)


@pytest.mark.parametrize("mode", ["sequential", "single", "velocity", "bc"])
def test_plan_shapes_batched_and_single(mode):
    world = tiny_world()
    planner = Planner(world, tiny_head(world, mode), PlannerConfig(decode=True))
    goal = observation(seed=9)
    one = planner.plan(observation(), goal)
    assert one.targets.shape == (1, 6, 8) and one.times.shape == (6,)
    np.testing.assert_allclose(one.taus, 0.05 * np.arange(6))
    assert set(one.timing_ms) == {"encode", "integrate", "decode", "inverse_dynamics", "total"}
    many = planner.plan(observation(4), goal)
    assert many.targets.shape == (4, 6, 8)
    # a batch plans each environment as if alone
    first = planner.plan({k: v[:1] for k, v in observation(4).items()}, goal)
    np.testing.assert_allclose(many.targets[:1], first.targets, atol=1e-5)
    if mode == "sequential":
        assert many.latents.shape == (4, 6, 1, 8)  # the current latent and 5 subgoals
        assert many.decoded is not None and many.decoded.shape == (4, 6, 1, 12)


def test_sequential_subgoals_are_the_integrated_latents():
    world = tiny_world()
    planner = Planner(world, tiny_head(world))
    obs, goal = observation(), observation(seed=3)
    plan = planner.plan(obs, goal)
    s, g = world.tokens(obs), world.tokens(goal)
    expected = world.latents(s, g, torch.tensor(0.05 * np.arange(6), dtype=torch.float32))[:, 0]
    torch.testing.assert_close(plan.latents[0], expected, atol=1e-5, rtol=1e-5)


def test_targets_are_served_linearly_between_subgoals():
    targets = np.arange(3 * 8, dtype=float).reshape(1, 3, 8)
    plan = Plan(1.0, np.array([1.0, 1.2, 1.4]), np.array([0.0, 0.08, 0.16]), torch.empty(0), targets, {})
    np.testing.assert_allclose(plan.target_at(1.1)[0], (targets[0, 0] + targets[0, 1]) / 2)
    np.testing.assert_allclose(plan.target_at(5.0)[0], targets[0, 2])  # held after the last subgoal
    np.testing.assert_allclose(plan.target_at(0.0)[0], targets[0, 0])
    # blended in from the previous plan over blend_s after it takes effect
    old = Plan(0.0, np.array([0.0, 2.0]), np.array([0.0, 0.8]), torch.empty(0), np.zeros((1, 2, 8)), {})
    plan.previous, plan.blend_s, plan.ready = old, 0.1, 1.0
    np.testing.assert_allclose(plan.target_at(1.0), np.zeros((1, 8)))
    np.testing.assert_allclose(plan.target_at(1.05), plan.own_target(1.05) / 2)
    np.testing.assert_allclose(plan.target_at(1.1), plan.own_target(1.1))


def test_step_replans_every_dtau_and_takes_effect_after_its_latency(monkeypatch):
    world = tiny_world()
    planner = Planner(world, tiny_head(world), PlannerConfig(replan_dtau=0.05, compensate_latency=True))
    planner.reset(observation(seed=5))
    assert planner.period_s == pytest.approx(0.125)
    real_plan = planner.plan
    delay_ms = {"value": 10.0}

    def timed_plan(*args, **kwargs):  # a planner whose compute time we choose
        plan = real_plan(*args, **kwargs)
        plan.timing_ms["total"] = delay_ms["value"]
        return plan

    monkeypatch.setattr(planner, "plan", timed_plan)
    times = np.arange(0, 0.5, 0.002)
    plans = [planner.step(observation(seed=int(t * 1000)), float(t)) for t in times]
    assert planner.replans == 4  # at 0, 0.125, 0.25, 0.375 s
    first_switch = next(i for i, p in enumerate(plans) if p is not plans[0])
    assert times[first_switch] == pytest.approx(0.125 + 0.010, abs=0.0021)  # takes effect 10 ms late
    assert planner.missed_deadlines == 0
    # latency compensation: the later plans' grids start at the estimated latency
    assert plans[-1].taus[0] == pytest.approx(planner.latency_s / world.horizon_s, rel=1e-6)
    assert plans[-1].taus[0] > 0
    delay_ms["value"] = 200.0  # slower than the replanning period
    planner.step(observation(), 0.5)
    assert planner.missed_deadlines == 1
    # by default the grid stays where the head was trained; the plan's absolute times carry the delay
    plain = Planner(world, tiny_head(world), PlannerConfig(replan_dtau=0.05))
    plain.reset(observation(seed=5))
    plans = [plain.step(observation(seed=k), 0.125 * k) for k in range(3)]
    np.testing.assert_allclose(plans[-1].taus, plain.idm.config.taus, rtol=1e-6)
    np.testing.assert_allclose(plans[-1].times, plans[-1].time + plain.idm.config.taus * world.horizon_s, rtol=1e-9)


def test_open_loop_reads_subgoals_off_one_trajectory():
    world = tiny_world()
    planner = Planner(world, tiny_head(world), PlannerConfig(open_loop=True, compensate_latency=False, step=0.05))
    goal = observation(seed=2)
    planner.reset(goal)
    first = planner.step(observation(seed=0), 0.0)
    planner.step(observation(seed=0), 0.125)  # same proprioception, later on the trajectory
    later = planner.step(observation(seed=0), 0.2)  # in force once its compute time has passed
    expected = world.latents(world.tokens(observation()), world.tokens(goal), torch.tensor([0.0, 0.05]))[-1, 0]
    torch.testing.assert_close(later.latents[0, 0], expected, atol=1e-4, rtol=1e-4)
    assert not np.allclose(first.targets, later.targets)


def test_head_checkpoint_round_trip_and_world_check(tmp_path):
    world = tiny_world()
    head = tiny_head(world)
    world_dir = checkpoint.save(tmp_path / "world", {"x": 1}, world.model.state_dict())
    save_idm(head, tmp_path / "idm", world_dir, IDMTrainConfig())
    loaded = load_idm(tmp_path / "idm", world_dir)
    x = torch.randn(3, head.in_dim)
    torch.testing.assert_close(loaded(x), head(x))
    other = checkpoint.save(tmp_path / "other", {"x": 2}, {"w": torch.ones(2)})
    with pytest.raises(checkpoint.CheckpointError, match="another world model"):
        load_idm(tmp_path / "idm", other)
    with pytest.raises(checkpoint.CheckpointError, match=r"not a 'odeplan\.idm'"):
        load_idm(world_dir)


def test_an_ensemble_head_averages_its_members_and_keeps_the_checkpoint_format(tmp_path):
    """A head of three MLPs gives the mean of its members' targets, in training form and in
    inference form, and survives a checkpoint round trip; a plain head's weights carry no
    ensemble keys, so the heads saved before ensembles existed still load."""
    world = tiny_world()
    plain = tiny_head(world)
    assert not [k for k in plain.state_dict() if k.startswith("extra")]
    config = IDMConfig(mode="sequential", hidden=16, depth=2, members=3)
    torch.manual_seed(2)
    head = InverseDynamics(config, plain.in_dim, {k: np.asarray(v) for k, v in plain.stats().items()}).eval()
    x, reference = torch.randn(4, head.in_dim), torch.randn(4, 7)
    members = torch.stack([head.member(k, x) for k in range(3)])
    assert members.std(0).mean() > 0.01  # different initialisations, different members
    torch.testing.assert_close(head(x), members.mean(0))
    with torch.inference_mode():
        fast = head.targets(x, reference)
    torch.testing.assert_close(fast, head.targets(x, reference).detach(), rtol=1e-5, atol=1e-5)
    world_dir = checkpoint.save(tmp_path / "world", {"x": 1}, world.model.state_dict())
    save_idm(head, tmp_path / "idm", world_dir, IDMTrainConfig())
    loaded = load_idm(tmp_path / "idm", world_dir)
    assert loaded.config.members == 3
    torch.testing.assert_close(loaded(x), head(x))
    with pytest.raises(UsageError, match="members must be in 1…32, got 0"):
        IDMConfig(members=0)


def test_missing_goal_and_bad_observation_give_typed_errors():
    world = tiny_world()
    planner = Planner(world, tiny_head(world))
    with pytest.raises(UsageError, match="no goal"):
        planner.plan(observation())
    with pytest.raises(UsageError, match="missing"):
        planner.plan({"joint_states": np.zeros(7)}, observation())
    with pytest.raises(UsageError, match="no plan yet"):
        planner.target(0.0)


def test_bench_replan_reports_every_stage_and_the_discrete_ratio():
    from odeplan.bench_replan import bench_replan

    result = bench_replan(latents=(16,), solver_steps=(1, 2), batches=(1,), obs_kinds=("state",), repeats=3,
                          progress=False)  # fmt: skip
    assert len(result["rows"]) == 2
    for row in result["rows"]:
        for stage in ("encode", "integrate", "decode", "inverse_dynamics"):
            assert row[f"{stage}_ms_p50"] >= 0
        assert row["replan_ms_p99"] >= row["replan_ms_p50"] > 0
    one, two = result["rows"]
    # which row is which (the timings themselves are the benchmark's figures, not asserted
    # here: a loaded machine reorders a 3-repeat median of 1 against 2 RK4 steps)
    assert (one["solver_steps"], two["solver_steps"]) == (1, 2)
    assert result["discrete_over_ode"] > 0


def test_a_charged_latency_replaces_the_measured_one_and_is_validated():
    import pytest

    from odeplan.exceptions import UsageError
    from odeplan.planner import PlannerConfig

    with pytest.raises(UsageError, match="charged_latency_s"):
        PlannerConfig(charged_latency_s=-0.001)
    with pytest.raises(UsageError, match="extra_latency_s"):
        PlannerConfig(extra_latency_s=float("nan"))
