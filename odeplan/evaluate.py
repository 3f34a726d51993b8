"""Open-loop prediction error of a world model on held-out episodes, with baselines.

In the normalised state space (or the backbone's feature space): from an anchor frame
s_0, predict k frames ahead and compare with the recorded frame, beside copying s_0,
extrapolating linearly from the frame before the anchor, and copying the goal (the
episode's last frame, which the model is given as its condition).

A target past an episode's end would have to be the last frame held, which is the goal
itself: a model that outputs its goal would score well there without predicting
anything. So the main scores (``<name>_<k>``) use anchors drawn so that the k-th frame
exists; ``<name>_<k>_all`` keep the held frames, as a second view, and
``past_end_share_<k>`` says how many of those targets were the held goal. With named
groups of state dimensions (``StateBackbone.groups``) every score is also given per
group (``<name>_<k>/<group>``), so one group cannot hide another.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from odeplan.world import ODEWorld

BASELINES = ("copy", "linear", "goal")


def _sq_error(guess: np.ndarray, truth: np.ndarray, dims: slice | None = None) -> list[float]:
    """Per-sample mean squared error over tokens and features (a slice of the features); a
    prediction that diverged (overflowed to inf or NaN) has an infinite error, so a mean over
    it is inf rather than a NaN that every comparison silently fails."""
    diff = (guess - truth) ** 2
    err = (diff if dims is None else diff[..., dims]).mean(axis=(1, 2))
    return np.where(np.isfinite(err), err, np.inf).tolist()


def prediction_errors(
    world: ODEWorld,
    episodes: list[np.ndarray],
    timestamps: list[np.ndarray],
    horizons: tuple[int, ...] = (16, 64),
    anchors_per_episode: int | None = None,
    seed: int = 0,
    groups: dict[str, slice] | None = None,
) -> dict[str, float]:
    """Mean squared error at each horizon k [frames] of the model (``model_<k>``) and the
    baselines (``copy_<k>``, ``linear_<k>``, ``goal_<k>``) on frames inside the episodes;
    the same with held frames past the end (``..._all``); per group of dimensions; and the
    number of scored targets (``samples_<k>``).

    By default every frame of an episode is an anchor (every one with k frames after it,
    for the scores inside episodes); ``anchors_per_episode`` draws that many instead, with
    replacement. Every episode weighs the same in a score (the mean over its anchors), as
    when the same number was drawn from each, so a long episode with many anchors does not
    outweigh the rest. Drawing 8 per episode was the default once, and on short held-out
    sets the draw decided orderings: on door-open-v3 (20 test episodes of about 80 frames,
    about 15 anchors each with 64 frames after them) no-decoupling scored 0.055 against
    ODEWorld's 0.077 at 64 frames from the drawn anchors, 0.071 against 0.082 from all."""
    rng = np.random.default_rng(seed)

    def draw(low: int, high: int) -> np.ndarray:
        if anchors_per_episode is None:
            return np.arange(low, high)
        return rng.integers(low, high, anchors_per_episode)

    out: dict[str, list[float]] = {}
    kmax = max(horizons)

    def score(k: int, held: bool, pred: np.ndarray, states: np.ndarray, anchors: np.ndarray, truth: np.ndarray) -> None:
        tag = f"{k}_all" if held else str(k)
        linear = states[anchors] + k * (states[anchors] - states[anchors - 1])
        guesses = {"model": pred, "copy": states[anchors], "linear": linear, "goal": states[-1:]}
        for name, guess in guesses.items():
            guess = np.broadcast_to(guess, truth.shape)
            out.setdefault(f"{name}_{tag}", []).append(float(np.mean(_sq_error(guess, truth))))
            if held:
                continue
            for group, dims in (groups or {}).items():
                out.setdefault(f"{name}_{tag}/{group}", []).append(float(np.mean(_sq_error(guess, truth, dims))))

    for states, ts in zip(episodes, timestamps, strict=True):
        t = states.shape[0]
        frame_tau = float(np.median(np.diff(ts))) / world.horizon_s
        goal = torch.from_numpy(states[-1:])
        anchors = draw(1, t)  # anywhere: targets past the end are held
        taus = torch.arange(kmax + 1, dtype=torch.float32) * frame_tau
        pred = world.predict(torch.from_numpy(states[anchors]), goal.expand(len(anchors), -1, -1), taus).numpy()
        for k in horizons:
            ends = anchors + k
            out.setdefault(f"past_end_share_{k}", []).append(float(np.mean(ends > t - 1)))
            score(k, True, pred[k], states, anchors, states[np.minimum(ends, t - 1)])
            if t - k < 2:
                continue  # the episode is too short for this horizon
            inside = draw(1, t - k)
            grid = torch.arange(k + 1, dtype=torch.float32) * frame_tau
            ahead = world.predict(torch.from_numpy(states[inside]), goal.expand(len(inside), -1, -1), grid)[-1]
            score(k, False, ahead.numpy(), states, inside, states[inside + k])
            out.setdefault(f"samples_{k}", []).append(float(len(inside)))
    return {k: float(np.sum(v) if k.startswith("samples") else np.mean(v)) for k, v in out.items()}


