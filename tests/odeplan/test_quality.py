"""A CI-sized ODEWorld trained on Push demonstrations (state observations) predicts better
than copying the first frame, than linear extrapolation and than copying its goal, 16 frames
ahead (frames inside the held-out episodes)."""

from __future__ import annotations

import json

import pytest

from odeplan.cli import main


@pytest.mark.slow
def test_ci_size_model_beats_copy_and_linear_extrapolation(tmp_path):
    from sims.runs import collect

    data = tmp_path / "push.hdf5"
    collect("push", 40, data, image_size=0, progress=False)
    report = tmp_path / "eval.json"
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--size", "ci", "--json", str(report)]
    assert main([*argv, "--quiet"]) == 0
    result = json.loads(report.read_text())
    assert result["model_16"] < result["copy_16"], result
    assert result["model_16"] < result["linear_16"], result
    assert result["model_16"] < result["goal_16"], result


@pytest.mark.slow
def test_rollout_term_keeps_pickplace_predictions_ahead_of_copying_the_goal_at_64_frames(tmp_path):
    """PickPlace, CI size, 40 expert episodes: PT-Flow with the rollout term predicts 64 frames
    ahead (frames the held-out episodes have) at under half the error of copying the goal,
    and no worse than PT-Flow alone; its integrated latent stays near f_dyn's sphere.
    (Measured at this size on seeds 0 and 1: 0.11–0.13 against 0.62 for the goal and
    0.99–1.00 for PT-Flow alone, whose latent leaves the sphere.)"""
    from odeplan.bench_world import bench_world_model
    from sims.runs import collect

    data = tmp_path / "pickplace.hdf5"
    collect("pickplace", 40, data, image_size=0, progress=False)
    result = bench_world_model(data, size="ci", out=tmp_path / "bw", seeds=(0,), progress=False, lr=1e-3,
                               variants=["odeworld", "odeworld_rollout"])  # fmt: skip
    assert result["std_floor"] == 0.01  # the default floor, recorded
    test = result["test"]
    rollout, plain = test["odeworld_rollout"], test["odeworld"]
    assert rollout["model_64"]["mean"] < 0.5 * plain["goal_64"]["mean"], (rollout["model_64"], plain["goal_64"])
    assert rollout["model_64"]["mean"] <= plain["model_64"]["mean"], (rollout["model_64"], plain["model_64"])
    assert rollout["model_16"]["mean"] < plain["copy_16"]["mean"]
    assert rollout["latent_norm_drift_64"]["mean"] < 0.1, rollout["latent_norm_drift_64"]
