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
