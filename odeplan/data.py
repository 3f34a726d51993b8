"""Demonstration files in the LIBERO / robomimic HDF5 layout.

::

    data                      attrs: env_args (JSON), problem_info (JSON, with
                              language_instruction), total (frames), odeplan_format
    data/demo_<i>             attrs: num_samples, seed, success
    data/demo_<i>/obs/<key>   (T, ...) e.g. agentview_rgb (T, H, W, 3) uint8, joint_states (T, 7)
    data/demo_<i>/actions     (T, A)   here: joint targets (7) and gripper opening
    data/demo_<i>/rewards     (T,)
    data/demo_<i>/dones       (T,)
    data/demo_<i>/timestamps  (T,) [s] (derived from the frame rate when a file lacks them)
    data/demo_<i>/states      (T, nq + nv) MuJoCo qpos and qvel, optional
    data/demo_<i>/goal/<key>  the goal observation, optional

Writing (``odeplan.episode_writer.EpisodeWriter``) is crash-safe: every finished episode goes to its own part file
(temporary name, then rename) under ``<out>.parts/``; ``EpisodeWriter.close``
merges the existing file and the parts into ``<out>.tmp`` and renames it over
``<out>``. An interrupted run therefore keeps every finished episode, and a
rerun picks the parts up.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from odeplan.exceptions import EpisodeFileError

FORMAT_VERSION = 1
IMAGE_KEY = "agentview_rgb"  # the camera frames of the LIBERO layout
DEFAULT_FPS = 20.0


@dataclass
class Episode:
    """One demonstration; every array has the episode's T frames first."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timestamps: np.ndarray
    states: np.ndarray | None = None
    goal: dict[str, np.ndarray] = field(default_factory=dict)
    seed: int = -1
    success: bool = False

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def goal_or_end(self) -> dict[str, np.ndarray]:
        """The goal observation it was recorded with; a file without goals (robomimic, LIBERO):
        its last frame, where the demonstration succeeded."""
        return self.goal or {k: v[-1] for k, v in self.obs.items()}

    def check(self) -> None:
        """Raise EpisodeFileError unless every per-frame array has T rows."""
        t = len(self)
        named = {f"obs/{k}": v for k, v in self.obs.items()}
        named.update(rewards=self.rewards, dones=self.dones, timestamps=self.timestamps)
        if self.states is not None:
            named["states"] = self.states
        for name, value in named.items():
            if value.shape[:1] != (t,):
                raise EpisodeFileError(f"{name} has {value.shape[0] if value.ndim else 0} frames, actions have {t}")
        if t > 1 and np.any(np.diff(self.timestamps) <= 0):
            raise EpisodeFileError("timestamps must increase strictly")


def demo_index(name: str) -> int:
    m = re.fullmatch(r"demo_(\d+)", name)
    return int(m.group(1)) if m else -1


def _read_demo(name: str, group: h5py.Group, fps: float) -> Episode:
    for key in ("obs", "actions"):
        if key not in group:
            raise EpisodeFileError(f"data/{name} has no '{key}'; expected obs/<key> arrays and actions (T, A)")
    if not isinstance(group["obs"], h5py.Group):
        raise EpisodeFileError(f"data/{name}/obs must be a group of per-frame arrays")
    actions = np.asarray(group["actions"])
    if actions.ndim != 2:
        raise EpisodeFileError(f"data/{name}/actions must be (T, A), got shape {actions.shape}")
    t = actions.shape[0]
    obs = {k: np.asarray(v) for k, v in group["obs"].items()}
    ts = np.asarray(group["timestamps"], dtype=np.float64) if "timestamps" in group else np.arange(t) / fps
    ep = Episode(
        obs=obs,
        actions=actions,
        rewards=np.asarray(group["rewards"]) if "rewards" in group else np.zeros(t),
        dones=np.asarray(group["dones"]) if "dones" in group else np.zeros(t, dtype=np.uint8),
        timestamps=ts,
        states=np.asarray(group["states"]) if "states" in group else None,
        goal={k: np.asarray(v) for k, v in group["goal"].items()} if "goal" in group else {},
        seed=int(group.attrs.get("seed", -1)),
        success=bool(group.attrs.get("success", False)),
    )
    try:
        ep.check()
    except EpisodeFileError as err:
        raise EpisodeFileError(f"data/{name}: {err}") from None
    return ep


class EpisodeReader:
    """Reads a demonstration file; rejects a malformed one with the key at fault."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise EpisodeFileError(f"no episode file at {self.path}")
        try:
            with h5py.File(self.path, "r") as f:
                if "data" not in f:
                    raise EpisodeFileError(f"{self.path} has no 'data' group (LIBERO / robomimic layout)")
                data = f["data"]
                self.env_args = _json_attr(data, "env_args")
                self.problem_info = _json_attr(data, "problem_info")
                self.names = sorted((k for k in data if demo_index(k) >= 0), key=demo_index)
                self.seeds = [int(data[k].attrs.get("seed", -1)) for k in self.names]
        except OSError as err:
            raise EpisodeFileError(f"{self.path} is not a readable HDF5 file: {err}") from None
        self.fps = float(self.env_args.get("frame_rate", DEFAULT_FPS))

    @property
    def instruction(self) -> str:
        return str(self.problem_info.get("language_instruction", ""))

    def __len__(self) -> int:
        return len(self.names)

    def episodes(self) -> Iterator[Episode]:
        with h5py.File(self.path, "r") as f:
            for name in self.names:
                yield _read_demo(name, f["data"][name], self.fps)

    def episode(self, index: int) -> Episode:
        if not 0 <= index < len(self.names):
            raise IndexError(f"episode {index} out of range; the file has {len(self.names)}")
        with h5py.File(self.path, "r") as f:
            return _read_demo(self.names[index], f["data"][self.names[index]], self.fps)

    def windows(self, length: int, keys: list[str] | None = None, stride: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """Consecutive windows of ``length`` frames: obs keys (all when None), actions, timestamps."""
        if length < 1 or stride < 1:
            raise ValueError(f"length and stride must be ≥ 1, got {length}, {stride}")
        for ep in self.episodes():
            chosen = list(ep.obs) if keys is None else keys
            missing = [k for k in chosen if k not in ep.obs]
            if missing:
                raise EpisodeFileError(f"observation keys {missing} missing; the file has {sorted(ep.obs)}")
            for start in range(0, len(ep) - length + 1, stride):
                window = {k: ep.obs[k][start : start + length] for k in chosen}
                window["actions"] = ep.actions[start : start + length]
                window["timestamps"] = ep.timestamps[start : start + length]
                yield window


def _json_attr(group: h5py.Group, key: str) -> dict[str, Any]:
    raw = group.attrs.get(key)
    if raw is None:
        return {}
    try:
        value = json.loads(raw if isinstance(raw, str) else bytes(raw).decode())
    except (ValueError, TypeError) as err:
        raise EpisodeFileError(f"data attribute {key!r} is not valid JSON: {err}") from None
    return value if isinstance(value, dict) else {}


def episode_frames(path: str | os.PathLike[str], key: str = IMAGE_KEY) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The frames (T, H, W, 3) and timestamps (T,) of every episode of a demonstration file."""
    frames, stamps = [], []
    for ep in EpisodeReader(path).episodes():
        if key not in ep.obs:
            raise EpisodeFileError(f"{path} has no {key!r} observations; collect with --image-size 64")
        frames.append(ep.obs[key])
        stamps.append(ep.timestamps)
    return frames, stamps
