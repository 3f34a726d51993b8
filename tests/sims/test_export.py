"""The exported planner plans as torch does: the same targets within 1e-4 (rad, m) on held-out
observations, the same receding-horizon schedule, and a runtime that needs no torch."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from odeplan.exceptions import UsageError
from odeplan.planner import Planner, PlannerConfig
from sims import registry
from sims.core.drivers import shipped_checkpoint


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from odeplan.export import export_planner

    folder = tmp_path_factory.mktemp("onnx")
    checkpoint = shipped_checkpoint("push")
    return {m: export_planner(checkpoint, m, folder / f"push_{m}.onnx") for m in ("velocity", "sequential", "bc")}


@pytest.fixture(scope="module")
def held_out():
    """Observations of report seeds (never trained on), some a few frames into the episode."""
    env = registry.make_env("push", image_size=0)
    observations, goals = [], []
    try:
        for seed in range(3000, 3006):
            obs = env.reset(seed)
            for k in range(seed % 3 * 50):
                if k % 25 == 0:
                    obs, target = env.observe(), env.expert_target(obs)
                env.control_step(target)
            observations.append(env.observe())
            goals.append(env.goal.observation())
    finally:
        env.close()
    return observations, goals


def _stack(items):
    return {k: np.stack([x[k] for x in items]) for k in items[0]}


@pytest.mark.parametrize("mode", ["velocity", "sequential", "bc"])
def test_onnx_runtime_gives_torchs_targets_on_held_out_observations(exported, held_out, mode):
    from odeplan.runtime import OnnxPlanner

    checkpoint = shipped_checkpoint("push")
    head = checkpoint / ("bc" if mode == "bc" else f"idm-{mode}")
    torch_planner = Planner.load(checkpoint / "world", head)
    onnx_planner = OnnxPlanner(exported[mode])
    observations, goals = held_out
    batched = onnx_planner.plan(_stack(observations), _stack(goals))
    expected = torch_planner.plan(_stack(observations), _stack(goals))
    assert batched.targets.shape == expected.targets.shape == (6, 6, 8)
    np.testing.assert_allclose(batched.targets, expected.targets, atol=1e-4, rtol=0)
    np.testing.assert_allclose(batched.times, expected.times)
    one = onnx_planner.plan(observations[0], goals[0])  # a single observation, no batch axis
    np.testing.assert_allclose(one.targets, expected.targets[:1], atol=1e-4, rtol=0)
    # the graph's bound buffers are reused across plans and batch sizes: no plan sees another's
    first = one.targets.copy()
    shared_goal = onnx_planner.plan(_stack(observations), goals[0])  # one goal for every row
    np.testing.assert_array_equal(shared_goal.targets[:1], first)
    np.testing.assert_array_equal(onnx_planner.plan(_stack(observations), _stack(goals)).targets, batched.targets)
    other = onnx_planner.plan(observations[1], goals[1])
    np.testing.assert_array_equal(one.targets, first)
    np.testing.assert_array_equal(other.targets, batched.targets[1:2])
    if mode != "velocity":
        return
    # the torch planner with ONNX Runtime computing its plans
    backend = Planner.load(checkpoint / "world", head, backend="onnxruntime")
    np.testing.assert_allclose(backend.plan(_stack(observations), _stack(goals)).targets, expected.targets,
                               atol=1e-4, rtol=0)  # fmt: skip


def test_the_receding_horizon_schedule_is_the_same_on_both_backends(exported, held_out):
    from odeplan.runtime import OnnxPlanner

    checkpoint = shipped_checkpoint("push")
    config = PlannerConfig(charged_latency_s=0.004)
    planners = [Planner.load(checkpoint / "world", checkpoint / "idm-velocity", config),
                OnnxPlanner(exported["velocity"], config)]  # fmt: skip
    observations, goals = held_out
    served = []
    for planner in planners:
        planner.reset(goals[0])
        targets = []
        for k in range(60):  # 0.6 s of 100 Hz control: replans at 0, 0.125, ... take effect 4 ms later
            t = k * 0.01
            planner.step(observations[k // 20], t)
            targets.append(planner.target(t)[0])
        served.append(np.array(targets))
        assert planner.replans == 5 and planner.missed_deadlines == 0
    np.testing.assert_allclose(served[0], served[1], atol=1e-4, rtol=0)


def test_the_runtime_plans_without_torch(exported, held_out, tmp_path):
    observations, goals = held_out
    np.savez(tmp_path / "obs.npz", **{f"o/{k}": v for k, v in observations[0].items()},
             **{f"g/{k}": v for k, v in goals[0].items()})  # fmt: skip
    script = f"""
