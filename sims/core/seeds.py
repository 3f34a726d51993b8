"""Choosing episodes by where they start: the seeds whose first observation meets a set of
conditions, so that demonstrations can be added where a learnt policy fails (a door handle in
one corner of its reset range, say) without touching the choice or report seeds."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.exceptions import SimConfigError

_CONDITION = re.compile(r"^\s*([A-Za-z_]\w*)\[(-?\d+)\]\s*(<=|>=|<|>)\s*([-+]?[0-9.]+(?:[eE][-+]?\d+)?)\s*$")
_OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal}


@dataclass(frozen=True)
class StartCondition:
    """``obs[key][index] op value`` on an episode's first observation (SI units, as observed)."""

    key: str
    index: int
    op: str
    value: float

    def holds(self, obs: dict[str, np.ndarray]) -> bool:
        if self.key not in obs:
            raise SimConfigError(f"no observation {self.key!r} to select seeds by; there are {sorted(obs)}")
        row = np.asarray(obs[self.key]).reshape(-1)
        if not -len(row) <= self.index < len(row):
            raise SimConfigError(f"{self.key} has {len(row)} entries; index {self.index} is out of range")
        return bool(_OPS[self.op](row[self.index], self.value))

    def __str__(self) -> str:
        return f"{self.key}[{self.index}]{self.op}{self.value:g}"


def parse_conditions(text: str) -> list[StartCondition]:
    """``"object_state[1]<0.225,object_state[2]>0.70"`` → the conditions, all of which must hold."""
    conditions = []
    for part in text.split(","):
        m = _CONDITION.match(part)
        if m is None:
            raise SimConfigError(f"a start condition reads KEY[INDEX]<VALUE (or <=, >, >=), got {part.strip()!r}")
        key, index, op, value = m.groups()
        conditions.append(StartCondition(key, int(index), op, float(value)))
    return conditions


def select_seeds(
    env: Any, conditions: Sequence[StartCondition], first: int, count: int, scan: int, progress: bool = True
) -> tuple[list[int], int]:
    """Up to ``count`` seeds from ``first`` on, among the next ``scan``, whose first
    observation (``env.start(seed)``: no goal search, no step) meets every condition; and the
    last seed looked at."""
    if count < 1 or scan < 1:
        raise SimConfigError(f"count and scan must be >= 1 seeds, got {count} and {scan}")
    chosen: list[int] = []
    seed = first - 1
    bar = tqdm(total=count, desc="select seeds", disable=not progress)
    for seed in range(first, first + scan):
        obs = env.start(seed)
        if all(c.holds(obs) for c in conditions):
            chosen.append(seed)
            bar.update(1)
            if len(chosen) == count:
                break
    bar.close()
    return chosen, seed


def write_seeds(path: str | Path, seeds: Sequence[int], note: str) -> None:
    """One seed per line after a ``#`` line saying how they were chosen; a new file only."""
    path = Path(path)
    if path.exists():
        raise SimConfigError(f"{path} exists: choose another name, so no seed list is overwritten")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"# {note}\n" + "".join(f"{s}\n" for s in seeds))


def read_seeds(path: str | Path) -> list[int]:
    """The seeds of a ``write_seeds`` file (lines after ``#`` ignored)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise SimConfigError(f"cannot read the seed list {path}: {e}") from e
    seeds = []
    for n, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if line:
            try:
                seeds.append(int(line))
            except ValueError:
                raise SimConfigError(f"{path}:{n}: a seed is an integer, got {line!r}") from None
    return seeds