def drift_profile(
    world: ODEWorld,
    episodes: list[np.ndarray],
    timestamps: list[np.ndarray],
    horizons: tuple[int, ...] = (1, 4, 16, 64),
    anchors_per_episode: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """Where a long open-loop prediction goes wrong, in latent space: at each horizon k
    [frames], the error of the integrated latent against f_dyn of the recorded frame
    (``latent_error_<k>``, per dimension; z has unit variance, so 2 is no relation at all)
    and how far it has left f_dyn's LayerNorm sphere, |RMS(z) − 1| (``latent_norm_drift_<k>``:
    every encoded latent has ≈ 0, the LayerNorm's eps aside); the state error the prediction
    would have were its latent exact, ‖g_dyn(f_dyn(s_k; s_0); s_0) − s_k‖² (``decode_floor_<k>``:
    what the encoder and decoder cost at that distance from the anchor, before integration);
    the state error of the integrated latent decoded, at these anchors (``decoded_error_<k>``:
    over ``latent_error_<k>`` it is how much state error the decoder makes of each unit of
    latent error, which tells a model whose latent goes further wrong from one whose decoder
    magnifies a like error more); and how well v_θ fits ż on the recorded frames
    (``field_fit``: ‖v − ż‖² / ‖ż‖², what L_v trains, held out). Frames inside episodes only."""
    from odeplan.ptflow.loss import LossConfig, latent_velocity
    from odeplan.ptflow.targets import sg_derivative

    if world.stepwise:
        return {}
    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    num, den = 0.0, 0.0
    kmax = max(horizons)
    model = world.model
    for states, ts in zip(episodes, timestamps, strict=True):
        t = states.shape[0]
        if t - kmax < 2:
            continue
        frame_tau = float(np.median(np.diff(ts))) / world.horizon_s
        anchors = rng.integers(1, t - kmax, anchors_per_episode)
        s_0 = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(states[-1:]).expand(len(anchors), -1, -1)
        z = world.latents(s_0, goal, torch.arange(kmax + 1, dtype=torch.float32) * frame_tau)
        with torch.inference_mode():
            for k in horizons:
                target = torch.from_numpy(states[anchors + k])
                truth = model.encode(target, s_0)
                acc.setdefault(f"latent_error_{k}", []).append(float(((z[k] - truth) ** 2).mean()))
                floor = float(((model.decode(truth, s_0) - target) ** 2).mean())
                acc.setdefault(f"decode_floor_{k}", []).append(floor)
                decoded = float(((model.decode(z[k], s_0) - target) ** 2).mean())
                acc.setdefault(f"decoded_error_{k}", []).append(decoded)
                drift = (z[k].pow(2).mean(-1).sqrt() - 1).abs().mean()
                acc.setdefault(f"latent_norm_drift_{k}", []).append(float(drift))
        later = np.minimum(anchors + rng.integers(0, kmax + 1, len(anchors)), t - 1)
        s_dot = torch.from_numpy((sg_derivative(states, later) / frame_tau).astype(np.float32))
        z_t, z_dot = latent_velocity(model, torch.from_numpy(states[later]), s_dot, s_0, LossConfig())
        with torch.inference_mode():
            z_0, c = model.encode_start(s_0, goal)
            tau = torch.from_numpy(((later - anchors) * frame_tau).astype(np.float32))
            v = model.velocity(z_t.detach(), tau, z_0, c)
            num += float(((v - z_dot.detach()) ** 2).sum())
            den += float((z_dot.detach() ** 2).sum())
    out = {k: float(np.mean(v)) for k, v in acc.items()}
    for k in horizons:
        if out.get(f"latent_error_{k}", 0.0) > 0:
            out[f"decoder_gain_{k}"] = out[f"decoded_error_{k}"] / out[f"latent_error_{k}"]
    if den > 0:
        out["field_fit"] = num / den
    return out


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


def planned_ranks(
    world: ODEWorld,
    episodes: list[np.ndarray],
    timestamps: list[np.ndarray],
    horizons: tuple[int, ...] = (1, 4, 8, 16, 32),
    samples: int = 5000,
    seed: int = 0,
) -> dict[str, float]:
    """RankMe as the paper computes it: the effective rank of ``samples`` planned latents z_h
    (integrated from z_0 toward each episode's goal) at each horizon h [frames]
    (``planned_rank_<h>``), anchors drawn over the episodes and their frames."""
    rng = np.random.default_rng(seed)
    which = rng.integers(0, len(episodes), samples)
    frames = np.array([rng.integers(0, episodes[e].shape[0]) for e in which])
    s_0 = torch.from_numpy(np.stack([episodes[e][f] for e, f in zip(which, frames, strict=True)]))
    goal = torch.from_numpy(np.stack([episodes[e][-1] for e in which]))
    frame_tau = float(np.median(np.diff(timestamps[0]))) / world.horizon_s
    grid = torch.tensor([0, *horizons], dtype=torch.float32) * frame_tau
    z = world.latents(s_0, goal, grid).flatten(2).numpy()  # (H+1, B, K·D)
    return {f"planned_rank_{h}": effective_rank(z[i + 1]) for i, h in enumerate(horizons)}


def backward_error(
    world: ODEWorld,
    episodes: list[np.ndarray],
    timestamps: list[np.ndarray],
    back: int = 16,
    dtau: float = 0.05,
    seed: int = 0,
    frames: list[np.ndarray] | None = None,
) -> dict[str, float]:
    """Receding-horizon backward prediction, as the paper's appendix plans it: integrate −v
    for Δτ = ``dtau``, re-anchor at the decoded state, repeat; a last, shorter step lands
    exactly ``back`` frames before a random anchor (the frames' length comes from the
    timestamps). Scored against the recorded frame and against copying the anchor; with
    the recorded ``frames`` (and a backbone with a pixel decoder), also in PSNR."""
    from odeplan.backbones.conv import psnr

    rng = np.random.default_rng(seed)
    model_err, copy_err, model_psnr, copy_psnr = [], [], [], []
    for i, (states, ts) in enumerate(zip(episodes, timestamps, strict=True)):
        if states.shape[0] <= back:
            continue
        span = back * float(np.median(np.diff(ts))) / world.horizon_s  # [τ]
        full = int(np.floor(span / dtau + 1e-6))
        rest = span - full * dtau
        anchors = rng.integers(back, states.shape[0], 8)
        s = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        if full:
            s = world.receding(s, goal, full, dtau=dtau, backward=True)[-1]
        if rest > 1e-6:
            s = world.receding(s, goal, 1, dtau=rest, backward=True)[-1]
        pred = s.numpy()
        truth = states[anchors - back]
        model_err.extend(_sq_error(pred, truth))
        copy_err.extend(_sq_error(states[anchors], truth))
        if frames is not None:
            with torch.inference_mode():
                decoded = world.backbone.decode(torch.from_numpy(pred)).numpy()
            real = frames[i][anchors - back]
            model_psnr.append(psnr(decoded, real))
            copy_psnr.append(psnr(frames[i][anchors], real))
    result = {f"backward_{back}": float(np.mean(model_err)), f"backward_copy_{back}": float(np.mean(copy_err))}
    if model_psnr:
        result.update({f"backward_psnr_{back}": float(np.mean(model_psnr)),
                       f"backward_copy_psnr_{back}": float(np.mean(copy_psnr))})  # fmt: skip
    return result


def interpolation_errors(
    world: ODEWorld, episodes: list[np.ndarray], frames: list[np.ndarray] | None = None, seed: int = 0,
    groups: dict[str, slice] | None = None,
) -> dict[str, float]:  # fmt: skip
    """A model trained on every third frame, scored on the two skipped frames between
    observed frames a and a + 3 (in original frames), every method given the same frames:
    the model predicts forward from a and backward from a + 3 and blends the two by
    nearness (``interp``); linear interpolation blends a and a + 3 (``linear_interp``).
    ``interp_bridge``: each of the model's two paths pinned to both observed frames, the
    path's miss at each end (s_a − path(a), s_{a+3} − path(a + 3)) removed in proportion to
    nearness, and the two pinned paths averaged: linear interpolation plus the model's own
    bend between the frames, so that what the model adds is only what it knows of the
    motion's shape. Besides, from a alone: the model forward (``interp_forward``) and
    holding a (``hold_interp``). With the recorded ``frames``, the decoded predictions in
    PSNR too (``interp``). ``groups``: every error also per group of state dimensions
    (``<name>_mse/<group>``): a gripper that opens or closes between a and a + 3 switches at a
    time neither frame tells, and its error can outweigh every other group's."""
    from odeplan.backbones.conv import psnr

    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    fine_tau = world.frame_tau / 3  # the original frame spacing
    for i, states in enumerate(episodes):
        t = states.shape[0]
        if t < 7:
            continue
        anchors = 3 * rng.integers(0, (t - 4) // 3, 8)
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        grid = torch.tensor([0.0, fine_tau, 2 * fine_tau, 3 * fine_tau])
        forward = world.predict(torch.from_numpy(states[anchors]), goal, grid).numpy()
        backward = world.predict(torch.from_numpy(states[anchors + 3]), goal, -grid).numpy()
        start, end = states[anchors], states[anchors + 3]
        for k in (1, 2):
            w = k / 3
            pinned_forward = forward[k] + (1 - w) * (start - forward[0]) + w * (end - forward[3])
            pinned_backward = backward[3 - k] + (1 - w) * (start - backward[3]) + w * (end - backward[0])
            guesses = {
                "interp": (1 - w) * forward[k] + w * backward[3 - k],
                "interp_bridge": 0.5 * (pinned_forward + pinned_backward),
                "interp_bridge_forward": pinned_forward,
                "linear_interp": (1 - w) * start + w * end,
                "interp_forward": forward[k],
                "hold_interp": start,
            }
            for name, guess in guesses.items():
                acc.setdefault(f"{name}_mse", []).extend(_sq_error(guess, states[anchors + k]))
                for group, dims in (groups or {}).items():
                    acc.setdefault(f"{name}_mse/{group}", []).extend(_sq_error(guess, states[anchors + k], dims))
            if frames is not None:
                real = frames[i].astype(np.float64)
                lerp = (1 - w) * real[anchors] + w * real[anchors + 3]
                with torch.inference_mode():
                    decoded = world.backbone.decode(torch.from_numpy(guesses["interp"])).numpy()
                acc.setdefault("interp_psnr", []).append(psnr(decoded, frames[i][anchors + k]))
                acc.setdefault("linear_interp_psnr", []).append(
                    psnr(np.round(lerp).astype(np.uint8), frames[i][anchors + k])
                )
    return {k: float(np.mean(v)) for k, v in acc.items()}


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
    frames at each horizon (frames inside the episodes), of copying the anchor frame and
    the goal frame, of the dynamics reconstruction
    through g_dyn(f_dyn(s_t; s_0); s_0) and of the backbone's own reconstruction."""
    from odeplan.backbones.conv import psnr, ssim

    conv = world.backbone
    rng = np.random.default_rng(seed)
    acc: dict[str, list[float]] = {}
    for images, states, ts in zip(frames, tokens, timestamps, strict=True):
        t = states.shape[0]
        frame_tau = float(np.median(np.diff(ts))) / world.horizon_s
        goal = torch.from_numpy(states[-1:])
        with torch.inference_mode():
            for k in horizons:
                if t - k < 1:
                    continue  # too short for this horizon: only frames the episode has are scored
                anchors = rng.integers(0, t - k, anchors_per_episode)
                grid = torch.arange(k + 1, dtype=torch.float32) * frame_tau
                pred = world.predict(torch.from_numpy(states[anchors]), goal.expand(len(anchors), -1, -1), grid)
                truth = images[anchors + k]
                decoded = conv.decode(pred[-1]).numpy()
                acc.setdefault(f"psnr_{k}", []).append(psnr(decoded, truth))
                acc.setdefault(f"ssim_{k}", []).append(ssim(decoded, truth))
                acc.setdefault(f"copy_psnr_{k}", []).append(psnr(images[anchors], truth))
                acc.setdefault(f"goal_psnr_{k}", []).append(psnr(np.broadcast_to(images[-1:], truth.shape), truth))
            anchors = rng.integers(0, t, anchors_per_episode)
            s_0 = torch.from_numpy(states[anchors])
            later = np.minimum(anchors + rng.integers(0, 51, len(anchors)), t - 1)
            s_t = torch.from_numpy(states[later])
            rec = world.model.decode(world.model.encode(s_t, s_0), s_0)
            acc.setdefault("dyn_recon_psnr", []).append(psnr(conv.decode(rec).numpy(), images[later]))
            acc.setdefault("ae_psnr", []).append(psnr(conv.decode(s_t).numpy(), images[later]))
    return {k: float(np.mean(v)) for k, v in acc.items()}
