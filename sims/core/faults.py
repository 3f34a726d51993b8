"""What goes wrong in an episode, counted: faults of drivers and trackers, and diverged physics.

``FaultLog`` counts faults and keeps the text of the first few (a fault may repeat every
control step). ``DivergenceGuard`` watches one ``MjData`` through an episode: MuJoCo's own
instability warnings (it then resets the state and sets ``data.time`` back to 0), simulated
time going backwards, and non-finite positions or velocities.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

MAX_FAULT_MESSAGES = 20

# MuJoCo's warnings of a state it could not integrate: the first three reset the state.
WATCHED_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL,
)


_WATCHED = np.array([int(w) for w in WATCHED_WARNINGS])


class FaultLog:
    """Counted faults of one episode; the text of the first ``MAX_FAULT_MESSAGES``."""

    def __init__(self) -> None:
        self.count = 0
        self.messages: list[str] = []

    def add(self, message: str) -> None:
        self.count += 1
        if len(self.messages) < MAX_FAULT_MESSAGES:
            self.messages.append(message)

    def error(self, where: str, t: float, err: BaseException) -> None:
        """A caught exception as a fault: where, when [s] and what."""
        self.add(f"{where} at {t:.3f} s: {type(err).__name__}: {err}")


class DivergenceGuard:
    """Detects diverged physics in one ``MjData``; ``start`` at the beginning of each episode,
    ``check`` after each step (None while all is well, else what happened). A few µs a step."""

    def __init__(self) -> None:
        self.last_time = 0.0
        self.counts = np.zeros(len(WATCHED_WARNINGS), dtype=np.int64)

    def start(self, data: mujoco.MjData) -> None:
        self.last_time = float(data.time)
        self.counts = np.asarray(data.warning.number)[_WATCHED].astype(np.int64)

    def check(self, data: mujoco.MjData) -> str | None:
        numbers = np.asarray(data.warning.number)[_WATCHED]
        if (numbers > self.counts).any():
            k = int(np.argmax(numbers > self.counts))
            self.counts = numbers.astype(np.int64)
            w = WATCHED_WARNINGS[k]
            name = mujoco.mjtWarning(w).name.removeprefix("mjWARN_")
            return (
                f"MuJoCo warned {name} (index {int(data.warning[w].lastinfo)}) after {self.last_time:.3f} s "
                "of simulated time and reset the state"
            )
        now = float(data.time)
        if now < self.last_time:
            return f"simulated time went back from {self.last_time:.3f} s to {now:.3f} s (the state was reset)"
        if not (_finite(data.qpos) and _finite(data.qvel)):
            return f"non-finite positions or velocities at {now:.3f} s"
        self.last_time = now
        return None


def _finite(value: np.ndarray) -> bool:
    """Every entry of the 1-D ``value`` finite (one dot product: NaN and inf propagate)."""
    return math.isfinite(float(value @ value))
