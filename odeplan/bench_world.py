"""``odeplan bench world-model``: ODEWorld and the paper's baselines, same data and budget.

Every model is trained with the same configuration and steps on the same episodes.
The file's episodes are split in order: the first 80 % train, the next tenth
validates (choices of loss balance, schedules and sizes are made there), the last
tenth is the test set the reported figures come from. Every model is trained once per
training seed, and every figure is given as the mean over seeds with its spread.

- ``odeworld``: PT-Flow (first-order supervision, decoupled, stop-gradient);
- ``discrete``: the paper's next-step predictor z_{t+1} = p_θ(z_t; c), without the
  s_0 decoupling, matched JEPA-style to the encoding of the next frame;
- ``discrete_residual``: a stronger next-step predictor, decoupled, conditioned on z_0
  and residual (z_{t+1} = z_t + p_θ(z_t; z_0, c));
- ``no_decoupling``: PT-Flow with f_dyn and g_dyn not conditioned on s_0;
- ``consistency``: the paper's consistency loss, in place of L_rec and L_v: the state
  decoded after integrating v over k ∈ 1…4 frames, matched to the recorded one;
- ``consistency_latent``: the integrated latent matched to the encoding 4 frames ahead,
  plus L_rec;
- ``no_stopgrad``: PT-Flow without the stop-gradient on its target.

Besides, a PT-Flow model trained on every third frame is scored on the skipped frames
against linear interpolation given the same two frames (any temporal resolution).
Scores count only frames the episodes have (``odeplan.evaluate``); the goal-copy
baseline stands beside copying and linear extrapolation. State observations are scored
in the normalised state space (mean and std of the training episodes only), overall and
per observation key. With an image backbone
(``--backbone DIR``) the MSE figures are in its feature space, and, where the backbone
has a pixel decoder (the convolutional one), every prediction is also decoded and
scored in PSNR and SSIM against the recorded frames.

Each trained model keeps its folder (``<out>/<variant>-s<seed>/``) and its scores
(``scores.json``): a rerun of the same command skips what is done and resumes a model
cut off mid-training, and processes given different ``--train-seeds`` can share one
``--out`` and be gathered by a last run with all of them: a model being trained by another
process is waited for, never trained twice (``odeplan.run_claim``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from odeplan.evaluate import (
    backward_error,
    drift_profile,
    interpolation_errors,
    latent_ranks,
    pixel_scores,
    planned_ranks,
    prediction_errors,
    reconstruction_error,
    rollout_ms,
)
from odeplan.exceptions import UsageError
from odeplan.ptflow import LossConfig, sg_derivative
from odeplan.run_claim import claim, release
from odeplan.train import Trainer, sampler_for, size_preset, state_episodes
from odeplan.world import ODEWorld

VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "odeworld": ({}, {}),
    "discrete": ({"decoupled": False}, {"objective": "discrete"}),
    "discrete_residual": ({}, {"objective": "discrete_residual"}),
    "no_decoupling": ({"decoupled": False}, {}),
    "consistency": ({}, {"objective": "consistency", "ahead": 4}),
    "consistency_latent": ({}, {"objective": "consistency_latent", "ahead": 4}),
    "no_stopgrad": ({}, {"stop_gradient": False}),
}
EVERY_THIRD = "odeworld_every_third"
# PT-Flow with one training change each, measured on the validation episodes (by --variants);
# "odeworld_tau_units" is the balance before frame units became the default (L_v in dz/dτ)
CHOICES: dict[str, tuple[dict[str, Any], dict[str, Any], dict[str, Any]]] = {
    "odeworld_tau_units": ({}, {"velocity_units": "tau"}, {}),
    "odeworld_tau_units_inside": ({}, {"velocity_units": "tau"}, {"inside_share": 0.8}),
    "odeworld_tau_units_lambda_v_0.01": ({}, {"velocity_units": "tau", "velocity_weight": 0.01}, {}),
    "odeworld_tau_units_lambda_v_0.1": ({}, {"velocity_units": "tau", "velocity_weight": 0.1}, {}),
    "odeworld_inside": ({}, {}, {"inside_share": 0.8}),
    "odeworld_rollout": ({}, {"rollout_weight": 1.0}, {}),
    "odeworld_rollout_8": ({}, {"rollout_weight": 1.0, "ahead": 8}, {}),
    # the decoupling ablation again with the rollout term on both sides
    "no_decoupling_rollout": ({"decoupled": False}, {"rollout_weight": 1.0}, {}),
    "odeworld_rec_both_sides": ({}, {"rec_both_sides": True}, {}),  # L_rec before s_0 too (backward)
}
SPLITS = ("validation", "test")


@dataclasses.dataclass(frozen=True)
class Split:
    """Episodes (tokens) and timestamps of one split, with the recorded frames for pixels."""

    episodes: list[np.ndarray]
    stamps: list[np.ndarray]
    frames: list[np.ndarray] | None = None


def split_cuts(n: int) -> dict[str, slice]:
    """The three splits of ``n`` episodes in file order: train 80 %, validation and test a tenth each."""
    if n < 3:
        raise UsageError(f"bench world-model needs at least 3 episodes (train, validation, test), got {n}")
    held = max(1, n // 10)
    return {"train": slice(0, n - 2 * held), "validation": slice(n - 2 * held, n - held), "test": slice(n - held, n)}


def split_episodes(
    episodes: list[np.ndarray], stamps: list[np.ndarray], frames: list[np.ndarray] | None = None
) -> dict[str, Split]:
    """train (the first 80 %), validation (the next tenth) and test (the last tenth), in file order."""
    cuts = split_cuts(len(episodes))
    return {name: Split(episodes[c], stamps[c], frames[c] if frames is not None else None) for name, c in cuts.items()}


def train_variant(
    folder: Path, model_kw: dict[str, Any], loss_kw: dict[str, Any], size: str, backbone: Any, train: Split,
    seed: int, lr: float, progress: bool, inside_share: float = 0.0,
) -> ODEWorld:  # fmt: skip
    """Train one model in ``folder`` (resuming a checkpoint cut off mid-training), and load it."""
    preset = size_preset(size)
    config = preset.train_config(seed=seed, lr=lr, inside_share=inside_share)
    sampler = sampler_for(config, train.episodes, train.stamps)
    model = preset.model_config(backbone.tokens, frame_tau=sampler.frame_tau[0], **model_kw)
    trainer = Trainer(model, LossConfig(**loss_kw), config, backbone, sampler, folder)
    done = folder / "checkpoint" / "config.json"
    if done.exists():
        trainer.resume(folder / "checkpoint")
    if trainer.step < config.steps:
        trainer.run(progress=progress)
    return ODEWorld.load(folder / "checkpoint")


def check_same_loss(run: Path, loss: LossConfig) -> None:
    """Refuse a model folder trained with another loss than its variant's today (a default
    changed since, say): its scores would stand under the wrong name."""
    saved_file = run / "checkpoint" / "config.json"
    if not saved_file.exists():
        return
    saved = json.loads(saved_file.read_text()).get("loss", {})
    saved.setdefault("rollout_weight", 0.0)  # folders from before the term existed trained without it
    differ = {k: (saved[k], v) for k, v in dataclasses.asdict(loss).items() if k in saved and saved[k] != v}
    if differ:
        raise UsageError(
            f"{run} was trained with another loss than {run.name.rsplit('-s', 1)[0]!r} has now "
            f"(saved, now: {differ}); move it away or give another --out"
        )


def training_summary(log: Path) -> dict[str, float]:
    """From ``log.csv``: the loss terms and the encoder's gradient from each over the last
    tenth of training, and E‖ż‖²/Var(z) at the end and at its largest."""
    with log.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit()]
    if not rows:
        return {}
    tail = rows[-max(1, len(rows) // 10) :]

    def mean(key: str, among: list[dict[str, str]]) -> float | None:
        values = [float(r[key]) for r in among if r.get(key) not in (None, "")]
        return float(np.mean(values)) if values else None

    out = {f"final_{k}": mean(k, tail) for k in ("rec", "velocity", "grad_rec_encoder", "grad_velocity_encoder")}
    ratio = [float(r["zdot_over_zvar"]) for r in rows if r.get("zdot_over_zvar")]
    out.update(zdot_over_zvar_final=mean("zdot_over_zvar", tail), zdot_over_zvar_max=max(ratio) if ratio else None)
    return {k: v for k, v in out.items() if v is not None}


def score_world(world: ODEWorld, split: Split, backbone: Any, sparse: bool = False) -> dict[str, float]:
    """Every held-out figure of one model on one split (for the every-third-frame model:
    the interpolation test only)."""
    groups = backbone.groups() if hasattr(backbone, "groups") else None
    if sparse:
        return interpolation_errors(world, split.episodes, split.frames, groups=groups)
    scores = prediction_errors(world, split.episodes, split.stamps, groups=groups)
    scores["dyn_recon_mse"] = reconstruction_error(world, split.episodes)
    scores.update(drift_profile(world, split.episodes, split.stamps))
    scores.update(latent_ranks(world, split.episodes))
    scores.update(planned_ranks(world, split.episodes, split.stamps))
    if not world.stepwise:
        scores.update(backward_error(world, split.episodes, split.stamps, frames=split.frames))
    if split.frames is not None:
        scores.update(pixel_scores(world, split.frames, split.episodes, split.stamps))
    return scores


def target_shares(episodes: list[np.ndarray], stamps: list[np.ndarray], backbone: Any) -> dict[str, float]:
    """Each observation key's share of E‖ṡ‖² in the training targets (token units per τ),
    and the RMS of ṡ per key: which dimensions the velocity loss mostly answers to."""
    groups = backbone.groups() if hasattr(backbone, "groups") else {}
    if not groups:
        return {}
    horizon = size_preset("ci").train_config().horizon_s
    sq = []
    for states, ts in zip(episodes, stamps, strict=True):
        frame_tau = float(np.median(np.diff(ts))) / horizon
        sq.append((sg_derivative(states, np.arange(states.shape[0])) / frame_tau) ** 2)
    power = np.concatenate(sq).mean(axis=(0, 1))  # per feature
    total = float(power.sum())
    out = {f"share/{k}": float(power[d].sum() / total) for k, d in groups.items()}
    out.update({f"rms/{k}": float(np.sqrt(power[d].mean())) for k, d in groups.items()})
    return out


def spread(values: Sequence[float]) -> dict[str, Any]:
    """mean, std (over seeds, ddof 0), min, max and the values themselves; a seed whose
    prediction diverged (inf) makes the mean and std inf."""
    v = np.asarray(values, dtype=np.float64)
    std = float(v.std()) if np.isfinite(v).all() else float("inf")
    return {"mean": float(v.mean()), "std": std, "min": float(v.min()), "max": float(v.max()),
            "values": v.tolist()}  # fmt: skip


def bench_world_model(data: str | Path, size: str = "ci", out: str | Path | None = None,
                      seeds: Sequence[int] = (0, 1, 2), progress: bool = True, lr: float = 1e-4,
                      backbone_dir: str | Path | None = None, std_floor: float | None = None,
                      limit: int | None = None, variants: Sequence[str] | None = None,
                      inside_share: float = 0.0, rescore: bool = False) -> dict[str, Any]:  # fmt: skip
    """Train and score every variant (or the named ``variants``) once per seed on state
    observations, or on the tokens of the image backbone in ``backbone_dir``; returns the
    JSON of ``odeplan bench world-model``. ``limit``: use the file's first episodes only.
    ``rescore``: score the models already trained in ``out`` again (after a change of the
    scoring), keeping their previous scores as ``scores.previous.json``; models not yet
    scored are trained as usual."""
    names = list(variants) if variants else [*VARIANTS, EVERY_THIRD]
    known = [*VARIANTS, EVERY_THIRD, *CHOICES]
    unknown = [n for n in names if n not in known]
    if unknown or not seeds:
        raise UsageError(f"variants must be among {known} and seeds not empty, got {unknown}")
    backbone: Any
    frames: list[np.ndarray] | None = None
    if backbone_dir is None:
        from odeplan.backbones.state import STD_FLOOR

        # recorded in the summary: the floor these scores used
        std_floor = STD_FLOOR if std_floor is None else std_floor
        backbone, episodes, stamps, _ = state_episodes(data, std_floor=std_floor, limit=limit,
                                                       fit_first=lambda n: split_cuts(n)["train"].stop)  # fmt: skip
    else:
        from odeplan.backbones.images import image_training_set

        backbone, episodes, stamps, frames = image_training_set(data, backbone_dir, progress)
    if limit:
        episodes, stamps, frames = episodes[:limit], stamps[:limit], frames[:limit] if frames is not None else None
    splits = split_episodes(episodes, stamps, frames)
    folder = Path(out) if out else Path(tempfile.mkdtemp(prefix="odeplan-bench-"))
    obs = "state" if backbone_dir is None else f"pixels ({backbone.kind})"
    runs: dict[str, dict[int, dict[str, Any]]] = {}
    last: dict[str, ODEWorld] = {}
    for seed in seeds:
        for name in names:
            run = folder / f"{name}-s{seed}"
            scored = run / "scores.json"
            model_kw, loss_kw, train_kw = CHOICES[name] if name in CHOICES else (*VARIANTS.get(name, ({}, {})), {})
            check_same_loss(run, LossConfig(**loss_kw))
            if scored.exists() and rescore:
                kept = run / "scores.previous.json"
                if not kept.exists():  # the first scores stay; a second rescore replaces only the newest
                    scored.replace(kept)
                else:
                    scored.unlink()
            if scored.exists() or not claim(run, scored):  # done, here or by another process sharing --out
                runs.setdefault(name, {})[seed] = json.loads(scored.read_text())
                continue
            try:
                if name == EVERY_THIRD:
                    train = splits["train"]
                    sub = Split([e[::3] for e in train.episodes], [ts[::3] for ts in train.stamps])
                    world = train_variant(run, {}, {}, size, backbone, sub, seed, lr, progress, inside_share)
                else:
                    share = train_kw.get("inside_share", inside_share)
                    world = train_variant(run, model_kw, loss_kw, size, backbone, splits["train"], seed, lr,
                                          progress, share)  # fmt: skip
                result = {s: score_world(world, splits[s], backbone, name == EVERY_THIRD) for s in SPLITS}
                result["training"] = training_summary(run / "log.csv")
                scored.write_text(json.dumps(result, indent=1))
            finally:
                release(run)
            runs.setdefault(name, {})[seed] = result
            last[name] = world
    summary: dict[str, Any] = {
        "size": size, "obs": obs, "lr": lr, "seeds": list(seeds), "data": str(data),
        "episodes": {k: len(v.episodes) for k, v in splits.items()},
        "std_floor": std_floor, "inside_share": inside_share,
    }  # fmt: skip
    for split in SPLITS:
        summary[split] = {}
        for name, by_seed in runs.items():
            per = [by_seed[s][split] for s in seeds if s in by_seed]
            keys = sorted(set().union(*(p.keys() for p in per)))
            summary[split][name] = {k: spread([p[k] for p in per if k in p]) for k in keys}
    summary["training"] = {
        name: {k: spread([by_seed[s]["training"][k] for s in seeds if k in by_seed[s]["training"]])
               for k in by_seed[seeds[0]]["training"]}
        for name, by_seed in runs.items() if seeds[0] in by_seed and by_seed[seeds[0]].get("training")
    }  # fmt: skip
    if "odeworld" in last:
        summary["rollout64_ms"] = rollout_ms(last["odeworld"], backbone.tokens)
    train = splits["train"]
    summary["velocity_target_share"] = target_shares(train.episodes, train.stamps, backbone)
    summary["targets"] = targets(summary["test"])
    summary["run_folder"] = str(folder)
    summary["train_config"] = dataclasses.asdict(size_preset(size).train_config(lr=lr, inside_share=inside_share))
    return summary


def _beats(scores: dict[str, Any], better: str, worse: str, key: str, worse_key: str | None = None) -> dict[str, Any]:
    """Whether ``better``'s ``key`` lies below ``worse``'s beyond the seeds' spread: its
    largest value under the other's smallest (a baseline without seeds has one value)."""
    a = scores.get(better, {}).get(key)
    b = scores.get(worse, {}).get(worse_key or key)
    if a is None or b is None:
        return {"better": better, "worse": worse, "metric": key, "passed": None}
    return {"better": better, "worse": worse, "metric": key, "better_mean": a["mean"], "better_std": a["std"],
            "worse_mean": b["mean"], "worse_std": b["std"], "passed": bool(a["max"] < b["min"])}  # fmt: skip


