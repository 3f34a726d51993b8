"""Open-loop prediction error of a world model on held-out episodes, with baselines.

In the normalised state space: from an anchor frame s_0, predict k frames ahead
and compare with the recorded frame (held at the last frame past the end), beside
copying s_0 and extrapolating linearly from the frame before the anchor.
"""

from __future__ import annotations

import numpy as np
import torch

from odeplan.world import ODEWorld


def prediction_errors(
    world: ODEWorld,
    episodes: list[np.ndarray],
    timestamps: list[np.ndarray],
    horizons: tuple[int, ...] = (16, 64),
    anchors_per_episode: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """Mean squared error (over features) at each horizon [frames] for the model
    (``model_<k>``), copying the anchor (``copy_<k>``) and linear extrapolation
    (``linear_<k>``); anchors are drawn uniformly over each episode's frames (from the second)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {}
    kmax = max(horizons)
    for states, ts in zip(episodes, timestamps, strict=True):
        t = states.shape[0]
        frame_tau = float(np.median(np.diff(ts))) / world.horizon_s
        anchors = rng.integers(1, t, anchors_per_episode)
        s_0 = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        taus = torch.arange(kmax + 1, dtype=torch.float32) * frame_tau
        pred = world.predict(s_0, goal, taus).numpy()  # (kmax+1, B, N, C)
        for k in horizons:
            truth = states[np.minimum(anchors + k, t - 1)]
            linear = states[anchors] + k * (states[anchors] - states[anchors - 1])
            for name, guess in (("model", pred[k]), ("copy", states[anchors]), ("linear", linear)):
                out.setdefault(f"{name}_{k}", []).extend(((guess - truth) ** 2).mean(axis=(1, 2)).tolist())
    return {k: float(np.mean(v)) for k, v in out.items()}


def reconstruction_error(world: ODEWorld, episodes: list[np.ndarray], max_offset: int = 50, seed: int = 0) -> float:
    """‖g_dyn(f_dyn(s_t; s_0); s_0) − s_t‖² averaged over pairs drawn as in training: s_t at most
    ``max_offset`` frames after s_0 (held at the last frame)."""
    rng = np.random.default_rng(seed)
    errors = []
    with torch.inference_mode():
        for states in episodes:
            i0 = rng.integers(0, states.shape[0], 8)
            it = np.minimum(i0 + rng.integers(0, max_offset + 1, 8), states.shape[0] - 1)
            s_0, s_t = torch.from_numpy(states[i0]), torch.from_numpy(states[it])
            rec = world.model.decode(world.model.encode(s_t, s_0), s_0)
            errors.append(float(((rec - s_t) ** 2).mean()))
    return float(np.mean(errors))
