"""The commands of ``odeplan`` other than ``bench``, each importing what it needs when it runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from odeplan.cli.args import table, write_json
from odeplan.exceptions import UsageError


def cmd_collect(args: argparse.Namespace) -> int:
    from sims.core.seeds import read_seeds
    from sims.runs import collect

    if args.seeds_file and args.seed != 0:
        raise UsageError(f"--seeds-file {args.seeds_file} gives the seeds; leave out --seed (got {args.seed})")
    summary = collect(
        args.task,
        args.episodes,
        args.out,
        image_size=args.image_size,
        frame_rate=args.frame_rate,
        seed=args.seed,
        keep_failures=args.keep_failures,
        target_noise=args.target_noise,
        target_noise_after=args.target_noise_after,
        progress=not args.quiet,
        driver=args.driver,
        checkpoint=args.checkpoint,
        mode=args.mode,
        disturbances=args.disturbances,
        takeover=args.takeover,
        latency_ms=args.latency_ms,
        settle_frames=args.settle_frames,
        seeds=read_seeds(args.seeds_file) if args.seeds_file else None,
    )
    print(
        f"{summary['path']}: {summary['episodes']} episodes "
        f"({summary['successes']}/{summary['attempts']} expert successes this run, {summary['diverged']} diverged)"
    )
    write_json(args.json, summary)
    return 0 if summary["episodes"] >= args.episodes else 1


def cmd_seeds(args: argparse.Namespace) -> int:
    from sims.runs import choose_seeds

    seeds = choose_seeds(args.task, args.where, args.first, args.count, args.scan, args.out, not args.quiet)
    print(f"{args.out}: {len(seeds)} seeds of {args.count} asked, looked for from {args.first} on")
    return 0 if len(seeds) == args.count else 1


def cmd_train(args: argparse.Namespace) -> int:
    import numpy as np

    from odeplan.train import train_world_model

    result = train_world_model(
        args.data, args.out, size=args.size, steps=args.steps, lr=args.lr, seed=args.seed, obs=args.obs,
        backbone_dir=args.backbone, jvp=args.jvp, stop_gradient=not args.no_stop_gradient, resume=args.resume,
        progress=not args.quiet, normalise_velocity=args.normalise_velocity, state_keys=args.state_keys,
        velocity_units=args.velocity_units, image_key=args.image_key, std_floor=args.std_floor,
        obs_noise=args.obs_noise, device=args.device, rollout_weight=args.rollout_weight,
        rec_both_sides=args.rec_both_sides, goal=args.goal, goal_keys=args.goal_keys,
    )  # fmt: skip
    if result is None:  # under torchrun only rank 0 evaluates and writes
        return 0
    rows = [[k, v] for k, v in sorted(result.items())]
    unit = "feature MSE" if args.obs == "pixels" else "normalised state MSE"
    print(table(rows, [f"held-out metric ({unit}; PSNR in dB)", "value"]))
    write_json(args.json or str(Path(args.out) / "eval.json"), {k: float(np.float64(v)) for k, v in result.items()})
    return 0


def cmd_train_backbone(args: argparse.Namespace) -> int:
    from odeplan.backbones.conv import ConvConfig
    from odeplan.backbones.train_conv import train_backbone
    from odeplan.data import episode_frames

    size = int(episode_frames(args.data, args.image_key)[0][0].shape[1])
    result = train_backbone(
        args.data, args.out, ConvConfig(image_size=size, channels=args.channels), steps=args.steps, seed=args.seed,
        progress=not args.quiet, image_key=args.image_key,
    )  # fmt: skip
    print(f"{args.out}: held-out reconstruction PSNR {result['ae_psnr']:.2f} dB")
    return 0


def cmd_train_camera(args: argparse.Namespace) -> int:
    from odeplan.backbones.train_camera import train_camera

    if args.shift < 0:
        raise UsageError(f"--shift must be ≥ 0 pixels, got {args.shift}")
    report = train_camera(
        args.teacher, args.data, args.out, object_keys=args.object_keys, periodic=args.periodic, steps=args.steps,
        batch=args.batch, lr=args.lr, seed=args.seed, shift=args.shift, brightness=args.brightness,
        width=args.width, keypoints=args.keypoints, reads_proprio=not args.no_proprio, image_key=args.image_key,
        init=args.init, device=args.device, progress=not args.quiet,
    )  # fmt: skip
    errors = zip(report["object_dims"], report["rms_error"], report["rms_error_copy_first_frame"], strict=True)
    rows = [[d, f"{e:.4f}", f"{c:.4f}"] for d, e, c in errors]
    print(table(rows, ["token dimension", "held-out RMS error (own units)", "holding the first frame"]))
    print(f"{args.out}: a checkpoint folder that plans from camera frames ({report['train_seconds']:.0f} s)")
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    import torch

    from odeplan.backbones.state import StateBackbone
    from odeplan.data import EpisodeReader
    from odeplan.predict import plot_latents, plot_states, predicted_tokens, write_video
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.checkpoint)
    out = Path(args.out)
    reader = EpisodeReader(args.data)
    if not 0 <= args.episode < len(reader):
        raise UsageError(f"episode {args.episode} out of range; the file has {len(reader)}")
    shown = [args.episode] if args.latent_anchors else sorted({*range(min(len(reader), 6)), args.episode})
    episodes = {i: reader.episode(i) for i in shown}  # only those drawn: a camera file is large to encode
    stamps = {i: e.timestamps for i, e in episodes.items()}
    pixels = not isinstance(world.backbone, StateBackbone)
    with torch.inference_mode():
        if pixels:
            tokens = {
                i: world.backbone.encode(torch.from_numpy(e.obs[world.image_key])).numpy() for i, e in episodes.items()
            }
        else:
            tokens = {i: world.backbone.encode(e.obs).numpy() for i, e in episodes.items()}
    states, ts = tokens[args.episode], stamps[args.episode]
    pred, nearest = predicted_tokens(world, states, ts, args.anchor, args.frames, args.fps, args.backward)
    first: Path | None = None
    if pixels and not world.backbone.has_decoder:
        print("this backbone has no pixel decoder (DINOv2): no video of predicted frames, only the latent plot")
    elif pixels:
        with torch.inference_mode():
            decoded = world.backbone.decode(torch.from_numpy(pred)).numpy()
        real = episodes[args.episode].obs[world.image_key][nearest]
        first = write_video(out / ("predict.gif" if args.gif else "predict.mp4"), real, decoded, args.fps)
    else:
        recorded, estimated = states[nearest], None
        teacher = getattr(world.backbone, "state", None)  # a camera model: the true state beside its reading
        if teacher is not None and all(k in episodes[args.episode].obs for k in teacher.keys):
            recorded, estimated = teacher.encode(episodes[args.episode].obs).numpy()[nearest], states[nearest]
        first = plot_states(out / "states.png", world, recorded, pred, args.fps, estimated)
        scene = _predicted_scene_video(reader.env_args, world, episodes[args.episode].obs, pred, nearest, args)
        if scene is not None:
            print(f"wrote {scene}")
    if args.latent_anchors:  # one episode, from several frames (before and after a disturbance)
        second = plot_latents(out / "latents.png", world, [states], [ts], args.latent_anchors)
    else:
        second = plot_latents(out / "latents.png", world, [tokens[i] for i in shown], [stamps[i] for i in shown])
    for written in (first, second):
        if written is not None:
            print(f"wrote {written}")
    return 0


def _predicted_scene_video(
    env_args: dict[str, Any], world: Any, obs: dict[str, Any], pred: Any, nearest: Any, args: argparse.Namespace
) -> Path | None:  # fmt: skip
    """A Panda episode predicted in state space: the recorded camera frames beside the scene
    drawn in the predicted states (arm, gripper, objects and goal), from the same camera."""
    from odeplan.predict import write_video

    task = env_args.get("env_kwargs", {}).get("task") if env_args.get("type") == "odeplan" else None
    groups = world.backbone.groups()
    keys = ("joint_states", "gripper_states", "object_state")
    if task is None or not all(k in groups for k in keys):
        print("no scene video: the file is not a Panda task's, or the model does not predict the arm and objects")
        return None
    import torch

    from sims.panda.state_view import render_states

    decoded = world.backbone.decode(torch.from_numpy(pred))
    key = world.image_key
    size = int(obs[key].shape[1]) if key in obs else 96
    predicted = render_states(task, {k: decoded[:, groups[k]] for k in keys}, size)
    real = obs[key][nearest] if key in obs else render_states(task, {k: obs[k][nearest] for k in keys}, size)
    return write_video(Path(args.out) / ("scene.gif" if args.gif else "scene.mp4"), real, predicted, args.fps)


def cmd_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from odeplan.backbones.state import StateBackbone
    from odeplan.evaluate import (
        backward_error,
        latent_ranks,
        planned_ranks,
        prediction_errors,
        reconstruction_error,
        rollout_ms,
    )
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.checkpoint, args.method, args.step)
    pixels = not isinstance(world.backbone, StateBackbone)
    frames: list[Any] = []
    if pixels:
        from odeplan.backbones.images import pixel_episodes
        from odeplan.data import episode_frames

        _, episodes, stamps = pixel_episodes(args.data, world_backbone_dir(args.checkpoint), image_key=world.image_key)
        if world.backbone.has_decoder:
            frames = episode_frames(args.data, world.image_key)[0]
    else:
        from odeplan.data import EpisodeReader

        eps = list(EpisodeReader(args.data).episodes())
        episodes = [world.tokens(e.obs).numpy() for e in eps]
        stamps = [e.timestamps for e in eps]
    held = len(episodes) if args.all else max(1, len(episodes) // 10)
    test_eps, test_ts = episodes[-held:], stamps[-held:]
    groups = world.backbone.groups() if not pixels else None
    errors = prediction_errors(world, test_eps, test_ts, groups=groups)
    result: dict[str, float] = {
        **{(f"{name}_" if name != "model" else "") + f"mse_{k}": errors[f"{name}_{k}"]
           for k in (16, 64) for name in ("model", "copy", "linear", "goal") if f"{name}_{k}" in errors},
        **{f"past_end_share_{k}": errors[f"past_end_share_{k}"] for k in (16, 64)},
        **{f"mse_{k}/{g}": errors[f"model_{k}/{g}"] for k in (16, 64) for g in (groups or {})
           if f"model_{k}/{g}" in errors},
        "dyn_recon_mse": reconstruction_error(world, test_eps),
        **latent_ranks(world, test_eps),
        **planned_ranks(world, test_eps, test_ts),
        "ms_per_frame": rollout_ms(world, world.model.config.tokens) / 64,
        "episodes": float(held),
    }  # fmt: skip
    if not world.stepwise:
        result.update(backward_error(world, test_eps, test_ts, frames=frames[-held:] if frames else None))
    if frames:
        from odeplan.evaluate import pixel_scores

        result.update(pixel_scores(world, frames[-held:], test_eps, test_ts))
    unit = "feature MSE" if pixels else "normalised state MSE"
    print(table([[k, v] for k, v in result.items()], [f"held-out metric ({unit}; PSNR in dB)", "value"]))
    write_json(args.json, {k: float(np.float64(v)) for k, v in result.items()})
    return 0


def world_backbone_dir(checkpoint_dir: str) -> str:

    config = json.loads((Path(checkpoint_dir) / "config.json").read_text())
    return str(config["backbone"]["directory"])


def cmd_train_idm(args: argparse.Namespace) -> int:
    from odeplan.idm import IDMConfig, IDMTrainConfig
    from odeplan.idm_training import train_idm
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.world)
    config = IDMConfig(
        mode=args.mode, hidden=args.hidden, observation=not args.no_observation, goal=not args.no_goal, step=args.step,
        members=args.members,
        **({"proprio_keys": args.state_keys} if args.state_keys else {}),
    )  # fmt: skip
    train = IDMTrainConfig(steps=args.steps, lr=args.lr, seed=args.seed, obs_noise=args.obs_noise,
                           obs_noise_copies=args.obs_noise_copies, plan_dropout=args.plan_dropout,
                           device=args.device)  # fmt: skip
    result = train_idm(world, args.world, args.data, args.out, config, train, progress=not args.quiet)
    print(table([[k, v] for k, v in result.items()], [f"inverse dynamics ({args.mode})", "value"]))
    write_json(args.json, result)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from sims.runs import run

    fixed = {} if args.latency_ms is None else {"charged_latency_s": args.latency_ms / 1e3}
    summary = run(
        args.task, args.policy, args.episodes, args.seed, args.checkpoint, args.mode, args.video,
        progress=not args.quiet, envs=args.envs, backend=args.backend, gather=args.gather, device=args.device,
        **fixed,
    )  # fmt: skip
    summary["latency"] = "measured" if args.latency_ms is None else f"fixed {args.latency_ms} ms"
    print(table([[k, v] for k, v in summary.items() if not isinstance(v, list | dict)], ["", "value"]))
    write_json(args.json, summary)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from odeplan.export import compare_backends, export_planner

    path = export_planner(args.checkpoint, args.mode, args.out)
    worst = compare_backends(args.checkpoint, args.mode, path, samples=args.check)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB); ONNX Runtime against torch on {args.check} "
          f"random inputs: largest target difference {worst:.2e}")  # fmt: skip
    if worst > 1e-4:
        raise UsageError(f"the exported graph's targets differ from torch's by {worst:.2e} (> 1e-4): not usable")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sims.demo import run_demo

    summary = run_demo(
        args.task, args.episodes, video=args.video, seed=args.seed, checkpoint=args.checkpoint,
        progress=not args.quiet, mode=args.mode,
    )  # fmt: skip
    print(table([[k, v] for k, v in summary.items() if not isinstance(v, list | dict)], ["", "value"]))
    write_json(args.json, summary)
    return 0
