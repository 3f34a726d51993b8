"""Writing demonstration files (the layout and the reader are in ``odeplan.data``; this module
and that one are the only owners of the format).

Writing is crash-safe: every finished episode goes to its own part file
(temporary name, then rename) under ``<out>.parts/``; ``EpisodeWriter.close``
merges the existing file and the parts into ``<out>.tmp`` and renames it over
``<out>``. An interrupted run therefore keeps every finished episode, and a
rerun picks the parts up.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from odeplan.data import DEFAULT_FPS, FORMAT_VERSION, Episode, EpisodeReader, demo_index
from odeplan.exceptions import EpisodeFileError

__all__ = ["EpisodeWriter", "merge_files"]

# Recording settings that episodes of one file must share (mixing them would mix datasets).
SETTINGS = (
    "env_kwargs", "frame_rate", "physics_rate", "target_noise", "target_noise_after", "action_layout", "labelled",
    "disturbances",
)  # fmt: skip
# What a cut of a collection reads (its disturbances' times, its takeover window), and how each
# collection was made (its DART noise, its task's arguments): a merged file keeps one only where
# every input recorded the same, and otherwise each input's under ``per_input``.
PER_COLLECTION = ("disturbances", "labelled", "target_noise", "target_noise_after", "env_kwargs", "settle_frames")
# The clock of the episodes: a file has one frame rate (``EpisodeReader.fps``), so inputs must agree;
# each with what a file that recorded none is read at.
SAME_CLOCK = {"frame_rate": DEFAULT_FPS, "physics_rate": None}


def _setting(env_args: dict[str, Any], key: str) -> Any:
    """A recording setting of ``env_args``; files from before target noise was recorded had none."""
    return env_args.get(key, 0.0 if key == "target_noise" else None)


def _write_demo(group: h5py.Group, ep: Episode) -> None:
    ep.check()
    obs = group.create_group("obs")
    for key, value in ep.obs.items():
        _dataset(obs, key, value)
    _dataset(group, "actions", ep.actions)
    _dataset(group, "rewards", ep.rewards)
    _dataset(group, "dones", ep.dones)
    _dataset(group, "timestamps", ep.timestamps)
    if ep.states is not None:
        _dataset(group, "states", ep.states)
    if ep.goal:
        goal = group.create_group("goal")
        for key, value in ep.goal.items():
            goal.create_dataset(key, data=value)
    group.attrs["num_samples"] = len(ep)
    group.attrs["seed"] = ep.seed
    group.attrs["success"] = bool(ep.success)


def _dataset(group: h5py.Group, key: str, value: np.ndarray) -> None:
    value = np.asarray(value)
    # An empty array (gripper_states (T, 0) of an arm without fingers) is stored whole: HDF5 refuses empty chunks.
    if value.ndim >= 1 and value.size > 0:
        chunks = (min(64, value.shape[0]), *value.shape[1:])
        group.create_dataset(key, data=value, chunks=chunks, compression="gzip", compression_opts=4, shuffle=True)
    else:
        group.create_dataset(key, data=value)


class EpisodeWriter:
    """Collects episodes into ``path`` crash-safely (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str], env_args: dict[str, Any], problem_info: dict[str, Any]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.parts = self.path.with_name(self.path.name + ".parts")
        self.env_args, self.problem_info = env_args, problem_info
        self.parts.mkdir(exist_ok=True)
        self._existing = 0
        self._seeds: list[int] = []
        if self.path.exists():
            reader = EpisodeReader(self.path)
            if reader.env_args and reader.env_args.get("env_name") != env_args.get("env_name"):
                raise EpisodeFileError(
                    f"{self.path} holds {reader.env_args.get('env_name')!r} episodes, not {env_args.get('env_name')!r}"
                )
            changed = {k: (_setting(reader.env_args, k), _setting(env_args, k)) for k in SETTINGS
                       if reader.env_args and _setting(reader.env_args, k) != _setting(env_args, k)}  # fmt: skip
            if changed:
                said = ", ".join(f"{k} {old!r} in the file, {new!r} asked" for k, (old, new) in changed.items())
                raise EpisodeFileError(
                    f"{self.path} was recorded with other settings ({said}); collect into a new file, "
                    "or repeat the file's settings to add to it"
                )
            if reader.env_args.get("per_input"):
                raise EpisodeFileError(
                    f"{self.path} merges collections recorded with different "
                    f"{', '.join(reader.env_args['per_input'])}: collect into a new file and merge it in"
                )
            self._existing, self._seeds = len(reader), list(reader.seeds)
        for part in self._part_files():
            with h5py.File(part, "r") as f:
                self._seeds.append(int(f["demo"].attrs.get("seed", -1)))

    def _part_files(self) -> list[Path]:
        return sorted(self.parts.glob("part_*.hdf5"), key=lambda p: int(p.stem.split("_")[1]))

    @property
    def count(self) -> int:
        """Episodes already in the file or its finished parts."""
        return self._existing + len(self._part_files())

    @property
    def seeds(self) -> list[int]:
        return list(self._seeds)

    def add(self, episode: Episode) -> None:
        """Write one finished episode as its own part (atomic)."""
        index = self.count
        tmp = self.parts / f".part_{index}.tmp"
        with h5py.File(tmp, "w") as f:
            _write_demo(f.create_group("demo"), episode)
        os.replace(tmp, self.parts / f"part_{index}.hdf5")
        self._seeds.append(episode.seed)

    def close(self) -> int:
        """Merge the file and its parts into ``path`` (atomic); returns the episode count."""
        parts = self._part_files()
        if not parts and self.path.exists():
            shutil.rmtree(self.parts, ignore_errors=True)
            return self._existing
        tmp = self.path.with_name(self.path.name + ".tmp")
        total = 0
        with h5py.File(tmp, "w") as out:
            data = out.create_group("data")
            n = 0
            if self.path.exists():
                with h5py.File(self.path, "r") as old:
                    for name in sorted((k for k in old["data"] if demo_index(k) >= 0), key=demo_index):
                        old.copy(old["data"][name], data, name=f"demo_{n}")
                        total += int(data[f"demo_{n}"]["actions"].shape[0])
                        n += 1
            for part in parts:
                with h5py.File(part, "r") as f:
                    f.copy(f["demo"], data, name=f"demo_{n}")
                    total += int(data[f"demo_{n}"]["actions"].shape[0])
                    n += 1
            data.attrs["env_args"] = json.dumps(self.env_args)
            data.attrs["problem_info"] = json.dumps(self.problem_info)
            data.attrs["total"] = total
            data.attrs["odeplan_format"] = FORMAT_VERSION
        os.replace(tmp, self.path)
        shutil.rmtree(self.parts, ignore_errors=True)
        self._existing = n
        return n


