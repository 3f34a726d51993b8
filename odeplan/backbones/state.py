"""The low-dimensional state as feature tokens: s = (x − mean) / std, one token (N = 1).

Fitted once on the demonstrations (mean and std per dimension over every frame);
its decoder is the inverse map. Fixed, not learned: the PT-Flow targets ṡ are
computed in this space. The std is floored (``std_floor``, in the observation's own
units): a dimension that barely varies in the demonstrations (a block's height, fingers
held closed) would otherwise turn a few millimetres of sensor noise, or a knock, into an
input of many standard deviations that the model never saw.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from odeplan.exceptions import UsageError

DEFAULT_KEYS = ("joint_states", "gripper_states", "ee_pos", "object_state")
STD_FLOOR = 0.01  # [m or rad]: the default floor of the fitted std (every shipped state model uses it;
# at 1 mm a Push block's height, the closed fingers and Pusher's fixed goal sat on the floor)


class StateBackbone:
    """Concatenates observation keys and normalises them; tokens (B, 1, C)."""

    def __init__(
        self, keys: Sequence[str], mean: np.ndarray, std: np.ndarray, sizes: Sequence[int] | None = None
    ) -> None:
        self.keys = tuple(keys)
        self.sizes = tuple(int(n) for n in sizes) if sizes is not None else None
        self.mean = np.asarray(mean, dtype=np.float32)
        self.std = np.asarray(std, dtype=np.float32)
        if self.mean.shape != self.std.shape or self.mean.ndim != 1:
            raise UsageError(f"mean and std must be matching vectors, got {self.mean.shape} and {self.std.shape}")
        if np.any(self.std <= 0):
            raise UsageError("std must be positive")
        if self.sizes is not None and (len(self.sizes) != len(self.keys) or sum(self.sizes) != self.mean.shape[0]):
            raise UsageError(
                f"sizes {self.sizes} must give one width per key of {self.keys}, {self.mean.shape[0]} in all"
            )

    def groups(self) -> dict[str, slice]:
        """The token dimensions of each observation key (empty when the widths are unknown:
        a backbone saved before they were recorded)."""
        if self.sizes is None:
            return {}
        ends = np.cumsum(self.sizes)
        return {k: slice(int(e - n), int(e)) for k, n, e in zip(self.keys, self.sizes, ends, strict=True)}

    def channels(self, keys: Sequence[str]) -> tuple[int, ...]:
        """The token channels of the observation ``keys``, in token order."""
        groups = self.groups()
        if not groups:
            raise UsageError("this backbone does not record each key's width; refit it on the demonstrations")
        unknown = [k for k in keys if k not in groups]
        if unknown or not keys:
            raise UsageError(f"keys {list(keys)} must be some of the ones the model reads, {list(self.keys)}")
        return tuple(i for k in self.keys if k in keys for i in range(groups[k].start, groups[k].stop))

    @property
    def tokens(self) -> tuple[int, int]:
        """(N, C) of the feature tokens."""
        return 1, int(self.mean.shape[0])

    @staticmethod
    def fit(
        observations: Sequence[Mapping[str, np.ndarray]], keys: Sequence[str] = DEFAULT_KEYS,
        std_floor: float = STD_FLOOR,
    ) -> StateBackbone:  # fmt: skip
        """Per-dimension mean and std over all frames of all episodes (std floored at ``std_floor``)."""
        if not (np.isfinite(std_floor) and std_floor > 0):
            raise UsageError(f"std_floor must be positive (in the observation's units), got {std_floor}")
        flat = np.concatenate([StateBackbone._concat(obs, keys) for obs in observations], axis=0)
        first = observations[0]
        sizes: list[int] | None = [int(np.prod(np.asarray(first[k]).shape[1:])) for k in keys]  # width per frame
        if sum(sizes or []) != flat.shape[-1]:
            sizes = None
        return StateBackbone(keys, flat.mean(axis=0), np.maximum(flat.std(axis=0), std_floor), sizes)

    def token_noise(self, obs: Mapping[str, np.ndarray], noise: Mapping[str, float]) -> np.ndarray:
        """Per-dimension std (C,) in token units of Gaussian noise of ``noise[key]`` (its own
        units) on each named key of observations shaped like ``obs``."""
        unknown = [k for k in noise if k not in self.keys]
        if unknown:
            raise UsageError(f"noise names {unknown}, which the model does not read (it reads {list(self.keys)})")
        sigma = [np.full(np.asarray(obs[k]).shape[-1], noise.get(k, 0.0)) for k in self.keys]
        return (np.concatenate(sigma) / self.std).astype(np.float32)

    @staticmethod
    def _concat(obs: Mapping[str, np.ndarray], keys: Sequence[str]) -> np.ndarray:
        missing = [k for k in keys if k not in obs]
        if missing:
            raise UsageError(f"observation keys {missing} missing; available: {sorted(obs)}")
        first = np.asarray(obs[keys[0]])
        lead = first.shape[:-1] if first.ndim > 1 else ()
        parts = [np.asarray(obs[k], dtype=np.float32).reshape(*lead, -1) for k in keys]
        return np.concatenate(parts, axis=-1)

    def encode(self, obs: Mapping[str, np.ndarray]) -> torch.Tensor:
        """Observation arrays with leading dims (...) → tokens (..., 1, C)."""
        x = self._concat(obs, self.keys)
        if x.shape[-1] != self.mean.shape[0]:
            raise UsageError(f"state has {x.shape[-1]} dimensions, the backbone was fitted on {self.mean.shape[0]}")
        return torch.from_numpy((x - self.mean) / self.std).unsqueeze(-2)

    def decode(self, tokens: torch.Tensor) -> np.ndarray:
        """Tokens (..., 1, C) → the state vector in physical units (..., C)."""
        return tokens.squeeze(-2).detach().cpu().numpy() * self.std + self.mean

    def state_dict(self) -> dict[str, object]:
        out: dict[str, object] = {"keys": list(self.keys), "mean": self.mean.tolist(), "std": self.std.tolist()}
        if self.sizes is not None:
            out["sizes"] = list(self.sizes)
        return out

    @staticmethod
    def from_state_dict(d: Mapping[str, object]) -> StateBackbone:
        sizes = d.get("sizes")
        return StateBackbone(d["keys"], np.asarray(d["mean"]), np.asarray(d["std"]), sizes)  # type: ignore[arg-type]


def state_episodes(
    path: str | Path, keys: tuple[str, ...] | None = None, std_floor: float = STD_FLOOR,
    obs_noise: Mapping[str, float] | None = None, limit: int | None = None,
    fit_first: Callable[[int], int] | None = None,
) -> tuple[StateBackbone, list[np.ndarray], list[np.ndarray], np.ndarray | None]:  # fmt: skip
    """The state backbone fitted on an episode file (std floored at ``std_floor``), its
    episodes as tokens (T, 1, C), their timestamps, and ``obs_noise`` (std per key, in its
    units) as token noise (C,) (None without). ``limit``: the file's first episodes only;
    ``fit_first``: how many of the n episodes read the normalisation is fitted on (the
    first ones, a training split), so held-out episodes are normalised with statistics
    that never saw them."""
    from odeplan.data import EpisodeReader

    episodes = list(EpisodeReader(path).episodes())[:limit]
    if not episodes:
        raise UsageError(f"{path} holds no episodes")
    fitted = fit_first(len(episodes)) if fit_first is not None else len(episodes)
    if not 1 <= fitted <= len(episodes):
        raise UsageError(f"fit_first must give 1…{len(episodes)} (the episodes read), got {fitted}")
    backbone = StateBackbone.fit([e.obs for e in episodes[:fitted]], keys or DEFAULT_KEYS, std_floor)
    tokens = [backbone.encode(e.obs).numpy() for e in episodes]
    noise = backbone.token_noise(episodes[0].obs, obs_noise) if obs_noise else None
    return backbone, tokens, [e.timestamps for e in episodes], noise


def recorded_goals(path: str | Path, backbone: StateBackbone) -> list[np.ndarray]:
    """Each episode's recorded goal observation as tokens (1, C), in the file's order (its last
    frame where the file records none, ``Episode.goal_or_end``)."""
    from odeplan.data import EpisodeReader

    return [backbone.encode(e.goal_or_end()).numpy() for e in EpisodeReader(path).episodes()]