import sys
sys.modules["torch"] = None  # any import of torch fails
import numpy as np
from odeplan.runtime import OnnxPlanner
data = np.load({str(tmp_path / "obs.npz")!r})
obs = {{k[2:]: data[k] for k in data.files if k.startswith("o/")}}
goal = {{k[2:]: data[k] for k in data.files if k.startswith("g/")}}
planner = OnnxPlanner({str(exported["velocity"])!r})
planner.reset(goal)
plan = planner.step(obs, 0.0)
np.save({str(tmp_path / "targets.npy")!r}, plan.targets)
assert not any(name == "torch" or name.startswith("torch.") for name in sys.modules if sys.modules[name] is not None)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    checkpoint = shipped_checkpoint("push")
    expected = Planner.load(checkpoint / "world", checkpoint / "idm-velocity").plan(observations[0], goals[0])
    np.testing.assert_allclose(np.load(tmp_path / "targets.npy"), expected.targets, atol=1e-4, rtol=0)


def test_bad_files_and_settings_are_named(exported, tmp_path):
    import onnx

    from odeplan.cli import main
    from odeplan.runtime import OnnxPlanner

    with pytest.raises(UsageError, match="no ONNX planner at"):
        OnnxPlanner(tmp_path / "missing.onnx")
    bare = onnx.load(str(exported["velocity"]))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    with pytest.raises(UsageError, match="without odeplan's metadata"):
        OnnxPlanner(tmp_path / "bare.onnx")
    with pytest.raises(UsageError, match="grid is fixed"):
        OnnxPlanner(exported["velocity"], PlannerConfig(compensate_latency=True))
    checkpoint = str(shipped_checkpoint("push"))
    assert main(["export", "--checkpoint", checkpoint, "--mode", "single", "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


def test_a_goal_without_the_arm_is_masked_inside_the_graph(held_out, tmp_path):
    """A world model with ``goal_dims`` (``train --goal-keys``): the exported graph plans as torch
    does, and a goal whose arm differs gives the same targets on both."""
    import json
    import shutil

    from odeplan.export import export_planner
    from odeplan.runtime import OnnxPlanner
    from odeplan.world import ODEWorld

    checkpoint = shipped_checkpoint("push")
    shutil.copytree(checkpoint / "world", tmp_path / "world")
    shutil.copytree(checkpoint / "idm-sequential", tmp_path / "idm-sequential")
    config = json.loads((tmp_path / "world" / "config.json").read_text())
    dims = ODEWorld.load(checkpoint / "world").backbone.channels(("object_state",))
    config["model"]["goal_dims"] = list(dims)
    (tmp_path / "world" / "config.json").write_text(json.dumps(config))
    torch_planner = Planner.load(tmp_path / "world", tmp_path / "idm-sequential")
    onnx_planner = OnnxPlanner(export_planner(tmp_path, "sequential", tmp_path / "masked.onnx"))
    observations, goals = held_out
    moved = [{**g, "joint_states": g["joint_states"] + 0.3, "ee_pos": g["ee_pos"] + 0.05} for g in goals]
    expected = torch_planner.plan(_stack(observations), _stack(goals)).targets
    np.testing.assert_allclose(onnx_planner.plan(_stack(observations), _stack(goals)).targets, expected, atol=1e-4)
    np.testing.assert_allclose(onnx_planner.plan(_stack(observations), _stack(moved)).targets, expected, atol=1e-4)
    np.testing.assert_allclose(torch_planner.plan(_stack(observations), _stack(moved)).targets, expected, atol=1e-5)
    unmasked = Planner.load(checkpoint / "world", checkpoint / "idm-sequential")
    assert np.abs(unmasked.plan(_stack(observations), _stack(moved)).targets - expected).max() > 1e-3
