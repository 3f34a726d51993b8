"""Training targets of PT-Flow: sampled (s_0, s_t, ṡ_t, τ) from episodes of feature tokens.

- Normalised time τ = (time of s_t − time of s_0) / horizon, horizon ≈ the planning
  length (2.5 s = 50 frames at 20 Hz by default); s_0 may be any frame.
- ṡ from the 5-point Savitzky–Golay derivative filter w = [−2, −1, 0, 1, 2] / 10 per
  frame (ends padded by repeating the first and last frames), divided by the τ-length
  of a frame to give dṡ/dτ. The filter assumes uniformly spaced frames; τ itself comes
  from the timestamps, so a file sampled at another rate (say every third frame) is
  placed correctly in time.
- Past the last frame the state is held at the last frame and the target velocity is
  zero: the system is stationary once the goal is reached.
- ``inside_share``: by default the offset is uniform over [0, tau_max] from an anchor
  anywhere, so a long tau_max puts many targets past the end, on the stationary state.
  With a share p, that share of the samples instead draws the offset first and the
  anchor so that the target lies inside the episode; every horizon stays covered.
- ``input_noise`` (per token dimension) perturbs s_0 alone, the observation a plan starts
  from, so the model learns to plan from noisy sensors toward the clean path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from odeplan.exceptions import UsageError

SG5 = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) / 10.0


def sg_derivative(states: np.ndarray, index: np.ndarray) -> np.ndarray:
    """d s / d frame at integer frame indices (M,) of states (T, ...): (M, ...).

    Indices past the last frame give zero (the stationary extension)."""
    t = states.shape[0]
    index = np.asarray(index)
    window = np.clip(index[:, None] + np.arange(-2, 3)[None, :], 0, t - 1)  # (M, 5)
    d = np.tensordot(SG5, states[window].swapaxes(0, 1), axes=(0, 0))  # (M, ...)
    d[index > t - 1] = 0.0
    return d


@dataclass
class Sample:
    """A batch of training samples, tensors with batch B first: s_0, s_t, goal (B, N, C),
    s_dot (B, N, C) = dṡ/dτ, tau (B,); for the consistency and discrete baselines also the
    state a few frames later and its τ."""

    s_0: torch.Tensor
    s_t: torch.Tensor
    s_dot: torch.Tensor
    goal: torch.Tensor
    tau: torch.Tensor
    s_ahead: torch.Tensor | None = None  # the state ``ahead`` frames after s_t (held at the end)
    tau_ahead: torch.Tensor | None = None
    frame_tau: torch.Tensor | None = None  # (B,): the length in τ of a frame of each sample's episode
    s_before: torch.Tensor | None = None  # a frame as far before s_0 as s_t is after it (held at the first)

    def to(self, device: torch.device) -> Sample:
        """The batch on ``device`` (itself when it is there already)."""
        if self.s_0.device == device:
            return self
        moved: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            moved[f.name] = None if value is None else value.to(device)
        return Sample(**moved)


class TargetSampler:
    """Draws PT-Flow samples from episodes of feature tokens (each (T, N, C), float32).

    Per episode and batch it draws ``windows`` anchors s_0 uniformly over the frames and
    offsets uniformly over [0, tau_max] of normalised time (``inside_share`` of them placed
    inside the episode); the goal is the episode's last frame (its condition c, reached at
    the end), or with ``goals`` (one (N, C) per episode) the goal the episode was recorded
    with: what a planner is given at run time, which an episode that was disturbed (the object
    moved, the arm shoved) can end away from."""

    def __init__(
        self,
        episodes: list[np.ndarray],
        timestamps: list[np.ndarray],
        horizon_s: float = 2.5,
        tau_max: float = 1.0,
        windows: int = 4,
        input_noise: np.ndarray | None = None,
        inside_share: float = 0.0,
        goals: list[np.ndarray] | None = None,
    ) -> None:
        if not episodes:
            raise UsageError("no episodes to sample from")
        if len(episodes) != len(timestamps):
            raise UsageError(f"{len(episodes)} episodes but {len(timestamps)} timestamp arrays")
        if horizon_s <= 0 or tau_max <= 0 or windows < 1:
            raise UsageError(
                f"horizon_s, tau_max must be positive and windows ≥ 1, got {horizon_s}, {tau_max}, {windows}"
            )
        self.episodes = [np.asarray(e, dtype=np.float32) for e in episodes]
        if goals is not None and [np.shape(g) for g in goals] != [e.shape[1:] for e in self.episodes]:
            raise UsageError(f"goals must be one token array per episode, each shaped {self.episodes[0].shape[1:]}")
        self.goals = None if goals is None else [np.asarray(g, dtype=np.float32)[None] for g in goals]
        self.taus = []
        self.frame_tau = []
        for e, ts in zip(self.episodes, timestamps, strict=True):
            ts = np.asarray(ts, dtype=np.float64)
            if ts.shape != (e.shape[0],):
                raise UsageError(f"timestamps {ts.shape} do not match an episode of {e.shape[0]} frames")
            self.taus.append((ts - ts[0]) / horizon_s)
            self.frame_tau.append(float(np.median(np.diff(ts))) / horizon_s if len(ts) > 1 else 1.0)
        if not 0.0 <= inside_share <= 1.0:
            raise UsageError(f"inside_share must be in [0, 1], got {inside_share}")
        self.horizon_s, self.tau_max, self.windows, self.inside_share = horizon_s, tau_max, windows, inside_share
        self.input_noise = None
        if input_noise is not None and np.any(input_noise):
            sigma = np.asarray(input_noise, dtype=np.float32)
            if sigma.shape != self.episodes[0].shape[-1:] or not np.all(np.isfinite(sigma) & (sigma >= 0)):
                raise UsageError(f"input_noise must be {self.episodes[0].shape[-1]} stds >= 0, got {sigma}")
            self.input_noise = sigma

    def sample(
        self, rng: np.random.Generator, episodes: int, ahead: int = 0, draw_ahead: bool = False, before: bool = False
    ) -> Sample:
        """``episodes`` episodes drawn with replacement, ``windows`` samples each; with
        ``ahead`` > 0 also the state that many frames after s_t (``draw_ahead``: a number of
        frames drawn per sample from 1…ahead); with ``before`` also the frame as many frames
        before s_0 as s_t lies after it, held at the first frame (``Sample.s_before``)."""
        s0, st, sd, goal, tau, sa, ta, ft, sb = [], [], [], [], [], [], [], [], []
        for e in rng.integers(0, len(self.episodes), episodes):
            states, taus, dtau = self.episodes[e], self.taus[e], self.frame_tau[e]
            t = states.shape[0]
            i0 = rng.integers(0, t, self.windows)
            k = rng.integers(0, max(1, round(self.tau_max / dtau)) + 1, self.windows)  # offset [frames]
            if self.inside_share > 0:  # these anchors leave room for their offset
                inside = (rng.random(self.windows) < self.inside_share) & (k <= t - 1)
                i0[inside] = (rng.random(int(inside.sum())) * (t - k[inside])).astype(np.int64)
            i = i0 + k
            held = np.minimum(i, t - 1)  # past the last frame the state is held there
            s0.append(states[i0])
            st.append(states[held])
            sd.append(sg_derivative(states, i) / dtau)
            goal.append(np.repeat(states[-1:] if self.goals is None else self.goals[e], self.windows, axis=0))
            ft.append(np.full(self.windows, dtau))
            tau.append(taus[held] - taus[i0] + (i - held) * dtau)
            if ahead:
                j = i + (rng.integers(1, ahead + 1, self.windows) if draw_ahead else ahead)
                held_j = np.minimum(j, t - 1)
                sa.append(states[held_j])
                ta.append(taus[held_j] - taus[i0] + (j - held_j) * dtau)
            if before:
                sb.append(states[np.maximum(i0 - k, 0)])
        if self.input_noise is not None:  # drawn last, so the same rng gives the same samples with or without
            start = np.concatenate(s0)
            s0 = [start + rng.normal(0.0, 1.0, start.shape).astype(np.float32) * self.input_noise]

        def tensor(parts: list[np.ndarray]) -> torch.Tensor:
            return torch.from_numpy(np.concatenate(parts).astype(np.float32))

        return Sample(tensor(s0), tensor(st), tensor(sd), tensor(goal), tensor(tau),
                      s_ahead=tensor(sa) if ahead else None, tau_ahead=tensor(ta) if ahead else None,
                      frame_tau=tensor(ft), s_before=tensor(sb) if before else None)  # fmt: skip
