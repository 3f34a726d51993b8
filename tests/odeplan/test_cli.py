"""The command line: arguments are checked, commands write what they promise."""

from __future__ import annotations

import json

import pytest

from odeplan.cli import main
from odeplan.exceptions import UsageError
from odeplan.train import train_world_model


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


def test_demo_plans_with_the_shipped_checkpoint_and_writes_video_and_summary(tmp_path):
    video, summary = tmp_path / "demo.mp4", tmp_path / "demo.json"
    code = main(["demo", "--episodes", "1", "--video", str(video), "--json", str(summary), "--quiet"])
    assert code == 0 and video.stat().st_size > 1000
    result = json.loads(summary.read_text())
    assert result["policy"] == "planner" and result["task"] == "push" and result["obs"] == "state"
    assert result["mode"] == "velocity"
    assert result["limit_violations"] == 0 and result["faults"] == 0
    assert result["replan_ms_p50"] > 0 and result["episodes_detail"][0]["replans"] > 10


def test_collect_train_train_idm_run_chain(tmp_path):
    data, runs = tmp_path / "push.hdf5", tmp_path / "runs"
    argv = ["collect", "--task", "push", "--episodes", "3", "--out", str(data), "--image-size", "0", "--quiet"]
    assert main(argv) == 0
    world = runs / "wm"
    argv = ["train", "--data", str(data), "--out", str(world), "--size", "ci", "--steps", "20", "--quiet"]
    assert main([*argv, "--device", "auto"]) == 0  # a GPU where there is one, else this CPU
    for mode in ("sequential", "bc"):
        out = runs / ("bc" if mode == "bc" else f"idm-{mode}")
        argv = ["train-idm", "--world", str(world / "checkpoint"), "--data", str(data), "--out", str(out)]
        # an ensemble baseline, and a planner's head trained with its plan hidden on half the samples
        members = ["--members", "2"] if mode == "bc" else ["--plan-dropout", "0.5"]
        assert main([*argv, "--mode", mode, "--steps", "20", "--quiet", "--device", "auto", *members]) == 0
        assert (out / "checkpoint" / "model.safetensors").exists()
        saved = json.loads((out / "checkpoint" / "config.json").read_text())
        assert saved["idm"]["members"] == (2 if mode == "bc" else 1)
        assert saved["train"]["plan_dropout"] == (0.0 if mode == "bc" else 0.5)
        # inputs that never varied (the goal's block height, its fingers) get unit std, not the floor
        std = json.loads((out / "checkpoint" / "config.json").read_text())["stats"]["in_std"]
        assert min(std) >= 1e-3 and 1.0 in std and 18 + 14 in [i for i, v in enumerate(std) if v == 1.0]
    ck = tmp_path / "ck"
    ck.mkdir()
    for name, src in (("world", world), ("idm-sequential", runs / "idm-sequential"), ("bc", runs / "bc")):
        (ck / name).symlink_to(src / "checkpoint")
    for policy in ("planner", "bc", "open-loop"):
        report = tmp_path / f"{policy}.json"
        argv = ["run", "--checkpoint", str(ck), "--policy", policy, "--episodes", "1", "--json", str(report)]
        assert main([*argv, "--quiet", *(["--latency-ms", "3"] if policy == "planner" else [])]) == 0
        result = json.loads(report.read_text())
        if policy == "planner":  # every plan charged 3 ms, whatever this machine took
            assert result["latency"] == "fixed 3.0 ms" and result["replan_ms_p50"] == pytest.approx(3.0)
            assert result["mode"] == "sequential"  # no --mode, no manifest: the folder's only head
        assert {"success_rate", "limit_violations", "missed_deadlines", "replan_ms_p50", "episodes_detail"} <= set(
            result
        )
        assert result["limit_violations"] == 0 and result["faults"] == 0
    report = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(world / "checkpoint"), "--data", str(data), "--json", str(report)]) == 0
    assert {"mse_16", "copy_mse_16", "effective_rank", "backward_16", "ms_per_frame"} <= set(
        json.loads(report.read_text())
    )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--task", "stack", "--out", "x.hdf5"], "unknown task 'stack'; expected one of reach, push"),
        (["run", "--task", "metaworld:stack-v3"], "unknown Meta-World task 'metaworld:stack-v3'"),
        (["collect", "--episodes", "0", "--out", "x.hdf5"], "expected a positive integer, got 0"),
        (["collect", "--image-size", "7", "--out", "x.hdf5"], "image size must be 0"),
        (["bench", "planner"], "invalid choice: 'planner'"),
        (["run", "--policy", "teleop"], "invalid choice: 'teleop'"),
        (["run", "--latency-ms", "-2"], "expected a finite number >= 0, got -2.0"),
        (["train-idm", "--world", "w", "--data", "d", "--out", "o", "--lr", "-1"], "expected a positive finite number"),
    ],
)
def test_bad_arguments_name_the_value_and_the_choices(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_train_and_predict_on_state_and_pixel_observations(tmp_path):
    from odeplan.backbones.conv import ConvConfig
    from odeplan.backbones.train_conv import train_backbone
    from sims.runs import collect

    data = tmp_path / "reach.hdf5"
    collect("reach", 4, data, image_size=16, progress=False)
    run = tmp_path / "state"
    assert main(["train", "--data", str(data), "--out", str(run), "--size", "ci", "--steps", "20", "--quiet",
                 "--obs-noise", "joint_states=0.005,object_state=0.003", "--rec-both-sides"]) == 0  # fmt: skip
    config = json.loads((run / "checkpoint" / "config.json").read_text())
    assert min(config["backbone"]["std"]) >= 0.01 - 1e-9  # the default floor, 1 cm (or rad)
    assert config["loss"]["rec_both_sides"] is True
    assert "rec_before" in (run / "log.csv").read_text().splitlines()[0].split(",")
    assert main(["predict", "--checkpoint", str(run / "checkpoint"), "--data", str(data), "--frames", "10",
                 "--out", str(tmp_path / "p_state")]) == 0  # fmt: skip
    assert (tmp_path / "p_state" / "states.png").stat().st_size > 1000
    assert (tmp_path / "p_state" / "scene.mp4").stat().st_size > 1000  # recorded | the predicted states drawn
    assert (tmp_path / "p_state" / "latents.png").stat().st_size > 1000
    argv = ["predict", "--checkpoint", str(run / "checkpoint"), "--data", str(data), "--out", str(tmp_path / "p_two")]
    assert main([*argv, "--anchor", "5", "--latent-anchors", "0,5"]) == 0  # before and after a disturbance
    assert (tmp_path / "p_two" / "latents.png").stat().st_size > 1000
    assert main([*argv, "--latent-anchors", "0,100000"]) == 2  # a frame the episode does not have
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "y"), "--obs-noise", "wrist_force=1",
                 "--quiet"]) == 2  # fmt: skip
    with pytest.raises(UsageError, match="std_floor"):  # not quietly replaced by the default
        train_world_model(data, tmp_path / "z", std_floor=0.0, progress=False)
    train_backbone(data, tmp_path / "conv", ConvConfig(image_size=16, channels=8, width=16), steps=5, progress=False)
    run = tmp_path / "pixels"
    argv = ["train", "--data", str(data), "--out", str(run), "--obs", "pixels", "--backbone", str(tmp_path / "conv")]
    assert main([*argv, "--size", "ci", "--steps", "20", "--quiet"]) == 0
    result = json.loads((run / "eval.json").read_text())
    assert {"psnr_16", "ssim_16", "dyn_recon_psnr", "ae_psnr", "copy_psnr_16", "goal_psnr_16"} <= result.keys()
    assert main(["predict", "--checkpoint", str(run / "checkpoint"), "--data", str(data), "--frames", "8", "--backward",
                 "--gif", "--out", str(tmp_path / "p_px")]) == 0  # fmt: skip
    assert (tmp_path / "p_px" / "predict.gif").stat().st_size > 1000
    with pytest.raises(SystemExit):
        main(["train", "--data", str(data), "--out", str(run), "--obs", "video"])
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "x"), "--obs", "pixels", "--quiet"]) == 2


