"""Open-loop prediction error of a world model on held-out episodes, with baselines.

In the normalised state space: from an anchor frame s_0, predict k frames ahead
and compare with the recorded frame (held at the last frame past the end), beside
copying s_0 and extrapolating linearly from the frame before the anchor.
"""

from __future__ import annotations

import time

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


def effective_rank(x: np.ndarray) -> float:
    """RankMe: exp of the entropy of the normalised singular values of x (samples, dims)."""
    x = np.asarray(x, dtype=np.float64)
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    p = sv / max(sv.sum(), 1e-12) + 1e-12
    return float(np.exp(-(p * np.log(p)).sum()))


def latent_ranks(world: ODEWorld, episodes: list[np.ndarray], seed: int = 0) -> dict[str, float]:
    """Effective rank of z = f_dyn(s_t; s_0) over held-out (s_0, s_t) pairs, and of the features s_t."""
    rng = np.random.default_rng(seed)
    zs, ss = [], []
    with torch.inference_mode():
        for states in episodes:
            i0 = rng.integers(0, states.shape[0], 16)
            it = np.minimum(i0 + rng.integers(0, 51, 16), states.shape[0] - 1)
            s_0, s_t = torch.from_numpy(states[i0]), torch.from_numpy(states[it])
            zs.append(world.model.encode(s_t, s_0).flatten(1).numpy())
            ss.append(states[it].reshape(len(it), -1))
    return {
        "effective_rank": effective_rank(np.concatenate(zs)),
        "feature_effective_rank": effective_rank(np.concatenate(ss)),
    }


def backward_error(
    world: ODEWorld, episodes: list[np.ndarray], back: int = 16, seed: int = 0, frames: list[np.ndarray] | None = None
) -> dict[str, float]:
    """Receding-horizon backward prediction ``back`` frames back from a random anchor, against
    the recorded frame and against copying the anchor; with the recorded ``frames`` (and a
    backbone with a pixel decoder), also in PSNR of the decoded prediction."""
    from odeplan.backbones.conv import psnr

    rng = np.random.default_rng(seed)
    every = max(1, round(0.05 / world.frame_tau))  # frames per re-anchoring step (Δτ ≈ 0.05)
    steps = max(1, back // every)
    model_err, copy_err, model_psnr, copy_psnr = [], [], [], []
    for i, states in enumerate(episodes):
        if states.shape[0] <= steps * every:
            continue
        anchors = rng.integers(steps * every, states.shape[0], 8)
        s = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        pred = world.receding(s, goal, steps, dtau=every * world.frame_tau, backward=True)[-1].numpy()
        truth = states[anchors - steps * every]
        model_err.extend(((pred - truth) ** 2).mean(axis=(1, 2)).tolist())
        copy_err.extend(((states[anchors] - truth) ** 2).mean(axis=(1, 2)).tolist())
        if frames is not None:
            with torch.inference_mode():
                decoded = world.backbone.decode(torch.from_numpy(pred)).numpy()
            real = frames[i][anchors - steps * every]
            model_psnr.append(psnr(decoded, real))
            copy_psnr.append(psnr(frames[i][anchors], real))
    result = {f"backward_{back}": float(np.mean(model_err)), f"backward_copy_{back}": float(np.mean(copy_err))}
    if model_psnr:
        result.update({f"backward_psnr_{back}": float(np.mean(model_psnr)),
                       f"backward_copy_psnr_{back}": float(np.mean(copy_psnr))})  # fmt: skip
    return result


def rollout_ms(world: ODEWorld, tokens: tuple[int, int], frames: int = 64, repeats: int = 20) -> float:
    """Median time [ms] of one 64-frame latent rollout with decoding, batch 1, one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        s_0 = torch.zeros(1, *tokens)
        taus = torch.arange(frames + 1, dtype=torch.float32) * world.frame_tau
        times = []
        for _ in range(repeats + 2):
            start = time.perf_counter()
            world.predict(s_0, s_0, taus)
            times.append(time.perf_counter() - start)
        return float(np.median(times[2:]) * 1e3)
    finally:
        torch.set_num_threads(threads)


def pixel_scores(
    world: ODEWorld,
    frames: list[np.ndarray],
    tokens: list[np.ndarray],
    timestamps: list[np.ndarray],
    horizons: tuple[int, ...] = (16, 64),
    anchors_per_episode: int = 4,
    seed: int = 0,
) -> dict[str, float]:
    """PSNR [dB] and SSIM of decoded predictions (g_obs(g_dyn(z_τ; s_0))) against the recorded
    frames at each horizon, of copying the anchor frame, of the dynamics reconstruction
    through g_dyn(f_dyn(s_t; s_0); s_0) and of the backbone's own reconstruction."""
    from odeplan.backbones.conv import psnr, ssim

    conv = world.backbone
    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    kmax = max(horizons)
    for images, states, ts in zip(frames, tokens, timestamps, strict=True):
        t = states.shape[0]
        frame_tau = float(np.median(np.diff(ts))) / world.horizon_s
        anchors = rng.integers(0, t, anchors_per_episode)
        s_0 = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        pred = world.predict(s_0, goal, torch.arange(kmax + 1, dtype=torch.float32) * frame_tau)
        with torch.inference_mode():
            for k in horizons:
                truth = images[np.minimum(anchors + k, t - 1)]
                decoded = conv.decode(pred[k]).numpy()
                acc.setdefault(f"psnr_{k}", []).append(psnr(decoded, truth))
                acc.setdefault(f"ssim_{k}", []).append(ssim(decoded, truth))
                acc.setdefault(f"copy_psnr_{k}", []).append(psnr(images[anchors], truth))
            later = np.minimum(anchors + rng.integers(0, 51, len(anchors)), t - 1)
            s_t = torch.from_numpy(states[later])
            rec = world.model.decode(world.model.encode(s_t, s_0), s_0)
            acc.setdefault("dyn_recon_psnr", []).append(psnr(conv.decode(rec).numpy(), images[later]))
            acc.setdefault("ae_psnr", []).append(psnr(conv.decode(s_t).numpy(), images[later]))
    return {k: float(np.mean(v)) for k, v in acc.items()}
