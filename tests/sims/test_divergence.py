"""Diverged physics ends the episode as a fault, within a hard cap, in every loop.

The unstable model is the one a user makes with run-time domain randomisation done wrong:
the Push block's mass and inertia tripled and its friction halved through ``model``
without ``mj_setConst``. MuJoCo then warns (bad QACC or QVEL, whichever blows up first),
resets ``data`` and sets ``data.time`` back to 0 about a second or two into an episode; a
loop that ends on ``data.time`` alone would never end.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers import ArmState, QPTracker, TrackingTarget
from sims import registry
from sims.core.drivers import ExpertDriver, make_driver, shipped_checkpoint
from sims.core.frame_env import FrameLoop
from sims.core.loop import run_episode, summarise
from sims.exceptions import DivergedError
from sims.panda.loop_env import PandaLoop


def destabilise(env: PandaLoop, factor: float = 3.0) -> None:
    """The Push block made ``factor`` times heavier, its friction halved, derived constants stale."""
    m = env.env.model
    block = m.body("push_block").id
    m.body_mass[block] *= factor
    m.body_inertia[block] *= factor
    m.geom_friction[m.geom_bodyid == block, 0] *= 0.5 if factor > 1 else 2.0


@pytest.fixture()
def unstable_push():
    env = PandaLoop("push")
    destabilise(env)
    yield env
    env.close()


def test_the_expert_episode_ends_as_a_diverged_fault_within_the_cap(unstable_push):
    env = unstable_push
    results = [run_episode(env, ExpertDriver(env), seed) for seed in (1000, 1001)]
    for r in results:
        assert r.diverged is not None and ("BADQACC" in r.diverged or "BADQVEL" in r.diverged)
        assert not r.success and r.faults >= 1 and r.fault_messages[0].startswith("diverged")
        assert r.control_steps <= env.max_control_steps
        assert 0.5 < r.duration < env.env.episode_seconds  # the last good time, not MuJoCo's reset 0
    summary = summarise(results)
    assert summary["diverged"] == 2 and summary["success_rate"] == 0.0


def test_a_learnt_policy_episode_ends_the_same_way(unstable_push):
    env = unstable_push
    driver, _ = make_driver("planner", env, shipped_checkpoint("push"), "velocity")
    result = run_episode(env, driver, 1000)
    assert result.diverged is not None and not result.success
    assert result.control_steps <= env.max_control_steps


def test_the_caller_can_ask_for_a_typed_error(unstable_push):
    with pytest.raises(DivergedError, match="seed 1000"):
        run_episode(unstable_push, ExpertDriver(unstable_push), 1000, on_divergence="raise")


def test_no_episode_runs_past_the_hard_cap():
    """A task whose clock never runs out (an episode length of 10⁹ s) still stops at the cap."""
    env = PandaLoop("push")
    env.env.episode_seconds = 1e9
    env.max_control_steps = 300

    class Idle(ExpertDriver):
        def step(self, obs, time):
            self.action = np.concatenate([obs["joint_states"], [0.08]])
            self.next += self.period

    result = run_episode(env, Idle(env), 1000)
    env.close()
    assert result.control_steps == 300 and not result.success and result.diverged is None
    assert any("cap of 300 control steps" in m for m in result.fault_messages)


class UnstableFrom(PandaLoop):
    """Push, stable for seeds below ``first`` and unstable from it on."""

    def __init__(self, first: int, **kw) -> None:
        super().__init__("push", **kw)
        self.first, self.unstable = first, False

    def reset(self, seed: int):
        if (seed >= self.first) != self.unstable:
            destabilise(self, 3.0 if not self.unstable else 1 / 3.0)
            self.unstable = not self.unstable
        return super().reset(seed)


def test_collection_skips_diverged_episodes_and_keeps_those_before(tmp_path, monkeypatch):
    from odeplan.data import EpisodeReader
    from sims.runs import collect

    monkeypatch.setattr(registry, "make_env", lambda task, image_size=0, **kw: UnstableFrom(2, image_size=image_size))
    path = tmp_path / "push.hdf5"
    summary = collect("push", 4, path, image_size=0, max_attempts=5, progress=False)
    assert summary["episodes"] == 2 and summary["diverged"] == 3 and summary["attempts"] == 5
    assert "seed 2" in summary["fault_messages"][0]
    reader = EpisodeReader(path)
    assert reader.seeds == [0, 1]
    for episode in reader.episodes():  # no row of a diverged episode, no reset state inside one
        assert episode.success and np.all(np.diff(episode.timestamps) > 0)


def test_a_frame_stepped_benchmark_loop_detects_divergence_too():
    """Pusher's object kicked to an absurd speed mid-episode: MuJoCo resets, the loop notices."""
    from sims.gym.pusher import PusherEnv

    loop = FrameLoop(PusherEnv())

    class Kick(ExpertDriver):
        def step(self, obs, time):
            super().step(obs, time)
            if time > 1.0:
                loop.data.qvel[-1] = 1e12

    result = run_episode(loop, Kick(loop), 5)
    loop.close()
    assert result.diverged is not None and not result.success and 1.0 <= result.duration < 1.2


def test_the_tracker_falls_back_to_finite_commands_on_a_diverged_state(panda):
    _model, data, arm = panda
    tracker = QPTracker(arm)
    state = arm.read_state(data)
    n = arm.n
    bad = ArmState(np.full(n, np.nan), state.qd, state.mass_matrix, np.full(n, np.inf), np.nan, np.nan)
    cmd = tracker.command(bad, TrackingTarget(state.q, gripper=0.04), validate=False)
    assert cmd.status.startswith("fallback") and "non-finite state" in cmd.status
    assert np.all(np.isfinite(cmd.torques)) and np.isfinite(cmd.gripper_force)
    # a NaN gripper target, unvalidated, gives no force rather than a NaN one
    cmd = tracker.command(state, TrackingTarget(state.q, gripper=float("nan")), validate=False)
    assert cmd.ok and cmd.gripper_force == 0.0 and np.all(np.isfinite(cmd.torques))
