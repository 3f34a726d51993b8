"""The ``odeplan`` command line.

This is the one module of ``odeplan`` that may import ``sims`` and
``controllers``, and it does so inside the commands that need them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from odeplan.exceptions import OdeplanError, UsageError

TASK_CHOICES = ("reach", "push", "pickplace", "drawer")
TASK_HELP = "push, pickplace, reach, drawer, metaworld:<task>-v3 or gym:Pusher-v5"


def _task(text: str) -> str:
    """One of the project's tasks, a Meta-World task (``metaworld:<name>-v3``) or ``gym:Pusher-v5``."""
    if text in TASK_CHOICES:
        return text
    if ":" in text:
        from sims.exceptions import SimError
        from sims.external import check_task

        try:
            return check_task(text)
        except SimError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    raise argparse.ArgumentTypeError(
        f"unknown task {text!r}; expected one of {', '.join(TASK_CHOICES)}, "
        "metaworld:<task>-v3 (e.g. metaworld:push-v3) or gym:Pusher-v5"
    )


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {value}")
    return value


def _image_size(text: str) -> int:
    value = int(text)
    if value != 0 and not 16 <= value <= 1024:
        raise argparse.ArgumentTypeError(f"image size must be 0 (no images) or in [16, 1024], got {value}")
    return value


def _rate(text: str) -> float:
    value = float(text)
    if not 1.0 <= value <= 500.0:
        raise argparse.ArgumentTypeError(f"frame rate must be in [1, 500] Hz, got {value}")
    return value


def write_json(path: str | None, payload: dict[str, Any]) -> None:
    """Write ``payload`` as JSON (atomically: temporary file, then rename)."""
    if not path:
        return
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=float) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")


