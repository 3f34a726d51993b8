"""Data with recoveries: DART on the Panda tasks, and DAgger-style labelling of a learnt policy's states."""

from __future__ import annotations

import numpy as np
import pytest

from odeplan.data import EpisodeReader
from sims.exceptions import SimConfigError
from sims.panda.experts import make_expert
from sims.panda.loop_env import PandaLoop
from sims.runs import after_displaced, after_goal_moved, after_handover, collect


def _assert_expert_labels(task: str, episode) -> None:
    """Every recorded target is what the scripted expert commands, fed the recorded observations."""
    env = PandaLoop(task)
    expert = make_expert(env.env)
    expert.reset({k: v[0] for k, v in episode.obs.items()})
    labels = np.stack([expert.act({k: v[i] for k, v in episode.obs.items()}) for i in range(len(episode) - 1)])
    np.testing.assert_allclose(episode.actions[:-1], labels, atol=1e-12)
    env.close()


def test_dagger_collection_records_the_expert_at_the_states_the_learnt_policy_reaches(tmp_path):
    path = tmp_path / "dagger.hdf5"
    summary = collect("push", 2, path, image_size=0, seed=10000, progress=False, driver="bc")
    reader = EpisodeReader(path)
    assert summary["episodes"] == 2 and reader.seeds == [10000, 10001]  # kept, failed or not
    assert reader.env_args["labelled"] == {"driver": "bc", "mode": "velocity", "checkpoint": "shipped"}
    episode = reader.episode(0)
    _assert_expert_labels("push", episode)
    # ... at states the behaviour-cloning head, not the expert, led the arm to.
    demo = tmp_path / "demo.hdf5"
    collect("push", 1, demo, image_size=0, seed=10000, progress=False, keep_failures=True)
    own = EpisodeReader(demo).episode(0)
    n = min(len(own), len(episode))
    assert np.abs(own.obs["joint_states"][:n] - episode.obs["joint_states"][:n]).max() > 0.01


def test_dart_on_a_panda_task_perturbs_what_is_executed_and_records_the_clean_expert(tmp_path):
    for name, noise in (("clean", 0.0), ("noisy", 0.02)):
        collect("push", 1, tmp_path / f"{name}.hdf5", image_size=0, seed=3, progress=False, target_noise=noise,
                keep_failures=True)  # fmt: skip
    clean, noisy = (EpisodeReader(tmp_path / f"{n}.hdf5") for n in ("clean", "noisy"))
    assert noisy.env_args["target_noise"] == 0.02 and clean.env_args["target_noise"] == 0.0
    a, b = clean.episode(0), noisy.episode(0)
    np.testing.assert_array_equal(a.actions[0], b.actions[0])  # the same first decision
    assert np.abs(a.obs["joint_states"][1:10] - b.obs["joint_states"][1:10]).max() > 0.003  # executed elsewhere
    # The recorded targets are the expert's own for the states reached, not the noisy executed ones.
    _assert_expert_labels("push", b)


def test_demonstrations_with_disturbances_show_the_expert_recovering(tmp_path):
    path = tmp_path / "recoveries.hdf5"
    summary = collect("push", 2, path, image_size=0, seed=20000, progress=False, disturbances="displace,shove")
    reader = EpisodeReader(path)
    assert summary["episodes"] == 2 and [d["name"] for d in reader.env_args["disturbances"]] == ["displace", "shove"]
    displaced = next(e for e in reader.episodes() if e.seed % 2 == 0)  # episode k meets disturbance k mod 2
    jumps = np.linalg.norm(np.diff(displaced.obs["object_state"][:, :2], axis=0), axis=1)
    k = int(np.argmax(jumps))
    assert jumps[k] == pytest.approx(0.05, abs=0.01) and displaced.timestamps[k + 1] == pytest.approx(2.0, abs=0.06)
    assert displaced.success  # the expert recovered and the recording holds how


def test_dagger_labels_survive_a_delaying_disturbance(tmp_path):
    """Late plans wrap the acting driver; the recording still holds the expert's labels."""
    path = tmp_path / "late.hdf5"
    collect("push", 1, path, image_size=0, seed=10600, progress=False, driver="bc", disturbances="late")
    _assert_expert_labels("push", EpisodeReader(path).episode(0))


def test_the_expert_taking_over_finishes_what_the_learnt_policy_started(tmp_path):
    """``takeover``: the learner drives until the handover, the expert finishes from the learner's
    states; labels are the expert's throughout and the episode is a demonstration again."""
    kw = {"image_size": 0, "seed": 20009, "progress": False, "driver": "bc", "disturbances": "displace",
          "latency_ms": 4.0}  # fmt: skip
    collect("pickplace", 1, tmp_path / "learner.hdf5", **kw)  # seed 20009: bc alone drops the displaced cube
    collect("pickplace", 1, tmp_path / "taken.hdf5", takeover=(2.5, 2.5), **kw)
    alone, taken = (EpisodeReader(tmp_path / f"{n}.hdf5") for n in ("learner", "taken"))
    assert taken.env_args["labelled"]["takeover_s"] == [2.5, 2.5]
    assert taken.env_args["labelled"]["latency_ms"] == 4.0
    a, b = alone.episode(0), taken.episode(0)
    assert not a.success and b.success
    # The same learner drove both until the handover (a fixed compute time: the same states bit
    # for bit), and then the expert finished.
    m = int(np.sum(b.timestamps < 2.5))
    np.testing.assert_array_equal(b.obs["joint_states"][:m], a.obs["joint_states"][:m])
    assert np.abs(b.obs["joint_states"][m + 10 :] - a.obs["joint_states"][m + 10 : len(b.timestamps)]).max() > 0.05
    _assert_expert_labels("pickplace", b)
    # The expert's part alone, from the handover on, re-timed to start at 0.
    assert after_handover(tmp_path / "taken.hdf5", tmp_path / "post.hdf5") == 1
    post = EpisodeReader(tmp_path / "post.hdf5")
    c = post.episode(0)
    assert post.env_args["after_handover"] and len(c) == len(b) - m and c.timestamps[0] == 0.0
    np.testing.assert_array_equal(c.obs["joint_states"], b.obs["joint_states"][m:])
    np.testing.assert_array_equal(c.actions, b.actions[m:])
    np.testing.assert_allclose(c.timestamps, b.timestamps[m:] - b.timestamps[m])
    with pytest.raises(SimConfigError, match="not recorded with collect --takeover"):
        after_handover(tmp_path / "learner.hdf5", tmp_path / "nothing.hdf5")
    with pytest.raises(SimConfigError, match="exists"):  # never appended to
        after_handover(tmp_path / "taken.hdf5", tmp_path / "post.hdf5")


