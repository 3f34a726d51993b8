"""Meta-World tasks through the project's layout: seeds, targets, the expert, the closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")  # in the dev and metaworld extras: CI has it

from sims.core.frame_env import FrameLoop
from sims.core.loop import run_episode
from sims.exceptions import EpisodeFileError, InvalidActionError, SimConfigError, UnknownTaskError
from sims.metaworld.mocap import ACTION_LAYOUT, TARGET_STEPS, MetaWorldEnv, metaworld_name, task_names


@pytest.fixture(scope="module")
def push():
    env = MetaWorldEnv("metaworld:push-v3", image_size=0)
    yield env
    env.close()


def test_every_metaworld_task_is_named_and_unknown_ones_get_a_hint():
    names = task_names()
    assert len(names) == 50 and "metaworld:drawer-open-v3" in names
    with pytest.raises(UnknownTaskError, match=r"unknown Meta-World task 'metaworld:pushh-v3'"):
        metaworld_name("metaworld:pushh-v3")
    with pytest.raises(UnknownTaskError, match=r"did you mean .*metaworld:drawer-open-v3"):
        metaworld_name("metaworld:drawer-v3")


def test_seeds_reproduce_the_scene_and_differ_between_them(push):
    a, _ = push.reset(3)
    b, _ = push.reset(3)
    c, _ = push.reset(4)
    np.testing.assert_array_equal(a["object_state"], b["object_state"])
    assert not np.allclose(a["object_state"], c["object_state"])
    assert a["joint_states"].shape == (7,) and a["gripper_states"].shape == (2,) and a["ee_pos"].shape == (3,)


def test_a_seed_played_again_keeps_the_goal_its_expert_finds(push):
    push.reset(6)
    kept = push.goal.observation()
    push.reset(7)
    again, _ = push.reset(6)
    fresh = push._expert_goal(6).observation()  # the expert played from scratch
    for key in kept:
        np.testing.assert_array_equal(push.goal.observation()[key], kept[key])
        np.testing.assert_array_equal(fresh[key], kept[key])
    restart, _ = push.reset(6)
    for key in again:
        np.testing.assert_array_equal(restart[key], again[key])


def test_expert_targets_round_trip_to_its_actions_and_solve_the_task(push):
    obs, _ = push.reset(5)
    target = push.expert_target()
    delta = (target[:3] - obs["ee_pos"]) / (push.env.action_scale * TARGET_STEPS)
    np.testing.assert_allclose(push.action(target), np.clip(np.r_[delta, target[3]], -1, 1))
    goal = push.goal
    assert goal is not None and goal.state["object_state"].shape == obs["object_state"].shape
    for _ in range(push.max_steps):
        obs, _, success, truncated, _ = push.step(push.expert_target())
        if success or truncated:
            break
    assert success  # Meta-World's own success test
    # the recorded goal is where the expert took the object: near where it ends now
    np.testing.assert_allclose(goal.state["object_state"][1:4], obs["object_state"][1:4], atol=0.03)
    with pytest.raises(InvalidActionError, match="4 finite values"):
        push.step(np.array([0.0, np.nan, 0.0, 0.0]))


def test_frames_are_64_pixels_and_the_goal_has_one():
    env = MetaWorldEnv("metaworld:reach-v3", image_size=32)
    try:
        obs, _ = env.reset(0)
        assert obs["agentview_rgb"].shape == (32, 32, 3) and obs["agentview_rgb"].dtype == np.uint8
        assert env.goal is not None and env.goal.image is not None and env.goal.image.shape == (32, 32, 3)
    finally:
        env.close()


class _Faulty:
    name = "faulty"

    def __init__(self, fail: str) -> None:
        self.fail = fail

    def reset(self, obs, goal):
        pass

    def due(self, time):
        return True

    def step(self, obs, time):
        if self.fail == "step":
            raise RuntimeError("planner crashed")

    def target(self, time):
        return np.full(4, np.nan) if self.fail == "nan" else np.zeros(4)

    def report(self):
        return {}

    def defer(self, time):
        pass


@pytest.mark.parametrize("fail", ["step", "nan"])
def test_closed_loop_never_raises_on_a_faulty_driver(fail):
    env = MetaWorldEnv("metaworld:reach-v3", image_size=0, max_steps=30)
    try:
        result = run_episode(FrameLoop(env), _Faulty(fail), seed=0)
    finally:
        env.close()
    assert result.faults == 30 and not result.success and result.duration == pytest.approx(30 * env.dt)
    assert result.fault_messages[0]


def test_collect_train_and_plan_end_to_end_at_a_tiny_size(tmp_path, tiny_checkpoint):
    from odeplan.cli import main
    from odeplan.data import EpisodeReader

    data = tmp_path / "reach.hdf5"
    assert main(["collect", "--task", "metaworld:reach-v3", "--episodes", "4", "--out", str(data), "--image-size",
                 "0", "--quiet"]) == 0  # fmt: skip
    reader = EpisodeReader(data)
    assert len(reader) == 4 and reader.env_args["action_layout"] == ACTION_LAYOUT and reader.fps == 80.0
    episode = reader.episode(0)
    assert episode.success and episode.actions.shape == (len(episode), 4) and "ee_pos" in episode.goal
    ck = tiny_checkpoint(data, tmp_path, "sequential", steps=20)
    report = tmp_path / "run.json"
    argv = ["run", "--task", "metaworld:reach-v3", "--checkpoint", str(ck), "--episodes", "1", "--seed", "1000"]
    assert main([*argv, "--json", str(report), "--quiet"]) == 0
    summary = json.loads(report.read_text())
    assert summary["episodes"] == 1 and summary["faults"] == 0  # deadlines depend on the machine's load: not here
    assert summary["episodes_detail"][0]["replans"] >= 2  # it replanned, every 0.125 s
    with pytest.raises(SystemExit):
        main(["run", "--task", "metaworld:nope-v3"])


def test_settle_frames_record_the_goal_held_after_success(tmp_path):
    """``collect --settle-frames 5``: the same demonstration, 5 frames longer, its success and the
    frame of success unchanged, ending where the goal observation was taken (the expert going on
    for ``GOAL_SETTLE_STEPS`` after success); refused when negative or outside a recording."""
    from odeplan.data import EpisodeReader
    from sims.core.drivers import ExpertDriver
    from sims.metaworld.mocap import GOAL_SETTLE_STEPS
    from sims.runs import collect

    for k in (0, GOAL_SETTLE_STEPS):
        collect("metaworld:push-v3", 2, tmp_path / f"s{k}.hdf5", image_size=0, progress=False, settle_frames=k)
    plain, settled = (EpisodeReader(tmp_path / f"s{k}.hdf5") for k in (0, GOAL_SETTLE_STEPS))
    assert "settle_frames" not in plain.env_args and settled.env_args["settle_frames"] == GOAL_SETTLE_STEPS
    for i in range(2):
        a, b = plain.episode(i), settled.episode(i)
        assert a.seed == b.seed and a.success and b.success and len(b) == len(a) + GOAL_SETTLE_STEPS
        np.testing.assert_array_equal(a.obs["ee_pos"][:-1], b.obs["ee_pos"][: len(a) - 1])  # the same until success
        assert not b.dones[:-2].any() and list(b.dones[-2:]) == list(a.dones[-2:]) == [1, 1]  # the end, as before
        goal = b.goal["object_state"]  # where the settled episode ends, not the plain one
        end = np.linalg.norm(b.obs["object_state"][-1] - goal)
        assert end < 0.01 < np.linalg.norm(a.obs["object_state"][-1] - goal), (i, end)
    limit = len(plain.episode(0)) + 2  # seed 0's success, then 2 steps to the time limit
    env = MetaWorldEnv("metaworld:push-v3", image_size=0, max_steps=limit)
    try:
        loop = FrameLoop(env)
        with pytest.raises(SimConfigError, match="settle_frames"):
            run_episode(loop, ExpertDriver(loop), seed=0, settle_frames=3)  # not recording
        with pytest.raises(SimConfigError, match="settle_frames"):
            collect("metaworld:reach-v3", 1, tmp_path / "x.hdf5", image_size=0, progress=False, settle_frames=-1)
        result = run_episode(loop, ExpertDriver(loop), seed=0, record=True, settle_frames=100)
        assert result.success and result.faults == 0 and result.control_steps == limit  # the limit ends it, no fault
    finally:
        env.close()


def test_bench_suite_prepares_missing_checkpoints_and_reports_each_policy(tmp_path):
    from odeplan.data import EpisodeReader
    from sims.bench.suite import bench_suite, suite_tasks

    assert suite_tasks("metaworld", None)[0] == "metaworld:reach-v3" and len(suite_tasks("metaworld", None)) == 6
    assert suite_tasks("metaworld", "push-v3, metaworld:door-open-v3") == [
        "metaworld:push-v3",
        "metaworld:door-open-v3",
    ]
    with pytest.raises(UnknownTaskError, match="unknown Meta-World task 'metaworld:nope-v3'"):
        suite_tasks("metaworld", "reach-v3,nope-v3")
    result = bench_suite("metaworld", "reach-v3,button-press-v3", tmp_path, episodes=1, mode="velocity",
                         prepare_size="ci", demos=3, progress=False, world_steps=10, head_steps=20,
                         multitask=True)  # fmt: skip
    row = result["tasks"]["metaworld:reach-v3"]
    assert set(row) >= {"planner", "bc", "expert", "planner_multitask", "bc_multitask"}
    assert row["expert"] == 1.0 and row["faults"] == 0
    assert (tmp_path / "reach-v3" / "ck" / "idm-velocity" / "model.safetensors").exists()
    assert result["mean"]["expert"] == 1.0 and "planner_multitask" in result["mean"]
    merged = EpisodeReader(tmp_path / "multitask" / "demos.hdf5")
    assert len(merged) == 6 and merged.env_args["tasks"] == ["metaworld:reach-v3", "metaworld:button-press-v3"]
    with pytest.raises(FileNotFoundError, match="pass --prepare"):
        bench_suite("metaworld", "push-v3", tmp_path, episodes=1, progress=False)


def test_the_robust_recipe_makes_what_its_manifest_says(tmp_path):
    """``--recipe robust`` at a tiny size: clean, DART and shove demonstrations and the extra
    DART ones merged (seeds 0 up, 10000 up, 11000 up), the world model with the 1 cm floor,
    L_v in dz/dτ and observation noise, both heads 4-member ensembles on noisy copies, the
    plan hidden on half the planner's samples; every command its manifest lists is one the command line takes."""
    import shlex

    from odeplan.cli.parser import build_parser
    from odeplan.data import EpisodeReader
    from sims.bench.suite import bench_suite

    result = bench_suite("metaworld", "reach-v3", tmp_path, episodes=1, mode="velocity", prepare_size="ci",
                         demos=2, progress=False, world_steps=10, head_steps=20, recipe="robust",
                         extra_dart=1)  # fmt: skip
    assert result["prepare"]["recipe"] == "robust" and result["prepare"]["extra_dart"] == 1
    assert result["tasks"]["metaworld:reach-v3"]["expert"] == 1.0
    folder = tmp_path / "reach-v3"
    seeds = [e.seed for e in EpisodeReader(folder / "demos.hdf5").episodes()]
    assert len(seeds) == 6 and seeds[:2] == [0, 1] and min(seeds[2:]) >= 10000  # 2 clean, 2 DART, 1 shoved
    assert 10000 <= max(seeds[2:5]) < 11000 <= seeds[5]  # and 1 more DART from 11000
    for part in ("dart.hdf5", "dart_extra.hdf5"):
        assert EpisodeReader(folder / part).env_args["target_noise"] == 0.01, part
    world = json.loads((folder / "ck" / "world" / "config.json").read_text())
    assert world["loss"]["velocity_units"] == "tau" and min(world["backbone"]["std"]) >= 0.01 - 1e-9
    for head, dropout in (("idm-velocity", 0.5), ("bc", 0.0)):
        config = json.loads((folder / "ck" / head / "config.json").read_text())
        assert config["idm"]["members"] == 4 and config["idm"]["mode"] == head.replace("idm-", ""), head
        assert config["train"]["plan_dropout"] == dropout and config["train"]["obs_noise_copies"] == 4, head
        assert dict(config["train"]["obs_noise"]) == {"joint_states": 0.005, "gripper_states": 0.0005,
                                                       "ee_pos": 0.003, "object_state": 0.003}  # fmt: skip
    manifest = json.loads((folder / "ck" / "manifest.json").read_text())
    assert manifest["recipe"] == "robust"
    commands = [c for c in manifest["commands"] if c.startswith("odeplan ")]
    assert [c.split()[1] for c in commands] == ["collect"] * 4 + ["train", "train-idm", "train-idm"]
    parser = build_parser()
    for command in commands:
        parser.parse_args(shlex.split(command)[1:])  # exits (SystemExit) on an option the CLI lacks
    with pytest.raises(SimConfigError, match="recipe must be one of"):
        bench_suite("metaworld", "reach-v3", tmp_path / "x", prepare_size="ci", recipe="dirty", progress=False)
    with pytest.raises(SimConfigError, match="only with the robust recipe"):
        bench_suite("metaworld", "reach-v3", tmp_path / "y", prepare_size="ci", extra_dart=5, progress=False)


def test_merging_files_of_other_layouts_is_refused(tmp_path):
    from odeplan.episode_writer import merge_files
    from sims.runs import collect

    collect("reach", 1, tmp_path / "panda.hdf5", image_size=0, progress=False)
    collect("metaworld:reach-v3", 1, tmp_path / "mw.hdf5", image_size=0, progress=False)
    with pytest.raises(EpisodeFileError, match="another action layout"):
        merge_files(tmp_path / "both.hdf5", [tmp_path / "panda.hdf5", tmp_path / "mw.hdf5"])
    assert not (tmp_path / "both.hdf5").exists()
