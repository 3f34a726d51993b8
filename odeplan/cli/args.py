"""Argument types of the command line and the two ways it prints results (a table, JSON)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

TASK_CHOICES = ("reach", "push", "pickplace", "drawer")
LATENCY_HELP = (
    "charge this many ms of compute to simulated time at every plan instead of the measured time, so "
    "the run gives the same results on any machine and load (default: measured)"
)
MODE_HELP = "the planner's head (default: the checkpoint's own, its manifest's mode; else velocity)"
TASK_HELP = "push, pickplace, reach, drawer, metaworld:<task>-v3, metaworld-torque:<task>-v3 or gym:Pusher-v5"
OBS_HELP = ("what the policy reads, choosing the shipped checkpoint: state (object poses from the simulator) or "
            "pixels (camera frames and proprioception)")  # fmt: skip


def task_name(text: str) -> str:
    """A task of any suite: the project's (``push``), Meta-World's (``metaworld:<name>-v3``,
    ``metaworld-torque:<name>-v3``) or Gymnasium's (``gym:Pusher-v5``)."""
    from sims.exceptions import SimError
    from sims.registry import check_task

    try:
        return check_task(text)
    except SimError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def key_list(text: str) -> tuple[str, ...]:
    """Comma-separated observation keys, e.g. ``robot0_joint_pos,robot0_eef_pos,object``."""
    keys = tuple(k.strip() for k in text.split(",") if k.strip())
    if not keys:
        raise argparse.ArgumentTypeError(f"expected comma-separated observation keys, got {text!r}")
    return keys


BACKENDS = ("torch", "onnxruntime")
DEVICES = ("cpu", "cuda", "auto")  # as odeplan.device, which the command line does not import (no torch)
DEVICE_HELP = "where the networks run: cpu, cuda (a GPU), or auto (a GPU when torch sees one)"
GATHER = ("auto", "all", "ready")
GATHER_HELP = (
    "plan once every environment waits (all: one call per replan) or for those that wait (ready: planning "
    "overlaps physics, faster on CPU cores); auto (default): ready on the CPU, all on a GPU"
)


def _integers(text: str, least: int, what: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
    if not values or min(values) < least:
        raise argparse.ArgumentTypeError(f"expected comma-separated {what} >= {least}, got {text!r}")
    return values


def count_list(text: str) -> tuple[int, ...]:
    """Comma-separated positive integers, e.g. ``1,8,32`` (environment counts)."""
    return _integers(text, 1, "counts")


def int_list(text: str) -> tuple[int, ...]:
    """Comma-separated non-negative integers, e.g. ``0,45`` (frame indices)."""
    return _integers(text, 0, "frame indices")


def str_pair(text: str) -> tuple[str, str]:
    """Two comma-separated paths, e.g. ``a.json,b.json``."""
    items = [i.strip() for i in text.split(",")]
    if len(items) != 2 or not all(items):
        raise argparse.ArgumentTypeError(f"expected two comma-separated paths A,B, got {text!r}")
    return items[0], items[1]


def key_values(text: str) -> tuple[tuple[str, float], ...]:
    """Comma-separated ``key=number`` pairs, e.g. ``joint_states=0.001,object_state=0.003``."""
    pairs = []
    for item in (i.strip() for i in text.split(",") if i.strip()):
        key, _, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected key=number pairs, got {item!r} in {text!r}") from None
        if not key or not math.isfinite(number) or number < 0:
            raise argparse.ArgumentTypeError(f"expected key=number with a finite number >= 0, got {item!r}")
        pairs.append((key.strip(), number))
    if not pairs:
        raise argparse.ArgumentTypeError(f"expected key=number pairs, got {text!r}")
    return tuple(pairs)


def index_pairs(text: str) -> tuple[tuple[int, int], ...]:
    """Comma-separated ``index:k`` pairs of integers, e.g. ``3:4`` (dimension 3 repeats every 2π/4)."""
    pairs = []
    for item in (i.strip() for i in text.split(",") if i.strip()):
        a, _, b = item.partition(":")
        try:
            index, k = int(a), int(b)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected index:k pairs of integers, got {item!r} in {text!r}") from None
        if index < 0 or k < 1:
            raise argparse.ArgumentTypeError(f"expected index ≥ 0 and k ≥ 1, got {item!r}")
        pairs.append((index, k))
    return tuple(pairs)


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {value}")
    return value


def positive_int(text: str) -> int:
    return _int_at_least(text, 1, "positive")


def nonnegative_int(text: str) -> int:
    return _int_at_least(text, 0, "non-negative")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {value}")
    return value


def nonnegative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {value}")
    return value


def window_arg(text: str) -> tuple[float, float]:
    """'A:B' → (A, B), a window of seconds with 0 <= A <= B."""
    parts = text.split(":")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected a window A:B in seconds, got {text!r}")
    a, b = (nonnegative_float(x) for x in parts)
    if a > b:
        raise argparse.ArgumentTypeError(f"the window {text!r} ends before it starts")
    return a, b


def image_size_arg(text: str) -> int:
    value = int(text)
    if value != 0 and not 16 <= value <= 1024:
        raise argparse.ArgumentTypeError(f"image size must be 0 (no images) or in [16, 1024], got {value}")
    return value


def rate_arg(text: str) -> float:
    value = float(text)
    if not 1.0 <= value <= 500.0:
        raise argparse.ArgumentTypeError(f"frame rate must be in [1, 500] Hz, got {value}")
    return value


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    """Write ``payload`` as JSON (atomically: temporary file, then rename)."""
    if not path:
        return
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")


def table(rows: list[list[Any]], header: list[str]) -> str:
    """A markdown table."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
