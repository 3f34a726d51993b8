"""``odeplan bench world-model``: ODEWorld and the paper's baselines, same data and budget.

Every model is trained with the same configuration and steps on the same
episodes and scored on the same held-out ones (the last tenth):

- ``odeworld``: PT-Flow (first-order supervision, decoupled, stop-gradient);
- ``discrete``: a JEPA-style next-frame latent predictor (the velocity network as a
  residual step, matched to the encoding of the next frame);
- ``no_decoupling``: f_dyn and g_dyn not conditioned on s_0;
- ``consistency``: the integrated latent matched to the encoding 4 frames ahead
  instead of first-order supervision;
- ``no_stopgrad``: PT-Flow without the stop-gradient on its target.

Besides, a PT-Flow model trained on every third frame is scored on the skipped
frames against linear interpolation of the observed ones (any temporal resolution).
State observations are scored in the normalised state space. With an image backbone
(``--backbone DIR``) the MSE figures are in its feature space, and, where the backbone
has a pixel decoder (the convolutional one), every prediction is also decoded and
scored in PSNR and SSIM against the recorded frames; the pixel figures are null for
state observations and for DINOv2, which has no decoder.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odeplan.evaluate import (
    backward_error,
    latent_ranks,
    pixel_scores,
    prediction_errors,
    reconstruction_error,
    rollout_ms,
)
from odeplan.ptflow import LossConfig
from odeplan.train import Trainer, sampler_for, size_preset, state_episodes
from odeplan.world import ODEWorld

VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "odeworld": ({}, {}),
    "discrete": ({}, {"objective": "discrete"}),
    "no_decoupling": ({"decoupled": False}, {}),
    "consistency": ({}, {"objective": "consistency", "ahead": 4}),
    "no_stopgrad": ({}, {"stop_gradient": False}),
}


def _train(
    name: str,
    model_kw: dict[str, Any],
    loss_kw: dict[str, Any],
    size: str,
    backbone: Any,
    episodes: list[np.ndarray],
    stamps: list[np.ndarray],
    out: Path,
    seed: int,
    progress: bool,
    lr: float,
) -> ODEWorld:
    preset = size_preset(size)
    config = preset.train_config(seed=seed, lr=lr)
    model = preset.model_config(backbone.tokens, **model_kw)
    trainer = Trainer(
        model,
        LossConfig(**loss_kw),
        config,
        backbone,
        sampler_for(config, episodes, stamps),
        out / name,
    )
    trainer.run(progress=progress)
    return ODEWorld.load(out / name / "checkpoint")


def interpolation_errors(
    world: ODEWorld, episodes: list[np.ndarray], frames: list[np.ndarray] | None = None, seed: int = 0
) -> dict[str, float]:
    """A model trained on every third frame, scored on the two skipped frames after each observed
    anchor, beside linear interpolation between the observed frames around them; with the
    recorded ``frames``, also in PSNR of the decoded predictions (interpolating the pixels)."""
    from odeplan.backbones.conv import psnr

    rng = np.random.default_rng(seed)
    model_err, linear_err, model_psnr, linear_psnr = [], [], [], []
    fine_tau = world.frame_tau / 3  # the original frame spacing
    for i, states in enumerate(episodes):
        t = states.shape[0]
        anchors = 3 * rng.integers(0, (t - 4) // 3, 8)
        s_0 = torch.from_numpy(states[anchors])
        goal = torch.from_numpy(np.repeat(states[-1:], len(anchors), axis=0))
        pred = world.predict(s_0, goal, torch.tensor([0.0, fine_tau, 2 * fine_tau])).numpy()
        for k in (1, 2):
            truth = states[anchors + k]
            linear = states[anchors] + (k / 3) * (states[anchors + 3] - states[anchors])
            model_err.extend(((pred[k] - truth) ** 2).mean(axis=(1, 2)).tolist())
            linear_err.extend(((linear - truth) ** 2).mean(axis=(1, 2)).tolist())
            if frames is not None:
                real = frames[i].astype(np.float64)
                lerp = real[anchors] + (k / 3) * (real[anchors + 3] - real[anchors])
                with torch.inference_mode():
                    decoded = world.backbone.decode(torch.from_numpy(pred[k])).numpy()
                model_psnr.append(psnr(decoded, frames[i][anchors + k]))
                linear_psnr.append(psnr(np.round(lerp).astype(np.uint8), frames[i][anchors + k]))
    result = {"interp_mse": float(np.mean(model_err)), "linear_interp_mse": float(np.mean(linear_err))}
    if frames is not None:
        result.update(interp_psnr=float(np.mean(model_psnr)), linear_interp_psnr=float(np.mean(linear_psnr)))
    return result


def bench_world_model(data: str | Path, size: str = "ci", out: str | Path | None = None, seed: int = 0,
                      progress: bool = True, lr: float = 1e-4,
                      backbone_dir: str | Path | None = None) -> dict[str, Any]:  # fmt: skip
    """Train and score every variant on state observations, or on the tokens of the image
    backbone in ``backbone_dir``; returns the JSON of ``odeplan bench world-model``."""
    backbone: Any
    frames: list[np.ndarray] | None = None
    if backbone_dir is None:
        backbone, episodes, stamps, _ = state_episodes(data)
    else:
        from odeplan.backbones.images import image_training_set

        backbone, episodes, stamps, frames = image_training_set(data, backbone_dir, progress)
    held = max(1, len(episodes) // 10)
    train_eps, test_eps, train_ts, test_ts = episodes[:-held], episodes[-held:], stamps[:-held], stamps[-held:]
    test_frames = frames[-held:] if frames is not None else None
    folder = Path(out) if out else Path(tempfile.mkdtemp(prefix="odeplan-bench-"))
    obs = "state" if backbone_dir is None else f"pixels ({backbone.kind})"
    result: dict[str, Any] = {"size": size, "obs": obs, "lr": lr, "train_episodes": len(train_eps),
                              "test_episodes": held}  # fmt: skip
    result.update(dict.fromkeys(("ae_psnr", "copy_psnr_16", "copy_psnr_64", "interp_psnr", "linear_interp_psnr",
                                 "backward_psnr_16", "backward_copy_psnr_16")))  # fmt: skip
    worlds = {}
    pixel_keys = ("psnr_16", "psnr_64", "ssim_16", "ssim_64", "dyn_recon_psnr")
    for name, (model_kw, loss_kw) in VARIANTS.items():
        world = _train(name, model_kw, loss_kw, size, backbone, train_eps, train_ts, folder, seed, progress, lr)
        worlds[name] = world
        errors = prediction_errors(world, test_eps, test_ts)
        ranks = latent_ranks(world, test_eps)
        cfg = world.model.config
        result[name] = {
            "state_mse_16": errors["model_16"],
            "state_mse_64": errors["model_64"],
            "dyn_recon_mse": reconstruction_error(world, test_eps),
            "effective_rank": ranks["effective_rank"],
            "latent_dim": cfg.latent_tokens * cfg.latent_dim,
            **dict.fromkeys(pixel_keys),
        }  # fmt: skip
        if test_frames is not None:
            scores = pixel_scores(world, test_frames, test_eps, test_ts)
            result[name].update({k: scores[k] for k in pixel_keys})
            result.update(ae_psnr=scores["ae_psnr"], copy_psnr_16=scores["copy_psnr_16"],
                          copy_psnr_64=scores["copy_psnr_64"])  # fmt: skip
        result["copy_state_mse_16"], result["copy_state_mse_64"] = errors["copy_16"], errors["copy_64"]
        result["linear_state_mse_16"], result["linear_state_mse_64"] = errors["linear_16"], errors["linear_64"]
        result["feature_effective_rank"] = ranks["feature_effective_rank"]
    sub_eps = [e[::3] for e in train_eps]
    sub_ts = [ts[::3] for ts in train_ts]
    sparse = _train("odeworld_every_third", {}, {}, size, backbone, sub_eps, sub_ts, folder, seed, progress, lr)
    result.update(interpolation_errors(sparse, test_eps, test_frames))
    result.update(backward_error(worlds["odeworld"], test_eps, frames=test_frames))
    result["rollout64_ms"] = rollout_ms(worlds["odeworld"], backbone.tokens)
    result["run_folder"] = str(folder)
    result["train_config"] = dataclasses.asdict(size_preset(size).train_config(lr=lr))
    return result