def test_bench_world_model_scores_every_variant_in_pixels_with_a_conv_backbone(tmp_path, monkeypatch, capsys):
    from odeplan import bench_world
    from odeplan import train as train_module
    from odeplan.backbones.conv import ConvConfig
    from odeplan.backbones.train_conv import train_backbone
    from sims.runs import collect

    data = tmp_path / "reach.hdf5"
    collect("reach", 4, data, image_size=16, progress=False)
    train_backbone(data, tmp_path / "conv", ConvConfig(image_size=16, channels=8, width=16), steps=5, progress=False)
    monkeypatch.setitem(
        train_module.SIZES, "ci", train_module.SizePreset(8, 1, 32, 4, 4, 1)
    )  # a few steps: the plumbing, not quality
    out = tmp_path / "world.json"
    argv = ["bench", "world-model", "--data", str(data), "--backbone", str(tmp_path / "conv"), "--lr", "1e-3"]
    argv += ["--out", str(tmp_path / "bw"), "--train-seeds", "0,1", "--quiet"]
    assert main([*argv, "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["obs"] == "pixels (conv)" and result["lr"] == 1e-3 and result["seeds"] == [0, 1]
    assert result["std_floor"] is None  # frames are not normalised by a state std
    assert result["episodes"] == {"train": 2, "validation": 1, "test": 1}
    assert not list((tmp_path / "bw").glob("*/training.pid"))  # every claim released once scored
    for name in bench_world.VARIANTS:
        scores = result["test"][name]
        assert all(len(scores[k]["values"]) == 2 for k in ("psnr_16", "ssim_16", "dyn_recon_psnr", "model_16")), name
    sparse = result["test"][bench_world.EVERY_THIRD]
    for key in ("interp_psnr", "linear_interp_psnr"):
        assert 0 < sparse[key]["mean"] < 100, key
    assert sparse["interp_bridge_mse"]["mean"] >= 0  # the pinned paths, checked against linear interpolation too
    assert {c["metric"] for c in result["targets"] if c["better"] == bench_world.EVERY_THIRD} == {
        "interp_mse", "interp_bridge_mse"}  # fmt: skip
    for key in ("ae_psnr", "copy_psnr_16", "goal_psnr_16", "backward_psnr_16"):
        assert 0 < result["test"]["odeworld"][key]["mean"] < 100, key
    assert {c["worse"] for c in result["targets"]} >= {"discrete", "consistency", "goal baseline", "no_decoupling"}
    printed = capsys.readouterr().out
    assert "feature MSE 16" in printed and "beyond spread" in printed
    # a rerun finds every model scored and trains nothing
    train_variant = bench_world.train_variant
    monkeypatch.setattr(bench_world, "train_variant", lambda *a, **k: pytest.fail("retrained a finished model"))
    assert main([*argv, "--json", str(tmp_path / "again.json")]) == 0
    assert json.loads((tmp_path / "again.json").read_text())["test"] == result["test"]
    # --rescore scores the trained models again, trains none, and keeps the first scores
    monkeypatch.setattr(bench_world, "train_variant", train_variant)
    monkeypatch.setattr(train_module.Trainer, "run", lambda *a, **k: pytest.fail("trained in a rescore"))
    first = tmp_path / "bw" / "odeworld-s0" / "scores.json"
    before = first.read_text()
    assert main([*argv, "--rescore", "--variants", "odeworld", "--json", str(tmp_path / "re.json")]) == 0
    assert (tmp_path / "bw" / "odeworld-s0" / "scores.previous.json").read_text() == before
    assert json.loads((tmp_path / "re.json").read_text())["test"]["odeworld"] == result["test"]["odeworld"]
    saved = tmp_path / "bw" / "odeworld-s1" / "checkpoint" / "config.json"
    config = json.loads(saved.read_text())
    config["loss"]["rollout_weight"] = 2.0  # trained under another default: not to be scored as today's
    saved.write_text(json.dumps(config))
    assert main([*argv, "--json", str(tmp_path / "stale.json")]) == 2
    assert "another loss" in capsys.readouterr().err and not (tmp_path / "stale.json").exists()
    assert main(["bench", "world-model", "--backbone", str(tmp_path / "conv")]) == 2  # no --data
    assert main(["bench", "world-model", "--data", str(data), "--variants", "odeworld,bogus", "--quiet"]) == 2