def test_goal_moved_demonstrations_keep_only_the_frames_that_head_for_the_recorded_goal(tmp_path):
    """Before the move the expert heads for the old goal while the file records the new one, and
    the goal position in the observed state jumps at the move: ``after_goal_moved`` keeps the
    frames after it, re-timed to start at 0."""
    collect("push", 2, tmp_path / "moved.hdf5", image_size=0, seed=20011, progress=False, disturbances="goal")
    collect("push", 1, tmp_path / "plain.hdf5", image_size=0, seed=20011, progress=False)
    assert after_goal_moved(tmp_path / "moved.hdf5", tmp_path / "after.hdf5") == 2
    moved, after = (EpisodeReader(tmp_path / f"{n}.hdf5").episodes() for n in ("moved", "after"))
    for ep, cut in zip(moved, after, strict=True):
        target = ep.obs["object_state"][:, 4:6]  # the goal region's centre as the state shows it
        first = int(np.sum(ep.timestamps <= 1.5 + 1e-6))
        assert np.abs(target[: first - 1] - ep.goal["object_state"][4:6]).max() > 0.03  # the old goal before
        assert len(cut) == len(ep) - first and cut.timestamps[0] == 0.0
        np.testing.assert_array_equal(cut.obs["object_state"][:, 4:6], np.broadcast_to(ep.goal["object_state"][4:6],
                                                                                       (len(cut), 2)))  # fmt: skip
        np.testing.assert_array_equal(cut.actions, ep.actions[first:])
        np.testing.assert_allclose(cut.timestamps, ep.timestamps[first:] - ep.timestamps[first])
    with pytest.raises(SimConfigError, match="not recorded with collect --disturbances goal"):
        after_goal_moved(tmp_path / "plain.hdf5", tmp_path / "nothing.hdf5")
    with pytest.raises(SimConfigError, match="exists"):
        after_goal_moved(tmp_path / "moved.hdf5", tmp_path / "after.hdf5")


def test_displaced_demonstrations_keep_the_recovery_from_the_frame_that_shows_the_move(tmp_path):
    """Frames before the move carry labels up to the head's horizon ahead, some of them the
    expert's answer to a jump nothing before it shows: ``after_displaced`` keeps the episode from
    the first frame in which the object is seen moved, re-timed to start at 0."""
    collect("push", 2, tmp_path / "moved.hdf5", image_size=0, seed=20011, progress=False, disturbances="displace")
    assert after_displaced(tmp_path / "moved.hdf5", tmp_path / "after.hdf5") == 2
    moved, after = (EpisodeReader(tmp_path / f"{n}.hdf5").episodes() for n in ("moved", "after"))
    for ep, cut in zip(moved, after, strict=True):
        step = np.linalg.norm(np.diff(ep.obs["object_state"][:, :2], axis=0), axis=1)  # the block's xy per frame
        jump = int(np.argmax(step)) + 1
        assert step[jump - 1] > 0.03 and ep.timestamps[jump] == pytest.approx(2.0)  # the 5 cm move, seen at 2.0 s
        assert len(cut) == len(ep) - jump and cut.timestamps[0] == 0.0
        np.testing.assert_array_equal(cut.obs["object_state"], ep.obs["object_state"][jump:])
        np.testing.assert_array_equal(cut.actions, ep.actions[jump:])
    with pytest.raises(SimConfigError, match="cut at the move already"):
        after_displaced(tmp_path / "after.hdf5", tmp_path / "twice.hdf5")
    collect("push", 1, tmp_path / "plain.hdf5", image_size=0, seed=20011, progress=False)
    with pytest.raises(SimConfigError, match="not recorded with collect --disturbances displace"):
        after_displaced(tmp_path / "plain.hdf5", tmp_path / "nothing.hdf5")


def test_takeover_needs_a_learnt_driver_and_a_window(tmp_path):
    with pytest.raises(SimConfigError, match="learnt driver"):
        collect("push", 1, tmp_path / "x.hdf5", image_size=0, takeover=(1.0, 2.0))
    with pytest.raises(SimConfigError, match="0 <= a <= b"):
        collect("push", 1, tmp_path / "x.hdf5", image_size=0, driver="bc", takeover=(2.0, 1.0))
    with pytest.raises(SimConfigError, match="learnt driver's plans"):
        collect("push", 1, tmp_path / "x.hdf5", image_size=0, latency_ms=4.0)  # the expert does not plan
    with pytest.raises(SimConfigError, match=r"got -1\.0"):
        collect("push", 1, tmp_path / "x.hdf5", image_size=0, driver="bc", latency_ms=-1.0)
    assert not (tmp_path / "x.hdf5").exists()
