"""MuJoCo scenes as environments, scripted experts, recording and the closed loop.

Rooms: ``sims.core`` (drivers, the one closed loop, faults and divergence, recording, the
tracked control step, rendering and video; it imports no suite), one folder per suite
(``sims.panda``: the project's Panda tasks; ``sims.metaworld``; ``sims.gym``: Gymnasium's
Pusher), ``sims.bench`` (benchmarks) and ``sims.registry``, which finds a task's suite by
the prefix of its name. ``sims.runs`` holds ``run`` and ``collect`` for every suite.
"""

from __future__ import annotations

import os

# Off-screen rendering without a display; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from sims.core.goal import Goal
from sims.exceptions import (
    DivergedError,
    EpisodeFileError,
    InvalidActionError,
    MissingCheckpointError,
    MissingDependencyError,
    SimConfigError,
    SimError,
    UnknownTaskError,
)

__all__ = [
    "DivergedError",
    "EpisodeFileError",
    "Goal",
    "InvalidActionError",
    "MissingCheckpointError",
    "MissingDependencyError",
    "SimConfigError",
    "SimError",
    "UnknownTaskError",
]
