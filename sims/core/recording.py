"""Recording demonstrations: the rows of one episode as it is played, and a collection loop
that keeps every finished episode (the file format and its writer are ``odeplan.data``'s)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from itertools import count
from typing import Any

import numpy as np
from tqdm import tqdm

from odeplan.data import Episode
from odeplan.episode_writer import EpisodeWriter
from sims.core.goal import Goal


class EpisodeBuffer:
    """The rows of one episode as it is played: ``step`` before each frame's target is applied,
    ``outcome`` after the frame, ``finish`` with the terminal observation (recorded too,
    holding the last target, so the file shows the state the episode ended in)."""

    def __init__(self, obs: dict[str, np.ndarray]) -> None:
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in obs}
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.dones: list[bool] = []
        self.times: list[float] = []
        self.states: list[np.ndarray] = []

    def step(self, obs: dict[str, np.ndarray], time: float, state: np.ndarray, action: np.ndarray) -> None:
        for k, v in obs.items():
            self.rows[k].append(v)
        self.times.append(time)
        self.states.append(state)
        self.actions.append(np.array(action, dtype=np.float64))

    def outcome(self, reward: float, done: bool) -> None:
        self.rewards.append(float(reward))
        self.dones.append(bool(done))

    def finish(
        self, obs: dict[str, np.ndarray], time: float, state: np.ndarray, goal: Goal | None, seed: int, success: bool
    ) -> Episode:
        """The Episode; the goal's state and image become its goal observation."""
        self.step(obs, time, state, self.actions[-1])
        self.outcome(self.rewards[-1], True)
        return Episode(
            obs={k: np.stack(v) for k, v in self.rows.items()},
            actions=np.stack(self.actions),
            rewards=np.asarray(self.rewards, dtype=np.float64),
            dones=np.asarray(self.dones, dtype=np.uint8),
            timestamps=np.asarray(self.times, dtype=np.float64),
            states=np.stack(self.states),
            goal=goal.observation() if goal is not None else {},
            seed=seed,
            success=bool(success),
        )


def record_demos(
    play: Callable[[int], Any], writer: EpisodeWriter, episodes: int, seed: int, keep_failures: bool,
    max_attempts: int | None, progress: bool, desc: str, seeds: Sequence[int] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Play episodes from seed ``seed`` on (after those ``writer`` already holds) until it holds
    ``episodes``. ``play(seed)`` gives an ``EpisodeResult`` with its recording; failed ones are
    skipped unless ``keep_failures``, diverged ones always (the run goes on with the next seed).
    ``seeds`` (increasing): play these in order instead of ``seed, seed + 1, …``, those up to
    the last one the file holds skipped, so a resumed run goes on where it stopped.
    The writer is closed, so every finished episode is kept."""
    attempts = successes = diverged = 0
    last = max(writer.seeds, default=None)
    order: Iterator[int]
    if seeds is None:
        order = count(seed if last is None else max(seed, last + 1))
    else:
        order = iter([s for s in seeds if last is None or s > last])
    limit = max_attempts if max_attempts is not None else 3 * episodes + 10
    faults: list[str] = []
    bar = tqdm(total=episodes, initial=min(writer.count, episodes), desc=desc, disable=not progress)
    try:
        while writer.count < episodes and attempts < limit:
            next_seed = next(order, None)
            if next_seed is None:
                break  # the seed list is spent
            result = play(next_seed)
            attempts += 1
            successes += result.success
            if result.diverged is not None:
                diverged += 1
                faults.append(f"seed {next_seed}: {result.diverged}")
            elif result.episode is not None and (result.success or keep_failures):
                writer.add(result.episode)
                bar.update(1)
            bar.set_postfix(success=f"{successes}/{attempts}")
    finally:
        bar.close()
        total = writer.close()
    return {"episodes": total, "attempts": attempts, "successes": successes, "diverged": diverged,
            "fault_messages": faults[:20], "path": str(writer.path)}  # fmt: skip
