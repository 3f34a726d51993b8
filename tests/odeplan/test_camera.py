"""The camera backbone: a state checkpoint run from frames and proprioception."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from odeplan.backbones.camera import CameraConfig, ObjectEstimator
from odeplan.exceptions import UsageError

SHIPPED_PUSH = Path(__file__).resolve().parents[2] / "odeplan" / "checkpoints" / "push-state"


def _push_observation(seed: int, image_size: int) -> tuple[dict, dict]:
    """The first observation and the goal of a Push episode."""
    from sims import registry

    env = registry.make_env("push", image_size=image_size)
    try:
        return env.reset(seed), env.goal.observation()
    finally:
        env.close()


@pytest.fixture(scope="module")
def camera_checkpoint(tmp_path_factory):
    """Five Push episodes at 32×32 and a short fit on the shipped Push state checkpoint."""
    from odeplan.cli import main
    from sims.runs import collect

    root = tmp_path_factory.mktemp("camera")
    collect("push", 5, root / "push.hdf5", image_size=32, progress=False)
    args = ["train-camera", "--teacher", str(SHIPPED_PUSH), "--data", str(root / "push.hdf5"), "--out",
            str(root / "ck"), "--periodic", "3:4", "--steps", "30", "--width", "8", "--keypoints", "8",
            "--quiet"]  # fmt: skip
    assert main(args) == 0
    return root


def test_angles_with_a_symmetry_round_trip():
    """The training targets of a yaw, read back, give the yaw modulo its symmetry (90°)."""
    net = ObjectEstimator(CameraConfig(image_size=32, object_dims=(0, 1), periodic=((1, 4),)), np.array([0.1]),
                          np.array([0.3]))  # fmt: skip
    yaw = torch.tensor([0.0, 0.5, -0.7, 0.7 + np.pi / 2, 3.0])
    tokens = torch.stack([torch.randn(5), (yaw - 0.1) / 0.3], dim=1)
    back = net.decode_raw(net.raw_targets(tokens))
    assert torch.allclose(back[:, 0], tokens[:, 0])
    read = back[:, 1] * 0.3 + 0.1
    wrapped = torch.remainder(read - yaw + np.pi / 4, np.pi / 2) - np.pi / 4
    assert torch.allclose(wrapped, torch.zeros(5), atol=1e-5)
    assert bool((read.abs() <= np.pi / 4 + 1e-6).all())


def test_the_checkpoint_plans_from_frames_and_ignores_object_poses(camera_checkpoint):
    from odeplan.planner import Planner
    from odeplan.world import ODEWorld
    from sims.core.drivers import checkpoint_image_size, checkpoint_obs

    ck = camera_checkpoint / "ck"
    assert checkpoint_obs(ck) == "pixels" and checkpoint_image_size(ck) == 32
    report = json.loads((ck / "camera_report.json").read_text())
    assert len(report["rms_error"]) == 6 and all(np.isfinite(report["rms_error"]))
    world = ODEWorld.load(ck / "world")
    assert world.backbone.observed_keys == ("joint_states", "gripper_states", "ee_pos")
    obs, goal = _push_observation(1000, 32)
    planner = Planner.load(ck / "world", ck / "idm-velocity")
    planner.reset(goal)
    targets = planner.plan(obs).targets
    assert targets.shape[0] == 1 and np.isfinite(targets).all()
    # the object poses the simulator still reports are never read ...
    blind = {**obs, "object_state": obs["object_state"] + 0.3}
    planner.reset({**goal, "object_state": goal["object_state"] - 0.2})
    assert np.array_equal(planner.plan(blind).targets, targets)
    # ... the frame is
    s = world.tokens(obs)
    dark = world.tokens({**obs, "agentview_rgb": obs["agentview_rgb"] // 4})
    dims = world.backbone.object_dims
    assert not torch.equal(s[..., dims], dark[..., dims])
    assert torch.equal(s[..., world.backbone.proprio_dims], dark[..., world.backbone.proprio_dims])


def test_bad_inputs_are_named(camera_checkpoint, tmp_path):
    from odeplan.backbones.train_camera import train_camera
    from odeplan.world import ODEWorld

    ck = camera_checkpoint / "ck"
    world = ODEWorld.load(ck / "world")
    with pytest.raises(UsageError, match=r"\(B, 32, 32, 3\)"):
        world.backbone.estimator(torch.zeros(1, 64, 64, 3, dtype=torch.uint8), torch.zeros(1, 12))
    with pytest.raises(UsageError, match="agentview_rgb"):
        world.tokens({"joint_states": np.zeros(7)})
    with pytest.raises(UsageError, match="must read the state"):
        train_camera(ck, [camera_checkpoint / "push.hdf5"], tmp_path / "again", steps=1, progress=False)
    with pytest.raises(UsageError, match="must be a camera checkpoint"):
        train_camera(SHIPPED_PUSH, [camera_checkpoint / "push.hdf5"], tmp_path / "y", init=SHIPPED_PUSH, steps=0,
                     progress=False)  # fmt: skip
    with pytest.raises(UsageError, match="0 only with --init"):
        train_camera(SHIPPED_PUSH, [camera_checkpoint / "push.hdf5"], tmp_path / "y", steps=0, progress=False)
    with pytest.raises(UsageError, match="periodic index 9"):
        train_camera(SHIPPED_PUSH, [camera_checkpoint / "push.hdf5"], tmp_path / "x", periodic=[(9, 4)], steps=1,
                     progress=False)  # fmt: skip
    # an estimator swapped for another is refused, not silently used
    copy = tmp_path / "ck"
    import shutil

    shutil.copytree(ck, copy)
    weights = copy / "world" / "camera" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(UsageError, match="not the one"):
        ODEWorld.load(copy / "world")


def test_bench_replan_counts_the_camera_estimator_among_the_networks(camera_checkpoint):
    from odeplan.bench_replan import _networks, time_checkpoint_head
    from odeplan.planner import Planner

    ck = camera_checkpoint / "ck"
    planner = Planner.load(ck / "world", ck / "idm-velocity")
    assert any(net is planner.world.backbone.estimator for net in _networks(planner))
    obs, goal = _push_observation(1000, 32)
    row = time_checkpoint_head(planner, obs, goal, batches=(1,), repeats=8)["plan"][0]
    assert 0.0 <= row["outside_networks_share"] < 1.0


def test_obs_pixels_picks_or_checks_the_checkpoint(camera_checkpoint, capsys):
    from odeplan.cli import main

    # a state checkpoint named with --obs pixels is refused before anything runs
    assert main(["run", "--obs", "pixels", "--checkpoint", str(SHIPPED_PUSH), "--episodes", "1", "--quiet"]) == 2
    assert "reads the state" in capsys.readouterr().err
    # a task with no shipped pixel checkpoint says so
    assert main(["run", "--task", "gym:Pusher-v5", "--obs", "pixels", "--episodes", "1", "--quiet"]) == 2
    assert "pixels checkpoint" in capsys.readouterr().err
    # a camera checkpoint runs a closed-loop episode from frames
    out = camera_checkpoint / "run.json"
    assert main(["run", "--obs", "pixels", "--checkpoint", str(camera_checkpoint / "ck"), "--episodes", "1",
                 "--mode", "velocity", "--latency-ms", "5", "--quiet", "--json", str(out)]) == 0  # fmt: skip
    summary = json.loads(out.read_text())
    assert summary["obs"] == "pixels" and summary["limit_violations"] == 0 and summary["diverged"] == 0


def test_predict_draws_what_a_camera_model_predicts_beside_the_frames_it_read(camera_checkpoint, tmp_path):
    import imageio.v2 as imageio

    from odeplan.cli import main

    out = tmp_path / "predict"
    argv = ["predict", "--checkpoint", str(camera_checkpoint / "ck" / "world"), "--data",
            str(camera_checkpoint / "push.hdf5"), "--episode", "1", "--frames", "12", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert (out / "states.png").stat().st_size > 1000 and (out / "latents.png").stat().st_size > 1000
    frames = imageio.mimread(out / "scene.mp4", memtest=False)
    assert len(frames) == 13
    width = frames[0].shape[1]  # recorded | gap | predicted, each 32 pixels scaled to 256
    assert frames[0].shape[0] == 256 and width == 2 * 256 + 16


def test_onnxruntime_plans_a_camera_checkpoint_as_torch_does(camera_checkpoint, tmp_path):
    """The graph takes the camera's tokens (the estimator runs in torch); the file export, whose
    runtime would read the object poses, is refused."""
    from odeplan.export import export_planner
    from odeplan.planner import Planner

    ck = camera_checkpoint / "ck"
    obs, goal = _push_observation(1001, 32)
    plans = []
    for backend in ("torch", "onnxruntime"):
        planner = Planner.load(ck / "world", ck / "idm-velocity", backend=backend)
        planner.reset(goal)
        plans.append(planner.plan(obs).targets)
    assert np.abs(plans[0] - plans[1]).max() < 1e-4
    with pytest.raises(UsageError, match="camera frames"):
        export_planner(ck, "velocity", tmp_path / "p.onnx")


def test_heads_no_longer_amplify_inputs_that_never_varied(camera_checkpoint, tmp_path):
    """The goal's block height is 0.02 m in every demonstration, so heads trained before
    ``train-idm`` gave such inputs unit std itself divided it by their 1e-3 floor (made here
    from the shipped sequential head by putting the floor back). ``unamplify_constant_inputs``,
    which ``train-camera`` applies to its copies of the teacher's heads, gives it unit std
    again: the mended head plans as the floored one from the true goal and barely moves when
    the estimated height is 0.2 mm off."""
    import shutil

    from safetensors.torch import load_file, save_file

    from odeplan.backbones.train_camera import CONSTANT_STD, train_camera, unamplify_constant_inputs
    from odeplan.planner import Planner

    height = 18 + 14  # the goal's block height (token 14 of 18)
    floored, mended = tmp_path / "floored", tmp_path / "mended"
    shutil.copytree(SHIPPED_PUSH / "idm-sequential", floored)
    config = json.loads((floored / "config.json").read_text())
    assert config["stats"]["in_std"][height] == 1.0  # train-idm gave it unit std itself
    weights = load_file(str(floored / "model.safetensors"))
    weights["in_std"][height] = CONSTANT_STD
    config["stats"]["in_std"][height] = CONSTANT_STD
    save_file(weights, str(floored / "model.safetensors"))
    (floored / "config.json").write_text(json.dumps(config))
    shutil.copytree(floored, mended)
    assert unamplify_constant_inputs(mended) == [height]
    teacher = tmp_path / "teacher"  # a teacher with that head: train-camera's copy of it is mended
    shutil.copytree(SHIPPED_PUSH, teacher)
    shutil.rmtree(teacher / "idm-sequential")
    shutil.copytree(floored, teacher / "idm-sequential")
    train_camera(teacher, [camera_checkpoint / "push.hdf5"], tmp_path / "cam", init=camera_checkpoint / "ck", steps=0,
                 progress=False)  # fmt: skip
    copy = json.loads((tmp_path / "cam" / "idm-sequential" / "config.json").read_text())
    assert copy["constant_inputs_unit_std"] == [height] and copy["stats"]["in_std"][height] == 1.0
    obs, goal = _push_observation(1002, 0)
    moved = {**goal, "object_state": goal["object_state"] + np.array([0, 0, 2e-4, 0, 0, 0])}
    change = {}
    for name, head in (("floored", floored), ("mended", mended)):
        planner = Planner.load(SHIPPED_PUSH / "world", head)
        planner.reset(goal)
        exact = planner.plan(obs).targets
        planner.reset(moved)
        change[name] = (exact, np.abs(planner.plan(obs).targets - exact).max())
    assert np.abs(change["floored"][0] - change["mended"][0]).max() < 1e-4  # the height equals its mean
    assert change["mended"][1] < 0.05 * change["floored"][1], change


def test_a_rebased_estimator_gives_the_same_object_poses_in_another_teachers_units():
    """A teacher retrained on other data normalises by other means and stds; the rebased
    estimator reads the same frames (and proprioception, in the new units) to the same metres
    and radians, so a camera checkpoint follows its teacher without refitting."""
    from odeplan.backbones.camera import rebase_estimator
    from odeplan.backbones.state import StateBackbone

    rng = np.random.default_rng(0)
    keys, sizes = ("joint_states", "object_state"), (3, 4)
    old, new = (StateBackbone(keys, rng.normal(0, 0.3, 7), rng.uniform(0.05, 2.0, 7), sizes) for _ in range(2))
    dims = (3, 4, 5, 6)
    config = CameraConfig(image_size=16, width=8, keypoints=4, hidden=16, proprio_dims=3, object_dims=dims,
                          periodic=((3, 4),), reads_proprio=True)  # fmt: skip
    torch.manual_seed(0)
    net = ObjectEstimator(config, old.mean[[6]], old.std[[6]]).eval()
    frames = torch.from_numpy(rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8))
    joints = rng.normal(0, 0.5, (5, 3)).astype(np.float32)

    def metres(net: ObjectEstimator, state: StateBackbone) -> np.ndarray:
        p = torch.from_numpy((joints - state.mean[:3]) / state.std[:3])
        with torch.no_grad():
            return net(frames, p).numpy() * state.std[list(dims)] + state.mean[list(dims)]

    rebased = rebase_estimator(net, old, new)
    np.testing.assert_allclose(metres(rebased, new), metres(net, old), atol=2e-5)
    assert not np.allclose(metres(net, new), metres(net, old), atol=1e-2)  # not rebasing would move them
    with pytest.raises(UsageError, match="different states"):
        rebase_estimator(net, old, StateBackbone(("joint_states",), old.mean[:3], old.std[:3], (3,)))


def test_init_with_no_steps_carries_an_estimator_over_to_a_teacher(camera_checkpoint, tmp_path):
    """``train-camera --init CK --steps 0``: the estimator of CK, rebased onto --teacher, in a
    new checkpoint with that teacher's world model and heads (here the same teacher: the same
    tokens for the same frame)."""
    from odeplan.cli import main
    from odeplan.world import ODEWorld

    ck = camera_checkpoint / "ck"
    args = ["train-camera", "--teacher", str(SHIPPED_PUSH), "--data", str(camera_checkpoint / "push.hdf5"),
            "--out", str(tmp_path / "again"), "--init", str(ck), "--steps", "0", "--quiet"]  # fmt: skip
    assert main(args) == 0
    obs, _ = _push_observation(1001, 32)
    before, after = (ODEWorld.load(d / "world").tokens(obs) for d in (ck, tmp_path / "again"))
    torch.testing.assert_close(after, before, atol=1e-5, rtol=0)
    report = json.loads((tmp_path / "again" / "camera_report.json").read_text())
    assert report["init"] == str(ck) and report["steps"] == 0


@pytest.mark.parametrize("task", ["push", "pickplace"])
def test_shipped_camera_checkpoints_run_their_teachers_current_world_model_and_heads(task):
    """A camera checkpoint holds copies of its state teacher's networks. When the state
    checkpoint's heads are replaced, the copies must be too (they once lagged two generations:
    Push displaced 0.40 from frames against 0.94 from the state). Equal up to the inputs that
    never varied, which the copies give unit std (``unamplify_constant_inputs``). A head of its
    own (the manifest's ``own_heads``: trained on the teacher's world model and chosen on the
    camera's choice seeds) names the teacher's head it was measured beside, so a change of the
    teacher's head still fails here until the camera checkpoint is measured again. A camera
    checkpoint rebuilt on a new teacher world model that lost to itself on its choice seeds keeps
    its own world model and heads (the manifest's ``teacher_world_kept``, naming both world
    models); a further change of the teacher's fails here again."""
    from safetensors.torch import load_file

    from odeplan.backbones.train_camera import CONSTANT_STD
    from odeplan.idm import world_hash

    root = Path(__file__).resolve().parents[2] / "odeplan" / "checkpoints"
    teacher, camera = root / f"{task}-state", root / f"{task}-pixels"
    manifest = json.loads((camera / "manifest.json").read_text())
    kept = manifest.get("teacher_world_kept")
    if kept is not None:  # measured beside a rebuild on the teacher's new world model, and kept
        assert kept["teacher_world"] == world_hash(teacher / "world"), f"{teacher.name}'s world model changed again"
        assert kept["world"] == world_hash(camera / "world"), f"{camera.name}/world is not the one measured"
        for part in ("idm-sequential", "idm-velocity"):
            config = json.loads((camera / part / "config.json").read_text())
            assert config["world_hash"] == kept["world"], f"{camera.name}/{part} runs another world model"
        return
    own = manifest.get("own_heads", {})
    assert set(own) <= {"idm-sequential", "idm-velocity", "bc"}, own  # the world model is always the teacher's
    for part in ("world", "idm-sequential", "idm-velocity", "bc"):
        if part in own:
            config = json.loads((camera / part / "config.json").read_text())
            assert own[part]["teacher_head"] == world_hash(teacher / part), f"{teacher.name}/{part} changed since"
            assert own[part]["head"] == world_hash(camera / part), f"{camera.name}/{part} is not the one measured"
            assert config["world_hash"] == world_hash(teacher / "world"), f"{camera.name}/{part}: another world"
            continue
        want = load_file(str(teacher / part / "model.safetensors"))
        have = load_file(str(camera / part / "model.safetensors"))
        assert set(have) == set(want), part
        for name, tensor in want.items():
            if name == "in_std":
                tensor = torch.where(tensor <= CONSTANT_STD * (1 + 1e-4), torch.ones_like(tensor), tensor)
            assert torch.equal(have[name], tensor), f"{camera.name}/{part}: {name} is not {teacher.name}'s"


def test_bench_camera_gives_the_estimators_error_per_situation_in_metres(camera_checkpoint, tmp_path, capsys):
    """The benchmark's errors match the same errors computed from the observations through the
    loaded world model (yaw wrapped by its 90° symmetry); the situations split the episode frames."""
    from odeplan.bench_camera import bench_camera, shifted
    from odeplan.cli import main
    from odeplan.data import EpisodeReader
    from odeplan.world import ODEWorld

    ck, data = camera_checkpoint / "ck", camera_checkpoint / "push.hdf5"
    result = bench_camera(ck, [data], shifts=(3,), progress=False)
    backbone = ODEWorld.load(ck / "world").backbone
    dims = backbone.object_dims
    frames, goals = [], []
    for ep in EpisodeReader(data).episodes():
        for obs, out in ((ep.obs, frames), ({k: v[None] for k, v in ep.goal.items()}, goals)):
            est = backbone.encode(obs)[:, 0].numpy()[:, dims] * backbone.std[dims] + backbone.mean[dims]
            err = est - obs["object_state"]
            err[:, 3] = (err[:, 3] + np.pi / 4) % (np.pi / 2) - np.pi / 4
            out.append(err)
    rms = lambda errs: np.sqrt(np.mean(np.concatenate(errs) ** 2, axis=0))  # noqa: E731
    s = result["situations"]
    np.testing.assert_allclose(s["goal_image"]["rms"], rms(goals), rtol=1e-3, atol=1e-6)
    parts = ("hand_near_object", "object_lifted", "object_clear")
    assert sum(s[p]["frames"] for p in parts) == len(np.concatenate(frames)) == s["all"]["frames"] - len(goals)
    pooled = np.sqrt(sum(s[p]["frames"] * np.square(s[p]["rms"]) for p in parts if s[p]["frames"]) /
                     len(np.concatenate(frames)))  # fmt: skip
    np.testing.assert_allclose(pooled, rms(frames), rtol=1e-3, atol=1e-6)
    assert s["hand_near_object"]["frames"] > 0  # the expert pushes: its hand is beside the block
    assert s["all"]["copy_first_frame_rms"][0] > 0.0 and s["all"]["copy_first_frame_rms"][4] == 0.0  # the target stays
    assert [p["kind"] for p in result["perturbed"]] == ["brightness", "brightness", "shift_px"]
    assert np.isfinite(result["prediction_16"]["camera"]) and result["prediction_16"]["starts"] > 0
    # the fit's own report splits its held-out frames the same way, the pooled figure its overall one
    report = json.loads((ck / "camera_report.json").read_text())
    assert report["situations"]["all"]["frames"] == report["frames_held_out"]
    np.testing.assert_allclose(report["situations"]["all"]["rms"], report["rms_error"], rtol=1e-5)
    # a frame shifted by 3 pixels carries its content 3 pixels along
    dot = np.zeros((1, 32, 32, 3), np.uint8)
    dot[0, 16, 16] = 255
    y, x = np.argwhere(shifted(dot, 3, np.random.default_rng(0))[0, :, :, 0])[0]
    assert 2.5 <= np.hypot(y - 16, x - 16) <= 3.5
    # the command prints the table and writes the JSON; a state checkpoint is refused by name
    out = tmp_path / "camera.json"
    assert main(["bench", "camera", "--checkpoint", str(ck), "--data", str(data), "--quiet", "--json", str(out)]) == 0
    assert "hand_near_object" in capsys.readouterr().out and json.loads(out.read_text())["frames"] == s["all"]["frames"]
    assert main(["bench", "camera", "--checkpoint", str(SHIPPED_PUSH), "--data", str(data), "--quiet"]) == 2
    assert "not camera frames" in capsys.readouterr().err