def table(rows: list[list[Any]], header: list[str]) -> str:
    """A markdown table."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


# --- commands ---------------------------------------------------------------------------


def cmd_collect(args: argparse.Namespace) -> int:
    from sims.collect import collect

    summary = collect(
        args.task,
        args.episodes,
        args.out,
        image_size=args.image_size,
        frame_rate=args.frame_rate,
        seed=args.seed,
        keep_failures=args.keep_failures,
        progress=not args.quiet,
    )
    print(
        f"{summary['path']}: {summary['episodes']} episodes "
        f"({summary['successes']}/{summary['attempts']} expert successes this run)"
    )
    return 0 if summary["episodes"] >= args.episodes else 1


def cmd_bench(args: argparse.Namespace) -> int:
    from sims import bench

    if args.what == "world-model":
        return _bench_world(args)
    if args.what == "suite":
        return _bench_suite(args)
    if args.what == "replan":
        return _bench_replan(args)
    if args.what == "tracker":
        result = bench.bench_tracker(steps=args.steps, repeats=args.repeats, progress=not args.quiet)
        rows = [
            [name, r["median_us"], r["p99_us"], r.get("violations", ""), r.get("tracking_error_rad", "")]
            for name, r in result["backends"].items()
        ]
        print(table(rows, ["backend", "median µs", "p99 µs", "violations", "tracking error rad"]))
        print(
            f"default (osqp direct): unconstrained minimiser taken in {result['unconstrained_fraction']:.0%} of steps"
        )
    elif args.what == "sim":
        result = bench.bench_sim(args.task, seconds=args.seconds, progress=not args.quiet)
        row = [result["task"], result["realtime_factor"], result["realtime_factor_with_expert"], result["render_ms"]]
        print(table([row], ["task", "RTF (env + tracker)", "RTF (with expert IK)", "render ms / 64×64 frame"]))
    else:
        tasks = [args.task] if args.task else list(TASK_CHOICES)
        result = bench.bench_experts(tasks, seeds=args.seeds, progress=not args.quiet)
        rows = [[t, result["success"][t], result["time_to_success_s"][t], result["limit_violations"][t]] for t in tasks]
        print(table(rows, ["task", "success", "time to success s", "limit violations"]))
    write_json(args.json, result)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    import numpy as np

    from odeplan.train import train_world_model

    result = train_world_model(
        args.data, args.out, size=args.size, steps=args.steps, lr=args.lr, seed=args.seed, obs=args.obs,
        backbone_dir=args.backbone, jvp=args.jvp, stop_gradient=not args.no_stop_gradient, resume=args.resume,
        progress=not args.quiet, normalise_velocity=args.normalise_velocity,
    )  # fmt: skip
    if result is None:  # under torchrun only rank 0 evaluates and writes
        return 0
    rows = [[k, v] for k, v in sorted(result.items())]
    unit = "feature MSE" if args.obs == "pixels" else "normalised state MSE"
    print(table(rows, [f"held-out metric ({unit}; PSNR in dB)", "value"]))
    write_json(args.json or str(Path(args.out) / "eval.json"), {k: float(np.float64(v)) for k, v in result.items()})
    return 0


def _bench_suite(args: argparse.Namespace) -> int:
    from sims.suite import bench_suite

    root = args.out or f"runs/{args.suite}"
    result = bench_suite(
        args.suite, args.tasks, root, episodes=args.episodes, mode=args.mode, prepare_size=args.prepare,
        demos=args.demos, lr=args.lr or 1e-3, progress=not args.quiet, multitask=args.multitask,
    )  # fmt: skip
    cols = ["planner", "bc", "expert"] + (["planner_multitask", "bc_multitask"] if args.multitask else [])
    rows = [[task, *(r[c] for c in cols), r["replan_ms_p50"]] for task, r in result["tasks"].items()]
    rows.append(["mean", *(result["mean"][c] for c in cols), ""])
    names = {"planner": f"planner ({args.mode})", "bc": "behaviour cloning", "planner_multitask": "planner, multi-task",
             "bc_multitask": "behaviour cloning, multi-task", "expert": "expert"}  # fmt: skip
    print(table(rows, ["task", *(names[c] for c in cols), "planner replan ms p50"]))
    returns = [[task, *(r.get(f"{c}_return", "") for c in ("planner", "bc", "expert"))]
               for task, r in result["tasks"].items() if "expert_return" in r]  # fmt: skip
    if returns:
        print(table(returns, ["task", "planner return", "behaviour cloning return", "expert return"]))
    write_json(args.json, result)
    return 0


def _bench_replan(args: argparse.Namespace) -> int:
    from odeplan.bench_replan import bench_replan
    from sims.closed_loop import run

    quick = args.size == "ci"
    result = bench_replan(
        latents=(64,) if quick else (32, 64, 128), solver_steps=(1, 2) if quick else (1, 2, 5),
        repeats=10 if quick else 50, progress=not args.quiet,
    )  # fmt: skip
    rows = [
        [r["obs"], r["latent_dim"], r["solver_steps"], r["batch"], r["encode_ms_p50"], r["integrate_ms_p50"],
         r["decode_ms_p50"], r["inverse_dynamics_ms_p50"], r["replan_ms_p50"], r["replan_ms_p99"],
         r["replans_per_s"], r["discrete_replan_ms_p50"], r["discrete_over_ode"]]
        for r in result["rows"]
    ]  # fmt: skip
    print(table(rows, ["obs", "latent", "RK4 steps", "batch", "encode ms", "integrate ms", "decode ms", "IDM ms",
                       "replan p50 ms", "p99 ms", "replans/s", "discrete p50 ms", "discrete/ODE"]))  # fmt: skip
    import torch

    torch.set_num_threads(1)
    loop = run(args.task or "push", "planner", episodes=2 if quick else 5, checkpoint=args.checkpoint,
               progress=not args.quiet)  # fmt: skip
    result["realtime_factor"] = loop["realtime_factor"]
    result["closed_loop"] = {k: v for k, v in loop.items() if k != "episodes_detail"}
    print(f"closed loop ({loop['obs']} planner, {loop['task']}): real-time factor {loop['realtime_factor']:.2f}, "
          f"replan p50 {loop['replan_ms_p50']:.2f} ms, missed deadlines {loop['missed_deadlines']}")  # fmt: skip
    write_json(args.json, result)
    return 0


def _bench_world(args: argparse.Namespace) -> int:
    from odeplan.bench_world import VARIANTS, bench_world_model

    data = args.data
    if args.backbone and data is None:
        raise UsageError("bench world-model --backbone needs --data: the frames the backbone encodes")
    if data is None:  # collect Push demonstrations first
        from sims.collect import collect

        episodes = {"ci": 40, "default": 100}[args.size]
        data = str(Path(args.out or "runs/bench_world") / "push_state.hdf5")
        collect("push", episodes, data, image_size=0, progress=not args.quiet)
    result = bench_world_model(
        data, args.size, out=args.out, progress=not args.quiet, lr=args.lr or 1e-4, backbone_dir=args.backbone
    )
    pixels = result["odeworld"]["psnr_16"] is not None
    cols = ["state_mse_16", "state_mse_64", "dyn_recon_mse", "effective_rank", "latent_dim"]
    cols += ["psnr_16", "psnr_64", "ssim_64", "dyn_recon_psnr"] if pixels else []
    rows = [[name, *(result[name][c] for c in cols)] for name in VARIANTS]
    blank = [""] * (len(cols) - 2)
    copy_psnr = [result["copy_psnr_16"], result["copy_psnr_64"], "", ""] if pixels else []
    rows.append(["copy first frame", result["copy_state_mse_16"], result["copy_state_mse_64"], *blank[:3], *copy_psnr])
    rows.append(["linear extrapolation", result["linear_state_mse_16"], result["linear_state_mse_64"], *blank])
    unit = "feature" if result["obs"] != "state" else "state"
    print(table(rows, ["model", *(c.replace("state_mse", f"{unit} MSE").replace("_", " ") for c in cols)]))
    extra = ["interp_mse", "linear_interp_mse", "backward_16", "backward_copy_16", "rollout64_ms"]
    extra += (
        ["ae_psnr", "interp_psnr", "linear_interp_psnr", "backward_psnr_16", "backward_copy_psnr_16"] if pixels else []
    )
    print(table([[k, result[k]] for k in [*extra, "feature_effective_rank"]], ["", "value"]))
    write_json(args.json, result)
    return 0


def cmd_train_backbone(args: argparse.Namespace) -> int:
    from odeplan.backbones.conv import ConvConfig
    from odeplan.backbones.images import episode_frames
    from odeplan.backbones.train_conv import train_backbone

    size = int(episode_frames(args.data)[0][0].shape[1])
    result = train_backbone(
        args.data, args.out, ConvConfig(image_size=size, channels=args.channels), steps=args.steps, seed=args.seed,
        progress=not args.quiet,
    )  # fmt: skip
    print(f"{args.out}: held-out reconstruction PSNR {result['ae_psnr']:.2f} dB")
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    import torch

    from odeplan.backbones.state import StateBackbone
    from odeplan.data import EpisodeReader
    from odeplan.predict import plot_latents, plot_states, predicted_tokens, write_video
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.checkpoint)
    out = Path(args.out)
    episodes = list(EpisodeReader(args.data).episodes())
    if not 0 <= args.episode < len(episodes):
        raise UsageError(f"episode {args.episode} out of range; the file has {len(episodes)}")
    stamps = [e.timestamps for e in episodes]
    pixels = not isinstance(world.backbone, StateBackbone)
    with torch.inference_mode():
        if pixels:
            tokens = [world.backbone.encode(torch.from_numpy(e.obs["agentview_rgb"])).numpy() for e in episodes]
        else:
            tokens = [world.backbone.encode(e.obs).numpy() for e in episodes]
    states, ts = tokens[args.episode], stamps[args.episode]
    pred, nearest = predicted_tokens(world, states, ts, args.anchor, args.frames, args.fps, args.backward)
    first: Path | None = None
    if pixels and not world.backbone.has_decoder:
        print("this backbone has no pixel decoder (DINOv2): no video of predicted frames, only the latent plot")
    elif pixels:
        with torch.inference_mode():
            decoded = world.backbone.decode(torch.from_numpy(pred)).numpy()
        real = episodes[args.episode].obs["agentview_rgb"][nearest]
        first = write_video(out / ("predict.gif" if args.gif else "predict.mp4"), real, decoded, args.fps)
    else:
        first = plot_states(out / "states.png", world, states[nearest], pred, args.fps)
    shown = range(min(len(tokens), 6))
    second = plot_latents(out / "latents.png", world, [tokens[i] for i in shown], [stamps[i] for i in shown])
    for written in (first, second):
        if written is not None:
            print(f"wrote {written}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    import numpy as np

    from odeplan.backbones.state import StateBackbone
    from odeplan.evaluate import backward_error, latent_ranks, prediction_errors, reconstruction_error, rollout_ms
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.checkpoint, args.method, args.step)
    pixels = not isinstance(world.backbone, StateBackbone)
    frames: list[Any] = []
    if pixels:
        from odeplan.backbones.images import episode_frames, pixel_episodes

        _, episodes, stamps = pixel_episodes(args.data, world_backbone_dir(args.checkpoint))
        if world.backbone.has_decoder:
            frames = episode_frames(args.data)[0]
    else:
        from odeplan.data import EpisodeReader

        eps = list(EpisodeReader(args.data).episodes())
        episodes = [world.tokens(e.obs).numpy() for e in eps]
        stamps = [e.timestamps for e in eps]
    held = len(episodes) if args.all else max(1, len(episodes) // 10)
    test_eps, test_ts = episodes[-held:], stamps[-held:]
    errors = prediction_errors(world, test_eps, test_ts)
    result: dict[str, float] = {
        "mse_16": errors["model_16"], "mse_64": errors["model_64"],
        "copy_mse_16": errors["copy_16"], "copy_mse_64": errors["copy_64"],
        "linear_mse_16": errors["linear_16"], "linear_mse_64": errors["linear_64"],
        "dyn_recon_mse": reconstruction_error(world, test_eps),
        **latent_ranks(world, test_eps),
        "ms_per_frame": rollout_ms(world, world.model.config.tokens) / 64,
        "episodes": float(held),
    }  # fmt: skip
    if world.objective != "discrete":
        result.update(backward_error(world, test_eps, frames=frames[-held:] if frames else None))
    if frames:
        from odeplan.evaluate import pixel_scores

        result.update(pixel_scores(world, frames[-held:], test_eps, test_ts))
    unit = "feature MSE" if pixels else "normalised state MSE"
    print(table([[k, v] for k, v in result.items()], [f"held-out metric ({unit}; PSNR in dB)", "value"]))
    write_json(args.json, {k: float(np.float64(v)) for k, v in result.items()})
    return 0


def world_backbone_dir(checkpoint_dir: str) -> str:
    import json

    config = json.loads((Path(checkpoint_dir) / "config.json").read_text())
    return str(config["backbone"]["directory"])


def cmd_train_idm(args: argparse.Namespace) -> int:
    from odeplan.idm import IDMConfig, IDMTrainConfig, train_idm
    from odeplan.world import ODEWorld

    world = ODEWorld.load(args.world)
    config = IDMConfig(
        mode=args.mode, hidden=args.hidden, observation=not args.no_observation, goal=not args.no_goal, step=args.step
    )
    train = IDMTrainConfig(steps=args.steps, lr=args.lr, seed=args.seed)
    result = train_idm(world, args.world, args.data, args.out, config, train, progress=not args.quiet)
    print(table([[k, v] for k, v in result.items()], [f"inverse dynamics ({args.mode})", "value"]))
    write_json(args.json, result)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from sims.closed_loop import run

    summary = run(
        args.task, args.policy, args.episodes, args.seed, args.checkpoint, args.mode, args.video,
        progress=not args.quiet,
    )  # fmt: skip
    print(table([[k, v] for k, v in summary.items() if not isinstance(v, list | dict)], ["", "value"]))
    write_json(args.json, summary)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="odeplan", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="record scripted-expert demonstrations to HDF5")
    p.add_argument("--task", type=_task, default="push", help=TASK_HELP)
    p.add_argument("--episodes", type=_positive_int, default=200, help="episodes the file should hold")
    p.add_argument("--out", required=True, help="HDF5 file (resumed if it exists)")
    p.add_argument("--image-size", type=_image_size, default=64)
    p.add_argument("--frame-rate", type=_rate, default=20.0, help="[Hz]")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--keep-failures", action="store_true", help="also keep episodes the expert failed")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("bench", help="benchmarks: tracker, sim, experts, world-model, replan, suite")
    p.add_argument("what", choices=("tracker", "sim", "experts", "world-model", "replan", "suite"))
    p.add_argument("--task", choices=TASK_CHOICES, default=None, help="sim: the task (push); experts: one task")
    p.add_argument("--steps", type=_positive_int, default=2000, help="tracker: control steps per repeat")
    p.add_argument("--repeats", type=_positive_int, default=3, help="tracker: repeats")
    p.add_argument("--seconds", type=float, default=20.0, help="sim: simulated seconds")
    p.add_argument("--seeds", type=_positive_int, default=100, help="experts: seeds per task")
    p.add_argument("--size", choices=("ci", "default"), default="ci", help="world-model: training budget; replan: grid")
    p.add_argument("--checkpoint", default=None, help="replan: checkpoint of the closed-loop figure (default: shipped)")
    p.add_argument("--data", default=None, help="world-model: demonstrations (default: collect Push)")
    p.add_argument("--backbone", default=None, help="world-model: an image backbone folder (pixels; needs --data)")
    p.add_argument("--lr", type=_positive_float, default=None, help="world-model (1e-4), suite (1e-3): peak lr")
    p.add_argument("--out", default=None, help="world-model: run folder; suite: the folder of per-task checkpoints")
    p.add_argument(
        "--suite",
        choices=("metaworld", "gym"),
        default="metaworld",
        help="the benchmark: metaworld (six tasks) or gym (Pusher-v5)",
    )
    p.add_argument("--tasks", default=None, help="suite: comma-separated tasks (default: all the suite's)")
    p.add_argument("--episodes", type=_positive_int, default=50, help="suite: closed-loop episodes per policy")
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default="velocity", help="suite: head")
    p.add_argument(
        "--prepare",
        choices=("ci", "default"),
        default=None,
        help="suite: make missing checkpoints (collect, train, train-idm) at this size",
    )
    p.add_argument("--demos", type=_positive_int, default=200, help="suite --prepare: demonstrations per task")
    p.add_argument("--multitask", action="store_true", help="suite: also one model trained on all the tasks")
    p.add_argument("--json", default=None, help="write the figures as JSON")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("train", help="train ODEWorld (PT-Flow) on demonstrations")
    p.add_argument("--data", required=True, help="HDF5 demonstrations")
    p.add_argument("--out", required=True, help="run folder: checkpoint/, log.csv, eval.json")
    p.add_argument("--obs", choices=("state", "pixels"), default="state")
    p.add_argument(
        "--backbone",
        default=None,
        help="pixels: the image backbone, a folder from odeplan train-backbone or a saved DINOv2 model",
    )
    p.add_argument("--size", choices=("ci", "default"), default="default")
    p.add_argument("--steps", type=_positive_int, default=None, help="override the size's step count")
    p.add_argument("--lr", type=_positive_float, default=1e-4, help="peak learning rate of AdamW")
    p.add_argument("--jvp", choices=("autograd", "finite_difference"), default="autograd")
    p.add_argument("--no-stop-gradient", action="store_true")
    p.add_argument("--normalise-velocity", action="store_true", help="velocity loss divided by the target's scale")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint")
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("predict", help="video / plots of a trained model's predictions for one episode")
    p.add_argument("--checkpoint", required=True, help="a run's checkpoint folder")
    p.add_argument("--data", required=True, help="HDF5 demonstrations")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--anchor", type=int, default=0, help="frame predicted from")
    p.add_argument("--frames", type=_positive_int, default=64, help="frames to predict")
    p.add_argument("--fps", type=_rate, default=20.0, help="prediction rate [Hz] (any; not only the recorded)")
    p.add_argument("--backward", action="store_true", help="predict backward in time from the anchor")
    p.add_argument("--gif", action="store_true", help="a gif instead of an mp4")
    p.add_argument("--out", default="runs/predict")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("train-backbone", help="train the convolutional image backbone on episode frames")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="backbone checkpoint folder")
    p.add_argument("--steps", type=_positive_int, default=3000)
    p.add_argument("--channels", type=_positive_int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train_backbone)

    p = sub.add_parser("eval", help="score a trained world model on held-out episodes (markdown table, JSON)")
    p.add_argument("--checkpoint", required=True, help="a run's checkpoint folder")
    p.add_argument("--data", required=True, help="HDF5 demonstrations; the last tenth is held out")
    p.add_argument("--all", action="store_true", help="score every episode of the file (a file not trained on)")
    p.add_argument("--method", choices=("euler", "midpoint", "rk4", "dopri5"), default="rk4")
    p.add_argument("--step", type=_positive_float, default=0.05, help="solver step in τ")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train-idm", help="train the inverse-dynamics head (or the BC baseline) on a world model")
    p.add_argument("--world", required=True, help="the world model's checkpoint folder (kept frozen)")
    p.add_argument("--data", required=True, help="HDF5 demonstrations with goals")
    p.add_argument("--out", required=True, help="run folder: checkpoint/, log.csv")
    p.add_argument("--mode", choices=("sequential", "single", "velocity", "bc"), default="sequential")
    p.add_argument("--steps", type=_positive_int, default=4000)
    p.add_argument("--hidden", type=_positive_int, default=256)
    p.add_argument("--no-observation", action="store_true", help="the head sees the plan, not s_t")
    p.add_argument("--no-goal", action="store_true", help="the head sees the plan without the goal's tokens")
    p.add_argument("--step", type=_positive_float, default=0.125, help="the planning ODE solver's step in τ")
    p.add_argument("--lr", type=_positive_float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train_idm)

    p = sub.add_parser("run", help="closed-loop episodes: planner, baselines or the expert, with figures")
    p.add_argument("--task", type=_task, default="push", help=TASK_HELP)
    p.add_argument("--policy", choices=("planner", "bc", "expert", "open-loop"), default="planner")
    p.add_argument("--episodes", type=_positive_int, default=50)
    p.add_argument("--seed", type=int, default=1000, help="seed of the first episode (demonstrations use 0…)")
    p.add_argument("--checkpoint", default=None, help="folder with world/, idm-<mode>/, bc/ (default: shipped)")
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default="sequential")
    p.add_argument("--video", default=None, help="mp4: camera beside the current plan")
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="closed-loop episodes on the default task, with a video and a JSON summary")
    p.add_argument("--task", choices=TASK_CHOICES, default="push")
    p.add_argument("--episodes", type=_positive_int, default=3)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--checkpoint", default=None, help="folder with world/ and idm-<mode>/ (default: shipped)")
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default="velocity")
    p.add_argument("--video", default="runs/demo.mp4")
    p.add_argument("--json", default="runs/demo.json")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "what", None) == "sim" and args.task is None:
        args.task = "push"
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted; finished work was kept", file=sys.stderr)
        return 130
    except (OdeplanError, UsageError, ValueError, KeyError, OSError) as err:
        print(f"odeplan {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
