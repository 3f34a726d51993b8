"""Checkpoints: safetensors weights plus a JSON config carrying a format version.

A checkpoint is a directory::

    config.json              format, format_version, configs, backbone, step
    model.safetensors        the PT-Flow weights
    train_state.safetensors  optimiser moments and RNG state (only for resuming)

It is written to ``<dir>.tmp`` and then swapped in (the previous one kept as
``<dir>.old`` until the swap is done), so an interruption never leaves a
checkpoint half written.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from odeplan.exceptions import OdeplanError

FORMAT = "odeplan.ptflow"
BACKBONE_FORMAT = "odeplan.backbone"
FORMAT_VERSION = 1


class CheckpointError(OdeplanError):
    """A checkpoint that is missing, of another format, or of another format version."""


def source_commit() -> str | None:
    """The git commit of the odeplan source that runs (None outside a git checkout): what a
    checkpoint or a manifest records as the code that made it."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    if out.returncode != 0 or len(commit) != 40:
        return None
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                           text=True, timeout=10).stdout.strip()  # fmt: skip
    return commit + ("+changes" if dirty else "")


def save(
    directory: str | Path,
    config: dict[str, Any],
    weights: dict[str, torch.Tensor],
    train_state: dict[str, torch.Tensor] | None = None,
    kind: str = "odeplan.ptflow",
) -> Path:
    """Write a checkpoint atomically; ``config`` must be JSON-serialisable."""
    final = Path(directory)
    tmp = final.with_name(final.name + ".tmp")
    old = final.with_name(final.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in weights.items()}, str(tmp / "model.safetensors"))
    if train_state is not None:
        save_file(
            {k: v.detach().contiguous().cpu() for k, v in train_state.items()}, str(tmp / "train_state.safetensors")
        )
    payload = {"format": kind, "format_version": FORMAT_VERSION, "source_commit": source_commit(), **config}
    (tmp / "config.json").write_text(json.dumps(payload, indent=2) + "\n")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def load(
    directory: str | Path, train_state: bool = False, kind: str = "odeplan.ptflow"
) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """(config, weights, train_state) of a checkpoint; raises CheckpointError with both
    versions named when the format version differs from this odeplan's."""
    path = Path(directory)
    if not (path / "config.json").exists() and path.with_name(path.name + ".old").exists():
        path = path.with_name(path.name + ".old")  # interrupted mid-swap: the previous one is whole
    config_file = path / "config.json"
    if not config_file.exists():
        raise CheckpointError(f"no checkpoint at {directory} (expected {config_file})")
    config = json.loads(config_file.read_text())
    if config.get("format") != kind:
        raise CheckpointError(f"{directory} is not a {kind!r} checkpoint (its format is {config.get('format')!r})")
    version = config.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {directory} has format version {version}; this odeplan reads format version {FORMAT_VERSION}"
        )
    weights = load_file(str(path / "model.safetensors"))
    state: dict[str, torch.Tensor] = {}
    if train_state:
        file = path / "train_state.safetensors"
        if not file.exists():
            raise CheckpointError(f"{directory} holds no training state to resume from")
        state = load_file(str(file))
    return config, weights, state


def flatten_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """The optimiser's tensors under flat keys, and its param groups (JSON-serialisable)."""
    sd = optimizer.state_dict()
    tensors = {}
    for index, state in sd["state"].items():
        for key, value in state.items():
            tensors[f"optim.{index}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return tensors, sd["param_groups"]


def restore_optimizer(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list[dict[str, Any]]
) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, index, key = name.split(".", 2)
            state.setdefault(int(index), {})[key] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def truncate_log(path: Path, step: int) -> None:
    """Drop the rows of ``path`` past ``step`` (atomically), so a run resumed from a checkpoint
    older than its last log rows (a hard kill in between) does not log those steps twice."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2:
        return
    kept = [rows[0]] + [r for r in rows[1:] if r and r[0].isdigit() and int(r[0]) <= step]
    if len(kept) == len(rows):
        return
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        csv.writer(f).writerows(kept)
    os.replace(tmp, path)
