"""The command line: arguments are checked, commands write what they promise."""

from __future__ import annotations

import json

import pytest

from odeplan.cli import main


def test_collect_then_bench_experts_writes_json(tmp_path, capsys):
    out = tmp_path / "push.hdf5"
    assert (
        main(["collect", "--task", "push", "--episodes", "1", "--out", str(out), "--image-size", "16", "--quiet"]) == 0
    )
    assert out.exists()
    report = tmp_path / "experts.json"
    assert main(["bench", "experts", "--task", "reach", "--seeds", "2", "--json", str(report), "--quiet"]) == 0
    result = json.loads(report.read_text())
    assert result["success"] == {"reach": 1.0}
    assert "| reach |" in capsys.readouterr().out


def test_bench_tracker_reports_every_backend(tmp_path):
    report = tmp_path / "tracker.json"
    assert main(["bench", "tracker", "--steps", "150", "--repeats", "1", "--json", str(report), "--quiet"]) == 0
    result = json.loads(report.read_text())
    for backend in ("osqp", "daqp", "osqp_qpsolvers"):
        r = result["backends"][backend]
        assert r["median_us"] > 0 and r["p99_us"] >= r["median_us"]
        assert r["violations"] == 0
    assert {"median_us", "p99_us", "violations", "tracking_error_rad"} <= result.keys()


def test_demo_writes_video_and_summary(tmp_path):
    video, summary = tmp_path / "demo.mp4", tmp_path / "demo.json"
    code = main(
        ["demo", "--task", "reach", "--episodes", "1", "--video", str(video), "--json", str(summary), "--quiet"]
    )
    assert code == 0 and video.stat().st_size > 1000
    result = json.loads(summary.read_text())
    assert result["success_rate"] == 1.0 and result["limit_violations"] == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--task", "stack", "--out", "x.hdf5"], "invalid choice: 'stack'"),
        (["collect", "--episodes", "0", "--out", "x.hdf5"], "expected a positive integer, got 0"),
        (["collect", "--image-size", "7", "--out", "x.hdf5"], "image size must be 0"),
        (["bench", "planner"], "invalid choice: 'planner'"),
    ],
)
def test_bad_arguments_name_the_value_and_the_choices(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