def targets(test: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's orderings on the test episodes, each passed or failed."""
    base = test.get("odeworld", {})
    baselines = {
        name: {k.replace(f"{name}_", "model_", 1): v for k, v in base.items() if k.startswith(f"{name}_")}
        for name in ("copy", "goal", "linear")
    }
    scores = {**test, **{f"{n} baseline": b for n, b in baselines.items()}}
    checks = []
    for rival in ("discrete", "consistency", "discrete_residual", "consistency_latent"):
        checks += [_beats(scores, "odeworld", rival, f"model_{k}") for k in (16, 64)]
    checks.append(_beats(scores, "odeworld", "goal baseline", "model_64"))
    checks += [_beats(scores, "odeworld", "no_decoupling", f"model_{k}") for k in (16, 64)]
    sparse = test.get(EVERY_THIRD, {})
    if sparse:
        scores["linear interpolation"] = {"interp_mse": sparse.get("linear_interp_mse")}
        checks.append(_beats(scores, EVERY_THIRD, "linear interpolation", "interp_mse"))
        # the model's paths pinned to both observed frames (``interpolation_errors``)
        checks.append(_beats(scores, EVERY_THIRD, "linear interpolation", "interp_bridge_mse", "interp_mse"))
    for choice in (name for name in CHOICES if name in test):  # a training change against today's default
        checks += [_beats(scores, choice, "odeworld", f"model_{k}") for k in (16, 64)]
        checks += [_beats(scores, choice, "consistency_latent", f"model_{k}") for k in (16, 64)]
    if "backward_16" in base:
        scores["copy (backward)"] = {"backward_16": base["backward_copy_16"]}
        checks.append(_beats(scores, "odeworld", "copy (backward)", "backward_16"))
    return checks
