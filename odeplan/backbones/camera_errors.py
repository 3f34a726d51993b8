"""A camera estimator's errors on recorded frames, split by what the hand is doing.

Shared by ``odeplan train-camera`` (its held-out report) and ``odeplan bench camera``. The
situations, from the recorded state (the moved object's position is the first three entries
of ``object_state``, as in every Panda task):

- ``hand_near_object``: the object on the table (within ``LIFTED_M`` of its height in the
  episode's first frame), the hand within ``NEAR_XY_M`` of it horizontally and under
  ``NEAR_Z_M`` above it;
- ``object_lifted``: the object more than ``LIFTED_M`` above that height;
- ``object_clear``: the episodes' other frames;
- ``goal_image``: each episode's goal image.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from odeplan.backbones.state import StateBackbone

SITUATIONS = ("all", "hand_near_object", "object_lifted", "object_clear", "goal_image")
LIFTED_M = 0.01  # above its first frame's height: off the table
NEAR_XY_M = 0.05  # the hand this close to the object, horizontally ...
NEAR_Z_M = 0.08  # ... and at most this far above it


def wrapped_error(guess: np.ndarray, truth: np.ndarray, periodic: Sequence[tuple[int, int]]) -> np.ndarray:
    """``guess − truth`` (N, D), each periodic column i (repeating every 2π/k) wrapped into
    [−π/k, π/k)."""
    err = guess - truth
    for i, k in periodic:
        period = 2 * np.pi / k
        err[:, i] = (err[:, i] + period / 2) % period - period / 2
    return err


def situation_masks(state: StateBackbone, tokens: np.ndarray, first: np.ndarray, goal: np.ndarray
                    ) -> dict[str, np.ndarray]:  # fmt: skip
    """Row masks of ``SITUATIONS`` for the normalised state tokens ``tokens`` (rows of episodes
    starting at rows ``first``; ``goal`` marks the goal images). Without an end effector and an
    object position in the state, only ``all`` and ``goal_image``."""
    groups = state.groups()
    masks = {"all": np.ones(len(tokens), bool), "goal_image": goal.astype(bool)}
    obj, ee = groups.get("object_state"), groups.get("ee_pos")
    if obj is None or ee is None or obj.stop - obj.start < 3:
        return masks
    phys = tokens * state.std + state.mean
    pos, hand = phys[:, obj.start : obj.start + 3], phys[:, ee.start : ee.start + 3]
    lifted = pos[:, 2] > pos[first, 2] + LIFTED_M
    near = (np.linalg.norm(hand[:, :2] - pos[:, :2], axis=1) < NEAR_XY_M) & (hand[:, 2] - pos[:, 2] < NEAR_Z_M)
    other = ~masks["goal_image"]
    masks["hand_near_object"] = other & ~lifted & near
    masks["object_lifted"] = other & lifted
    masks["object_clear"] = other & ~lifted & ~near
    return {name: masks[name] for name in SITUATIONS}


def error_summary(err: np.ndarray) -> dict[str, Any]:
    """Frames, RMS and bias (mean) per column of errors ``err`` (N, D); None where N = 0."""
    if len(err) == 0:
        return {"frames": 0, "rms": None, "bias": None}
    return {"frames": len(err), "rms": [float(v) for v in np.sqrt(np.mean(err**2, axis=0))],
            "bias": [float(v) for v in np.mean(err, axis=0)]}  # fmt: skip


def situation_errors(
    state: StateBackbone, dims: Sequence[int], periodic: Sequence[tuple[int, int]], cam: np.ndarray,
    tokens: np.ndarray, first: np.ndarray, goal: np.ndarray, rows: np.ndarray | None = None,
) -> dict[str, dict[str, Any]]:  # fmt: skip
    """Per situation, the error summary of object dimensions ``dims`` of the camera's tokens
    ``cam`` against the true ``tokens`` in physical units, with the RMS of holding the episode's
    first frame (``copy_first_frame_rms``), over rows ``rows`` (default all)."""
    d = list(dims)
    phys = lambda t: t[:, d] * state.std[d] + state.mean[d]  # noqa: E731
    truth = phys(tokens)
    err, copy = wrapped_error(phys(cam), truth, periodic), wrapped_error(truth[first], truth, periodic)
    keep = np.zeros(len(tokens), bool)
    keep[np.arange(len(tokens)) if rows is None else rows] = True
    return {name: {**error_summary(err[m & keep]), "copy_first_frame_rms": error_summary(copy[m & keep])["rms"]}
            for name, m in situation_masks(state, tokens, first, goal).items()}  # fmt: skip
