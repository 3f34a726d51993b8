"""``odeplan predict``: look at what a trained ODEWorld predicts for one episode.

- pixels: a video (mp4 or gif) of the recorded frames beside the decoded predictions,
  forward from an anchor frame or backward (receding, integrating −v), at any frame rate;
- state: a PNG of the recorded and predicted state dimensions over time;
- both: a PNG of latent trajectories in the first two principal components, the encoded
  recorded path beside the integrated one, with the learned velocity field as arrows.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odeplan.exceptions import UsageError
from odeplan.world import ODEWorld


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError("plots need matplotlib: pip install 'odeplan[plot]'") from None
    return plt


def predicted_tokens(
    world: ODEWorld, states: np.ndarray, timestamps: np.ndarray, anchor: int, frames: int, fps: float,
    backward: bool = False,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(predicted tokens (F+1, N, C) at ``fps``, index of the recorded frame nearest each)."""
    t = states.shape[0]
    if not 0 <= anchor < t:
        raise UsageError(f"anchor frame {anchor} out of range; the episode has {t} frames")
    if fps <= 0:
        raise UsageError(f"fps must be positive, got {fps}")
    period = float(np.median(np.diff(timestamps)))
    dtau = 1.0 / (fps * world.horizon_s)
    s_0 = torch.from_numpy(states[anchor : anchor + 1])
    goal = torch.from_numpy(states[-1:])
    if backward:
        steps = world.receding(s_0, goal, frames, dtau=dtau, backward=True)[:, 0].numpy()
        pred = np.concatenate([states[anchor : anchor + 1], steps])
        offsets = -np.arange(frames + 1) / fps
    else:
        pred = world.predict(s_0, goal, torch.arange(frames + 1, dtype=torch.float32) * dtau)[:, 0].numpy()
        offsets = np.arange(frames + 1) / fps
    nearest = np.clip(anchor + np.rint(offsets / period).astype(int), 0, t - 1)
    return pred, nearest


def write_video(path: str | Path, real: np.ndarray, predicted: np.ndarray, fps: float) -> Path:
    """Side by side: recorded | predicted, uint8 (F, H, W, 3) each."""
    import imageio.v2 as imageio

    gap = np.full((real.shape[0], real.shape[1], 2, 3), 255, dtype=np.uint8)
    frames = np.concatenate([real, gap, predicted], axis=2)
    scale = max(1, 256 // real.shape[1])
    frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    if out.suffix == ".mp4":
        imageio.mimsave(tmp, list(frames), fps=fps, macro_block_size=1)
    else:
        imageio.mimsave(tmp, list(frames), duration=1000.0 / fps, loop=0)  # gif: ms per frame
    tmp.replace(out)
    return out


def plot_states(
    path: str | Path, world: ODEWorld, real: np.ndarray, predicted: np.ndarray, fps: float,
    estimated: np.ndarray | None = None,
) -> Path:  # fmt: skip
    """Recorded and predicted state dimensions (in physical units) over time; ``estimated``:
    the tokens a camera model read off the recorded frames (its object dimensions differ
    from the recorded ones by the estimator's error), drawn too."""
    plt = _pyplot()
    truth, pred = world.backbone.decode(torch.from_numpy(real)), world.backbone.decode(torch.from_numpy(predicted))
    seen = None if estimated is None else world.backbone.decode(torch.from_numpy(estimated))
    dims = truth.shape[-1]
    cols = 4
    rows = -(-dims // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.2 * rows), squeeze=False)
    time = np.arange(len(pred)) / fps
    for d, ax in enumerate(axes.flat):
        if d >= dims:
            ax.axis("off")
            continue
        ax.plot(time, truth[:, d], color="0.3", label="recorded")
        if seen is not None:
            ax.plot(time, seen[:, d], color="tab:blue", linewidth=0.8, label="read off the frames")
        ax.plot(time, pred[:, d], color="tab:orange", linestyle="--", label="predicted")
        ax.set_title(f"state dim {d}", fontsize=8)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)
    axes.flat[0].set_xlabel("time [s]", fontsize=7)
    fig.tight_layout()
    return _save(fig, plt, path)


def plot_latents(
    path: str | Path, world: ODEWorld, episodes: list[np.ndarray], timestamps: list[np.ndarray],
    anchors: Sequence[int] = (0,),
) -> Path:  # fmt: skip
    """Encoded (recorded) and integrated latent paths of each episode from each anchor frame
    (the first by default; a disturbed episode: one before the disturbance, one after), in PCA,
    with v_θ at points of the integrated path as arrows."""
    plt = _pyplot()
    encoded, integrated, arrows, labels = [], [], [], []
    with torch.inference_mode():
        for e, (states, ts) in enumerate(zip(episodes, timestamps, strict=True)):
            for a in anchors:
                if not 0 <= a < len(states) - 1:
                    raise UsageError(f"latent anchor {a} out of range; the episode has {len(states)} frames")
                rest, times = states[a:], ts[a:]
                s_0, goal = torch.from_numpy(rest[:1]), torch.from_numpy(rest[-1:])
                rec = world.model.encode(torch.from_numpy(rest), s_0.expand(len(rest), -1, -1)).flatten(1).numpy()
                taus = torch.from_numpy(((times - times[0]) / world.horizon_s).astype(np.float32))
                z = world.latents(s_0, goal, taus)[:, 0]
                z_0, c = world.model.encode(s_0, s_0), world.model.encode_goal(goal, s_0)
                v = world.model.velocity(z, taus, z_0.expand(len(z), -1, -1), c.expand(len(z), -1, -1))
                encoded.append(rec)
                integrated.append(z.flatten(1).numpy())
                arrows.append(v.flatten(1).numpy())
                labels.append(f"episode {e}, from frame {a}" if len(episodes) > 1 else f"from frame {a}")
    points = np.concatenate(encoded + integrated)
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    basis = vt[:2].T
    fig, ax = plt.subplots(figsize=(6, 5))
    colours = plt.cm.viridis(np.linspace(0, 1, len(encoded)))
    for e, colour in enumerate(colours):
        a = (encoded[e] - mean) @ basis
        b = (integrated[e] - mean) @ basis
        d = arrows[e] @ basis
        ax.plot(a[:, 0], a[:, 1], color=colour, alpha=0.5, linewidth=1, label=labels[e] if len(anchors) > 1 else None)
        ax.plot(b[:, 0], b[:, 1], color=colour, linestyle="--", linewidth=1.5)
        k = slice(None, None, max(1, len(b) // 12))
        ax.quiver(
            b[k, 0], b[k, 1], d[k, 0], d[k, 1], color=colour, angles="xy", scale_units="xy", scale=20, width=0.004
        )
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title("latent paths: encoded (solid), integrated (dashed), v_θ (arrows)", fontsize=9)
    if len(anchors) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, plt, path)


def _save(fig: Any, plt: Any, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out
