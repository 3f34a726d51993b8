"""The ``odeplan bench`` subcommand's arguments (one parser for every benchmark)."""

from __future__ import annotations

import argparse
from typing import Any

from odeplan.cli.args import (
    BACKENDS,
    GATHER,
    GATHER_HELP,
    LATENCY_HELP,
    MODE_HELP,
    OBS_HELP,
    count_list,
    int_list,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    str_pair,
    task_name,
)
from odeplan.cli.bench import cmd_bench


def add_bench_parser(sub: Any) -> argparse.ArgumentParser:
    """``odeplan bench WHAT [options]`` on the subparsers ``sub``; returns its parser."""
    p = sub.add_parser("bench", help="benchmarks: tracker, sim, experts, world-model, replan, suite, robust, envs, "
                       "camera; compare: two robust runs")  # fmt: skip
    p.add_argument("what", choices=("tracker", "sim", "experts", "world-model", "replan", "suite", "robust", "envs",
                                    "camera", "compare"))  # fmt: skip
    p.add_argument("--runs", type=str_pair, default=None, help="compare: A.json,B.json of bench robust (A − B)")
    p.add_argument("--task", type=task_name, default=None,
                   help="sim: the task (push); experts: one task; replan, robust: the task (push)")  # fmt: skip
    p.add_argument("--policy", choices=("planner", "bc", "expert"), default="planner", help="robust: who drives")
    p.add_argument("--seed", type=int, default=1000,
                   help="robust: seed of the first episode; camera: of the pixel shifts' directions")  # fmt: skip
    p.add_argument(
        "--disturbances",
        default=None,
        help="robust: comma-separated, of noise, stale, displace, shove, late, goal, brightness, camera "
        "(default: the first six; from frames all eight); each may set its fields in their units, "
        "e.g. goal:at_s=0:distance_m=0.03",
    )
    p.add_argument("--scale", type=positive_float, default=1.0, help="robust: times the default magnitudes")
    p.add_argument("--video-failures", default=None, help="robust: a folder for a video of each failed episode")
    p.add_argument("--latency-ms", type=nonnegative_float, default=None,
                   help="robust, envs: " + LATENCY_HELP + " (envs: 4 unless given)")  # fmt: skip
    p.add_argument("--envs", type=count_list, default=None,
                   help="robust, suite: environments in worker processes, planned in batches (1); "
                   "envs: the counts to time (1,8,32)")  # fmt: skip
    p.add_argument("--backend", choices=BACKENDS, default="torch", help="robust, envs: the planner's backend")
    p.add_argument("--gather", choices=GATHER, default="auto", help="robust --envs N: " + GATHER_HELP)
    p.add_argument("--steps", type=positive_int, default=2000, help="tracker: control steps per repeat")
    p.add_argument("--repeats", type=positive_int, default=3, help="tracker: repeats")
    p.add_argument("--seconds", type=float, default=20.0, help="sim: simulated seconds")
    p.add_argument("--seeds", type=positive_int, default=100, help="experts: seeds per task")
    p.add_argument("--size", choices=("ci", "default"), default="ci", help="world-model: training budget; replan: grid")
    p.add_argument("--checkpoint", default=None,
                   help="replan: checkpoint of the closed-loop figure (default: shipped); camera: the camera "
                   "checkpoint")  # fmt: skip
    p.add_argument("--obs", choices=("state", "pixels"), default="state", help="robust, replan, envs: " + OBS_HELP)
    p.add_argument("--data", default=None,
                   help="world-model: demonstrations (default: collect Push); camera: episodes with frames, "
                   "comma-separated files")  # fmt: skip
    p.add_argument("--backbone", default=None, help="world-model: an image backbone folder (pixels; needs --data)")
    p.add_argument("--lr", type=positive_float, default=None, help="world-model (1e-4), suite (1e-3): peak lr")
    p.add_argument("--train-seeds", type=int_list, default=(0, 1, 2), help="world-model: training seeds (0,1,2)")
    p.add_argument("--variants", default=None, help="world-model: comma-separated variants (default: all)")
    p.add_argument("--std-floor", type=positive_float, default=None, help="world-model: state std floor (0.01)")
    p.add_argument("--limit", type=positive_int, default=None, help="world-model: use the file's first N episodes")
    p.add_argument("--inside-share", type=float, default=0.0, help="world-model: training targets inside episodes (0)")
    p.add_argument("--rescore", action="store_true", help="world-model: score trained models again, no training")
    p.add_argument("--out", default=None, help="world-model: run folder; suite: the folder of per-task checkpoints")
    p.add_argument(
        "--suite",
        choices=("metaworld", "gym", "metaworld-torque"),
        default="metaworld",
        help="the benchmark: metaworld (six tasks), gym (Pusher-v5) or metaworld-torque (way (b))",
    )
    p.add_argument("--tasks", default=None, help="suite: comma-separated tasks (default: all the suite's)")
    p.add_argument("--episodes", type=positive_int, default=50, help="suite: closed-loop episodes per policy")
    p.add_argument("--mode", choices=("sequential", "single", "velocity"), default=None,
                   help="suite: velocity by default; robust, envs: " + MODE_HELP)  # fmt: skip
    p.add_argument(
        "--prepare",
        choices=("ci", "default"),
        default=None,
        help="suite: make missing checkpoints (collect, train, train-idm) at this size",
    )
    p.add_argument(
        "--recipe",
        choices=("clean", "robust"),
        default="clean",
        help="suite --prepare: the expert's demonstrations alone (clean) or with DART and shove recoveries, "
        "observation noise and 4-member heads (robust; README, Meta-World)",
    )
    p.add_argument(
        "--extra-dart",
        type=nonnegative_int,
        default=0,
        help="suite --prepare --recipe robust: this many more DART demonstrations, seeds from 11000 (0)",
    )
    p.add_argument(
        "--settle-frames",
        type=nonnegative_int,
        default=0,
        help="suite --prepare: collect --settle-frames (frames recorded after each success, the goal held; 0)",
    )
    p.add_argument(
        "--demos",
        type=positive_int,
        default=None,
        help="suite --prepare: demos per task (200); world-model: Push episodes to collect (ci 40, default 100)",
    )
    p.add_argument(
        "--target-noise",
        type=float,
        default=0.0,
        help="suite --prepare: collect --target-noise (std of the noise on executed targets)",
    )
    p.add_argument("--multitask", action="store_true", help="suite: also one model trained on all the tasks")
    p.add_argument("--json", default=None, help="write the figures as JSON")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_bench)
    return p
