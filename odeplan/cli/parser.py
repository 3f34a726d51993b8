"""The ``odeplan`` argument parser and its entry point."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from odeplan.cli.args import (
    BACKENDS,
    DEVICE_HELP,
    DEVICES,
    GATHER,
    GATHER_HELP,
    LATENCY_HELP,
    MODE_HELP,
    OBS_HELP,
    TASK_CHOICES,
    TASK_HELP,
    image_size_arg,
    index_pairs,
    int_list,
    key_list,
    key_values,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    rate_arg,
    task_name,
    window_arg,
)
from odeplan.cli.bench_parser import add_bench_parser
from odeplan.cli.commands import (
    cmd_collect,
    cmd_demo,
    cmd_eval,
    cmd_export,
    cmd_predict,
    cmd_run,
    cmd_seeds,
    cmd_train,
    cmd_train_backbone,
    cmd_train_camera,
    cmd_train_idm,
)
from odeplan.exceptions import OdeplanError, UsageError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="odeplan", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("collect", help="record scripted-expert demonstrations to HDF5")
    p.add_argument("--task", type=task_name, default="push", help=TASK_HELP)
    p.add_argument("--episodes", type=positive_int, default=200, help="episodes the file should hold")
    p.add_argument("--out", required=True, help="HDF5 file (resumed if it exists)")
    p.add_argument("--image-size", type=image_size_arg, default=64)
    p.add_argument(
        "--frame-rate", type=rate_arg, default=None, help="[Hz] Panda tasks (20); others record at their own"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--seeds-file", default=None, help="play these seeds in order instead (odeplan seeds writes one)")
    p.add_argument("--keep-failures", action="store_true", help="also keep episodes the expert failed")
    p.add_argument(
        "--target-noise",
        type=float,
        default=0.0,
        help="std of noise on the executed targets' positions (rad or m), held per frame; clean targets recorded",
    )
    p.add_argument(
        "--target-noise-after",
        type=float,
        default=None,
        help="with --disturbances: that noise's std from the disturbance's event on (default: unchanged)",
    )
    p.add_argument(
        "--driver",
        choices=("expert", "planner", "bc"),
        default="expert",
        help="who acts: the expert (demonstrations) or a learnt policy whose states the expert labels (DAgger)",
    )
    p.add_argument("--checkpoint", default=None, help="--driver planner|bc: folder with world/, idm-<mode>/, bc/")
    p.add_argument(
        "--disturbances",
        default=None,
        help="recoveries: episode k meets the (k mod n)-th of these (fields as in bench robust: "
        "goal:at_s=0 moves the goal from the first frame on)",
    )
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default="velocity", help="--driver planner")
    p.add_argument(
        "--takeover",
        type=window_arg,
        default=None,
        metavar="A:B",
        help="--driver planner|bc: the expert takes control at a time drawn in [A, B] s and finishes the episode",
    )
    p.add_argument("--latency-ms", type=nonnegative_float, default=None, help="--driver planner|bc: " + LATENCY_HELP)
    p.add_argument(
        "--settle-frames",
        type=nonnegative_int,
        default=0,
        help="frames recorded after each success while the driver goes on, so the episode shows the goal held (0)",
    )
    p.add_argument("--json", default=None, help="write the summary (episodes, attempts, successes, diverged) as JSON")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("seeds", help="list the seeds whose first observation meets conditions (for collect)")
    p.add_argument("--task", type=task_name, default="push", help=TASK_HELP)
    p.add_argument(
        "--where",
        required=True,
        help="KEY[INDEX]<VALUE,... on the first observation, all to hold (e.g. object_state[1]<0.225)",
    )
    p.add_argument("--from", dest="first", type=int, required=True, help="first seed looked at (10000 up for data)")
    p.add_argument("--count", type=positive_int, required=True, help="seeds wanted")
    p.add_argument("--scan", type=positive_int, default=10000, help="seeds looked at, at most")
    p.add_argument("--out", required=True, help="text file, one seed per line (a new file)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_seeds)

    add_bench_parser(sub)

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
    p.add_argument("--steps", type=positive_int, default=None, help="override the size's step count")
    p.add_argument(
        "--state-keys",
        type=key_list,
        default=None,
        help="state: observation keys the model reads, comma-separated (default joint_states,gripper_states,"
        "ee_pos,object_state; a robomimic file: robot0_joint_pos,robot0_eef_pos,object, …)",
    )
    p.add_argument("--image-key", default="agentview_rgb", help="pixels: the observation key of the camera frames")
    p.add_argument(
        "--std-floor",
        type=positive_float,
        default=None,
        help="state: floor of the normalisation's std per dimension, in its units [m or rad] (0.01)",
    )
    p.add_argument(
        "--obs-noise",
        type=key_values,
        default=(),
        help="state: noise on the observation each sample starts from, std per key in its units, "
        "e.g. joint_states=0.005,object_state=0.003",
    )
    p.add_argument(
        "--goal",
        choices=("last", "recorded"),
        default="last",
        help="state: the condition of each sample, the episode's last frame or the goal it was recorded with "
        "(what the planner is given; a disturbed episode can end away from it)",
    )
    p.add_argument(
        "--goal-keys",
        type=key_list,
        default=(),
        help="state: the observation keys a goal keeps, comma-separated (default all); the others are set to "
        "the demonstrations' mean, e.g. object_state: where the object should end, not where the arm stopped",
    )
    p.add_argument("--lr", type=positive_float, default=1e-4, help="peak learning rate of AdamW")
    p.add_argument("--jvp", choices=("autograd", "finite_difference"), default="autograd")
    p.add_argument("--no-stop-gradient", action="store_true")
    p.add_argument("--normalise-velocity", action="store_true", help="velocity loss divided by the target's scale")
    p.add_argument("--velocity-units", choices=("frame", "tau"), default="frame",
                   help="L_v compares the change of z per frame (frame, the paper's balance) or dz/dτ (tau: the "
                   "checkpoints shipped before it)")  # fmt: skip
    p.add_argument(
        "--rollout-weight",
        type=float,
        default=0.0,
        help="λ_roll of the latent match after one RK4 step over 4 frames, beside L_v (0: PT-Flow alone)",
    )
    p.add_argument(
        "--rec-both-sides",
        action="store_true",
        help="L_rec also on a frame as far before s_0 as s_t lies after it (for backward prediction)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint")
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--device", choices=DEVICES, default="cpu", help=DEVICE_HELP)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("predict", help="video / plots of a trained model's predictions for one episode")
    p.add_argument("--checkpoint", required=True, help="a run's checkpoint folder")
    p.add_argument("--data", required=True, help="HDF5 demonstrations")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--anchor", type=int, default=0, help="frame predicted from")
    p.add_argument("--frames", type=positive_int, default=64, help="frames to predict")
    p.add_argument("--fps", type=rate_arg, default=20.0, help="prediction rate [Hz] (any; not only the recorded)")
    p.add_argument("--backward", action="store_true", help="predict backward in time from the anchor")
    p.add_argument(
        "--latent-anchors",
        type=int_list,
        default=None,
        help="frames of --episode the latent plot integrates from, e.g. 0,45 (before and after a disturbance)",
    )
    p.add_argument("--gif", action="store_true", help="a gif instead of an mp4")
    p.add_argument("--out", default="runs/predict")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("train-backbone", help="train the convolutional image backbone on episode frames")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="backbone checkpoint folder")
    p.add_argument("--steps", type=positive_int, default=3000)
    p.add_argument("--channels", type=positive_int, default=32)
    p.add_argument("--image-key", default="agentview_rgb", help="the observation key of the camera frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train_backbone)

    p = sub.add_parser("train-camera", help="run a state checkpoint from camera frames: fit an object estimator")
    p.add_argument("--teacher", required=True, help="the state checkpoint folder (world/, idm-<mode>/, bc/)")
    p.add_argument("--data", required=True, nargs="+", help="HDF5 files with camera frames (collect --image-size)")
    p.add_argument("--out", required=True, help="the camera checkpoint folder to write")
    p.add_argument("--object-keys", type=key_list, default=("object_state",), help="the keys the frame replaces")
    p.add_argument("--periodic", type=index_pairs, default=(), help="index:k, object dimensions repeating every 2π/k")
    p.add_argument("--steps", type=int, default=4000, help="optimiser steps (0 with --init: rebase only)")
    p.add_argument("--batch", type=positive_int, default=64)
    p.add_argument("--lr", type=positive_float, default=1e-3)
    p.add_argument("--width", type=positive_int, default=16, help="channels of the first convolutions")
    p.add_argument("--keypoints", type=positive_int, default=32)
    p.add_argument("--no-proprio", action="store_true", help="the estimator reads the frame alone")
    p.add_argument("--shift", type=int, default=0, help="random-shift augmentation [pixels]")
    p.add_argument("--brightness", type=nonnegative_float, default=0.0, help="brightness augmentation [full scale]")
    p.add_argument("--image-key", default="agentview_rgb")
    p.add_argument(
        "--init",
        default=None,
        help="a camera checkpoint whose estimator starts the fit, rebased onto --teacher (--steps 0: only that)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=DEVICES, default="cpu", help=DEVICE_HELP)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_train_camera)

    p = sub.add_parser("eval", help="score a trained world model on held-out episodes (markdown table, JSON)")
    p.add_argument("--checkpoint", required=True, help="a run's checkpoint folder")
    p.add_argument("--data", required=True, help="HDF5 demonstrations; the last tenth is held out")
    p.add_argument("--all", action="store_true", help="score every episode of the file (a file not trained on)")
    p.add_argument("--method", choices=("euler", "midpoint", "rk4", "dopri5"), default="rk4")
    p.add_argument("--step", type=positive_float, default=0.05, help="solver step in τ")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train-idm", help="train the inverse-dynamics head (or the BC baseline) on a world model")
    p.add_argument("--world", required=True, help="the world model's checkpoint folder (kept frozen)")
    p.add_argument("--data", required=True, help="HDF5 demonstrations with goals")
    p.add_argument("--out", required=True, help="run folder: checkpoint/, log.csv")
    p.add_argument("--mode", choices=("sequential", "single", "velocity", "bc"), default="sequential")
    p.add_argument("--steps", type=positive_int, default=4000)
    p.add_argument("--hidden", type=positive_int, default=256)
    p.add_argument("--no-observation", action="store_true", help="the head sees the plan, not s_t")
    p.add_argument("--no-goal", action="store_true", help="the head sees the plan without the goal's tokens")
    p.add_argument("--step", type=positive_float, default=0.125, help="the planning ODE solver's step in τ")
    p.add_argument(
        "--members", type=positive_int, default=1,
        help="an ensemble: MLPs trained side by side from different initialisations, their targets averaged",
    )  # fmt: skip
    p.add_argument(
        "--state-keys",
        type=key_list,
        default=None,
        help="the proprioception the head reads, comma-separated (default joint_states,gripper_states; "
        "a robomimic file: robot0_joint_pos,robot0_gripper_qpos)",
    )
    p.add_argument(
        "--obs-noise",
        type=key_values,
        default=(),
        help="observation noise in the data, std per key in its units, e.g. joint_states=0.001,object_state=0.003",
    )
    p.add_argument("--obs-noise-copies", type=int, default=0, help="noisy copies of every frame (with --obs-noise)")
    p.add_argument(
        "--plan-dropout", type=float, default=0.0,
        help="share of training samples whose plan features are hidden (set to their mean)",
    )  # fmt: skip
    p.add_argument("--lr", type=positive_float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--device", choices=DEVICES, default="cpu", help=DEVICE_HELP)
    p.set_defaults(func=cmd_train_idm)

    p = sub.add_parser("run", help="closed-loop episodes: planner, baselines or the expert, with figures")
    p.add_argument("--task", type=task_name, default="push", help=TASK_HELP)
    p.add_argument("--policy", choices=("planner", "bc", "expert", "open-loop"), default="planner")
    p.add_argument("--episodes", type=positive_int, default=50)
    p.add_argument("--seed", type=int, default=1000, help="seed of the first episode (demonstrations use 0…)")
    p.add_argument("--checkpoint", default=None, help="folder with world/, idm-<mode>/, bc/ (default: shipped)")
    p.add_argument("--obs", choices=("state", "pixels"), default="state", help=OBS_HELP)
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default=None, help=MODE_HELP)
    p.add_argument("--video", default=None, help="mp4: camera beside the current plan")
    p.add_argument("--latency-ms", type=nonnegative_float, default=None, help=LATENCY_HELP)
    p.add_argument("--envs", type=positive_int, default=1,
                   help="environments in worker processes, planned for in one batched call (1: here)")  # fmt: skip
    p.add_argument("--backend", choices=BACKENDS, default="torch",
                   help="the planner's: torch, or onnxruntime (the onnx extra)")  # fmt: skip
    p.add_argument("--gather", choices=GATHER, default="auto", help="--envs N: " + GATHER_HELP)
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--device", choices=DEVICES, default="cpu", help=DEVICE_HELP)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("export", help="write a checkpoint head's plan as one ONNX graph (runs without torch)")
    p.add_argument("--checkpoint", required=True, help="folder with world/ and idm-<mode>/ (or bc/)")
    p.add_argument("--mode", choices=("sequential", "single", "velocity", "bc"), default="velocity")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--check", type=positive_int, default=8,
                   help="random inputs on which ONNX Runtime must give torch's targets within 1e-4 (8)")  # fmt: skip
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("demo", help="closed-loop episodes on the default task, with a video and a JSON summary")
    p.add_argument("--task", choices=TASK_CHOICES, default="push")
    p.add_argument("--episodes", type=positive_int, default=3)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--checkpoint", default=None, help="folder with world/ and idm-<mode>/ (default: shipped)")
    p.add_argument("--obs", choices=("state", "pixels"), default="state", help=OBS_HELP)
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default=None, help=MODE_HELP)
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
        _checkpoint_for_obs(args)
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted; finished work was kept", file=sys.stderr)
        return 130
    except Exception as err:
        if not _user_error(err):
            raise
        print(f"odeplan {args.command}: error: {err}", file=sys.stderr)
        return 2


def _checkpoint_for_obs(args: argparse.Namespace) -> None:
    """``--obs`` of run, demo and bench: the shipped checkpoint for it, or a check that the
    checkpoint given reads what ``--obs`` says."""
    if args.command not in ("run", "demo", "bench") or getattr(args, "policy", None) == "expert":
        return
    from sims.core.drivers import checkpoint_obs
    from sims.runs import default_checkpoint

    if args.checkpoint is None:
        if args.obs != "state":
            args.checkpoint = str(default_checkpoint(args.task or "push", args.obs))
    elif args.obs == "pixels" and checkpoint_obs(args.checkpoint) != "pixels":
        raise UsageError(f"--obs pixels, but the world model in {args.checkpoint} reads the state")


def _user_error(err: Exception) -> bool:
    """An error a user's input caused (printed as one line), rather than a bug (a traceback)."""
    roots: list[type[Exception]] = [OdeplanError, UsageError, ValueError, KeyError, OSError]
    for module, name in (("sims.exceptions", "SimError"), ("controllers.exceptions", "ControllerError")):
        loaded = sys.modules.get(module)  # a package the command imported, lazily
        if loaded is not None:
            roots.append(getattr(loaded, name))
    return isinstance(err, tuple(roots))
