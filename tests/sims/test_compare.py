"""``odeplan bench compare``: paired differences of two ``bench robust`` runs on the same seeds."""

from __future__ import annotations

import json
import math

import pytest

from odeplan.cli import main
from sims.bench.compare import compare_runs
from sims.exceptions import SimConfigError


def robust_json(path, failed: dict[str, list[int]], seed: int = 3000, episodes: int = 4, **extra):
    """A ``bench robust`` JSON with these failed seeds per family ('nominal' among them)."""
    row = {k: {"applicable": True, "success_rate": 1 - len(v) / episodes, "failed_seeds": v, "limit_violations": 0}
           for k, v in failed.items() if k != "nominal"}  # fmt: skip
    run = {"task": "push", "policy": "planner", "mode": "velocity", "checkpoint": None, "seed": seed,
           "episodes": episodes, "scale": 1.0, "nominal": {"failed_seeds": failed["nominal"], "limit_violations": 0},
           "disturbances": {**row, "goal": {"applicable": False, "why": "no goal"}}, **extra}  # fmt: skip
    path.write_text(json.dumps(run))
    return path


def test_the_difference_and_its_paired_standard_error_come_from_the_per_seed_outcomes(tmp_path):
    # A succeeds on seeds 3000, 3001, 3003 under noise; B only on 3000: d = (0, 1, 0, 1)
    a = robust_json(tmp_path / "a.json", {"nominal": [], "noise": [3002], "stale": [3001]})
    b = robust_json(tmp_path / "b.json", {"nominal": [], "noise": [3001, 3002, 3003], "shove": []})
    result = compare_runs(a, b)
    noise = result["families"]["noise"]
    assert noise["a"] == 0.75 and noise["b"] == 0.25 and noise["difference"] == 0.5
    assert noise["standard_error"] == pytest.approx(math.sqrt((4 * 0.25) / 3 / 4))  # std(d, ddof=1) / √n
    assert noise["only_a"] == [3001, 3003] and noise["only_b"] == []
    # the same outcomes on both sides: no difference and no spread, whatever the rates
    assert result["families"]["nominal"]["difference"] == 0 and result["families"]["nominal"]["standard_error"] == 0
    assert result["only_in_a"] == ["stale"] and result["only_in_b"] == ["shove"]
    assert "goal" not in result["families"]  # not applicable on either side
    assert result["latency"] == [None, None]


def test_runs_with_other_latencies_are_compared_and_the_difference_said(tmp_path, capsys):
    a = robust_json(tmp_path / "a.json", {"nominal": [], "noise": []}, latency="measured")
    b = robust_json(tmp_path / "b.json", {"nominal": [], "noise": [3000]}, latency="fixed 4.0 ms")
    assert main(["bench", "compare", "--runs", f"{a},{b}", "--quiet"]) == 0
    assert "latency differs: A measured, B fixed 4.0 ms" in capsys.readouterr().out


def test_runs_on_other_seeds_or_without_per_seed_outcomes_are_refused(tmp_path):
    a = robust_json(tmp_path / "a.json", {"nominal": [], "noise": []})
    with pytest.raises(SimConfigError, match="seed 3000 against 1000"):
        compare_runs(a, robust_json(tmp_path / "b.json", {"nominal": [], "noise": []}, seed=1000))
    old = json.loads(a.read_text())
    del old["disturbances"]["noise"]["failed_seeds"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(SimConfigError, match="no per-seed outcomes"):
        compare_runs(a, tmp_path / "old.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(SimConfigError, match="not JSON"):
        compare_runs(a, tmp_path / "bad.json")
    with pytest.raises(SimConfigError, match="no file"):
        compare_runs(a, tmp_path / "missing.json")


def test_bench_compare_reads_what_bench_robust_writes(tmp_path, capsys):
    """Two real runs of the scripted expert on Reach: it compared with itself differs nowhere."""
    for name in ("a", "b"):
        report = str(tmp_path / f"{name}.json")
        assert main(["bench", "robust", "--task", "reach", "--policy", "expert", "--disturbances", "late",
                     "--episodes", "2", "--seed", "3000", "--json", report, "--quiet"]) == 0  # fmt: skip
    out = tmp_path / "compare.json"
    runs = f"{tmp_path / 'a.json'},{tmp_path / 'b.json'}"
    assert main(["bench", "compare", "--runs", runs, "--json", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert set(result["families"]) == {"nominal", "late"}
    assert all(f["difference"] == 0 and f["only_a"] == f["only_b"] == [] for f in result["families"].values())
    printed = capsys.readouterr().out
    assert "| late |" in printed and "latency differs" not in printed
    with pytest.raises(SystemExit):  # one path: refused by argparse
        main(["bench", "compare", "--runs", str(tmp_path / "a.json")])
    assert main(["bench", "compare"]) == 2  # no --runs: a usage error, said in one line