def _per_collection(env_args: dict[str, Any], key: str) -> Any:
    """What a file recorded for ``key``; for a merged file whose inputs differed in it, their
    values (``{"per_input": [...]}``), so that a merge of merged files keeps every collection's."""
    inner = (env_args.get("per_input") or {}).get(key)
    return _setting(env_args, key) if inner is None else {"per_input": inner}


def merge_files(out: str | os.PathLike[str], inputs: list[str | os.PathLike[str]]) -> int:
    """Write the episodes of several demonstration files into one (atomic), for a model of
    several tasks or one task's data from several collections: every episode keeps its own
    goal and is tagged with the task it came from (attribute ``task``). The files must share
    observation keys and the action layout. The merged file's ``env_name`` names each task
    once (files of one task keep its name, so a later collection can append to them), and a
    flag any input sets true (a cut such as ``after_goal_moved``) is true of the merged file:
    some of its episodes have it. Recordings that differ between inputs (``PER_COLLECTION``)
    are kept per input, not as if the first one's held for all; inputs at other frame or
    physics rates (``SAME_CLOCK``) are refused, since the file has one clock."""
    if not inputs:
        raise EpisodeFileError("nothing to merge: no input files")
    readers = [EpisodeReader(p) for p in inputs]
    first = readers[0]
    layout = first.env_args.get("action_layout")
    with h5py.File(first.path, "r") as f:
        keys = {k: f["data"][first.names[0]]["obs"][k].shape[1:] for k in f["data"][first.names[0]]["obs"]}
    tasks = []
    for r in readers:
        if r.env_args.get("action_layout") != layout:
            raise EpisodeFileError(f"{r.path} records another action layout than {first.path}")
        for key, default in SAME_CLOCK.items():
            theirs, ours = r.env_args.get(key, default), first.env_args.get(key, default)
            if theirs != ours:
                raise EpisodeFileError(f"{r.path} records {key} {theirs!r}, {first.path} {ours!r}: "
                                       "episodes of one file share one clock")  # fmt: skip
        with h5py.File(r.path, "r") as f:
            obs = f["data"][r.names[0]]["obs"]
            theirs = {k: obs[k].shape[1:] for k in obs}
        if theirs != keys:
            raise EpisodeFileError(f"{r.path} has observations {theirs}, {first.path} has {keys}")
        tasks.append(str(r.env_args.get("env_name", r.path.stem)))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    n = total = 0
    with h5py.File(tmp, "w") as dst:
        data = dst.create_group("data")
        for r, task in zip(readers, tasks, strict=True):
            with h5py.File(r.path, "r") as src:
                for name in r.names:
                    src.copy(src["data"][name], data, name=f"demo_{n}")
                    data[f"demo_{n}"].attrs["task"] = task
                    total += int(data[f"demo_{n}"]["actions"].shape[0])
                    n += 1
        flags = {k: True for r in readers for k, v in r.env_args.items() if v is True}
        recorded = {k: [_per_collection(r.env_args, k) for r in readers] for k in PER_COLLECTION}
        per_input = {k: v for k, v in recorded.items() if len({json.dumps(x, sort_keys=True) for x in v}) > 1}
        kept = first.env_args.get("per_input") or {}  # all inputs mixed alike: still mixed
        per_input.update({k: v for k, v in kept.items() if k not in per_input})
        env_args = {k: v for k, v in {**first.env_args, **flags}.items() if k not in per_input and k != "per_input"}
        env_args.update({"env_name": "+".join(dict.fromkeys(tasks)), "tasks": tasks})
        if per_input:
            env_args["per_input"] = per_input
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["problem_info"] = json.dumps({"tasks": tasks, "language_instruction": "; ".join(
            str(r.problem_info.get("language_instruction", "")) for r in readers)})  # fmt: skip
        data.attrs["total"] = total
        data.attrs["odeplan_format"] = FORMAT_VERSION
    os.replace(tmp, out)
    return n
