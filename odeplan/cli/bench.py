"""``odeplan bench``: the benchmarks that print figures and write JSON."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from odeplan.cli.args import TASK_CHOICES, table, write_json
from odeplan.exceptions import UsageError


def cmd_bench(args: argparse.Namespace) -> int:
    from sims.bench import foundation as bench

    if args.what == "world-model":
        return _bench_world(args)
    if args.what == "suite":
        return _bench_suite(args)
    if args.what == "replan":
        return _bench_replan(args)
    if args.what == "robust":
        return _bench_robust(args)
    if args.what == "envs":
        return _bench_envs(args)
    if args.what == "compare":
        return _bench_compare(args)
    if args.what == "camera":
        return _bench_camera(args)
    if args.what == "tracker":
        result = bench.bench_tracker(steps=args.steps, repeats=args.repeats, progress=not args.quiet)
        rows = [
            [name, r["median_us"], r["p99_us"], r.get("violations", ""), r.get("tracking_error_rad", "")]
            for name, r in result["backends"].items()
        ]
        print(table(rows, ["backend", "median µs", "p99 µs", "violations", "tracking error rad"]))
        print(
            f"default (osqp direct): unconstrained minimiser taken in {result['unconstrained_fraction']:.0%} of steps;"
            f" diffik in {result['backends']['diffik']['unconstrained_fraction']:.0%}"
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


def _bench_suite(args: argparse.Namespace) -> int:
    from sims.bench.suite import bench_suite

    root = args.out or f"runs/{args.suite}"
    mode = args.mode or "velocity"  # the suite's checkpoints are made here, with every head
    result = bench_suite(
        args.suite, args.tasks, root, episodes=args.episodes, mode=mode, prepare_size=args.prepare,
        demos=args.demos or 200, lr=args.lr or 1e-3, progress=not args.quiet, multitask=args.multitask,
        target_noise=args.target_noise, envs=_one_count(args.envs), recipe=args.recipe,
        extra_dart=args.extra_dart, settle_frames=args.settle_frames,
    )  # fmt: skip
    cols = ["planner", "bc", "expert"] + (["planner_multitask", "bc_multitask"] if args.multitask else [])
    rows = [[task, *(r[c] for c in cols), r["replan_ms_p50"]] for task, r in result["tasks"].items()]
    rows.append(["mean", *(result["mean"][c] for c in cols), ""])
    names = {"planner": f"planner ({mode})", "bc": "behaviour cloning", "planner_multitask": "planner, multi-task",
             "bc_multitask": "behaviour cloning, multi-task", "expert": "expert"}  # fmt: skip
    print(table(rows, ["task", *(names[c] for c in cols), "planner replan ms p50"]))
    returns = [[task, *(r.get(f"{c}_return", "") for c in ("planner", "bc", "expert"))]
               for task, r in result["tasks"].items() if "expert_return" in r]  # fmt: skip
    if returns:
        print(table(returns, ["task", "planner return", "behaviour cloning return", "expert return"]))
    write_json(args.json, result)
    return 0


def _bench_robust(args: argparse.Namespace) -> int:
    from sims.bench.robust import bench_robust

    result = bench_robust(
        args.task or "push", args.policy, args.mode, args.checkpoint, args.disturbances, args.episodes, args.seed,
        args.scale, args.video_failures, progress=not args.quiet, latency_ms=args.latency_ms,
        envs=_one_count(args.envs), backend=args.backend, gather=args.gather,
    )  # fmt: skip
    nominal = result["nominal"]
    rows = [["nominal", nominal["success_rate"], 1.0, nominal["time_to_success_s"], nominal["limit_violations"],
             nominal["faults"], nominal["diverged"], nominal["missed_deadlines"]]]  # fmt: skip
    for name, r in result["disturbances"].items():
        if not r["applicable"]:
            rows.append([name, "n/a", "", "", "", "", "", ""])
            continue
        rows.append([name, r["success_rate"], r["ratio_to_nominal"], r["time_to_success_s"], r["limit_violations"],
                     r["faults"], r["diverged"], r["missed_deadlines"]])  # fmt: skip
    print(f"{result['policy']} on {result['task']}, {result['episodes']} seeds from {result['seed']}, "
          f"magnitudes × {result['scale']:g}")  # fmt: skip
    print(table(rows, ["disturbance", "success", "ratio to nominal", "time to success s", "limit violations",
                       "faults", "diverged", "missed deadlines"]))  # fmt: skip
    write_json(args.json, result)
    return 0


def _bench_camera(args: argparse.Namespace) -> int:
    from odeplan.bench_camera import bench_camera

    if args.checkpoint is None or args.data is None:
        raise UsageError("bench camera needs --checkpoint CK (a camera checkpoint) and --data F[,G] (episodes "
                         "recorded with frames of its size)")  # fmt: skip
    result = bench_camera(args.checkpoint, args.data.split(","), seed=args.seed, progress=not args.quiet)
    print(camera_tables(result))
    write_json(args.json, result)
    return 0


def camera_tables(result: dict[str, Any]) -> str:
    """The printed form of ``bench_camera``'s result: errors ×1000 (mm for metres, mrad for radians)."""
    names = result["object_dims"]
    fmt = lambda v: "" if v is None else " / ".join(f"{1000 * x:.1f}" for x in v)  # noqa: E731
    rows = [[name, s["frames"], fmt(s["rms"]), fmt(s["bias"]), fmt(s["copy_first_frame_rms"])]
            for name, s in result["situations"].items()]  # fmt: skip
    rows += [[f"{p['kind']} {p['amount']:+g}", p["frames"], fmt(p["rms"]), fmt(p["bias"]), ""]
             for p in result["perturbed"]]  # fmt: skip
    head = f"{result['checkpoint']} on {result['episodes']} episodes ({result['frames']} frames); " \
           f"{', '.join(names)} ×1000 (mm, mrad)"  # fmt: skip
    out = [head, table(rows, ["situation", "frames", "RMS", "bias", "RMS holding the first frame"])]
    pred = result.get("prediction_16")
    if pred:
        out.append(f"teacher's 16-frame prediction, normalised state MSE over {pred['starts']} starts: from the camera "
                   f"{pred['camera']:.4f}, from the true state {pred['state']:.4f}, holding the camera's start "
                   f"{pred['copy_camera']:.4f}")  # fmt: skip
    return "\n".join(out)


def _bench_compare(args: argparse.Namespace) -> int:
    from sims.bench.compare import compare_runs

    if args.runs is None:
        raise UsageError("bench compare needs --runs A.json,B.json (two `bench robust` JSONs on the same seeds)")
    result = compare_runs(*args.runs)
    a, b = result["a"], result["b"]
    print(f"A = {a['policy']} ({a['mode']}, {a['checkpoint']}), B = {b['policy']} ({b['mode']}, {b['checkpoint']})")
    print(f"{result['task']}, {result['episodes']} seeds from {result['seed']}, magnitudes × {result['scale']:g}")
    rows = [[name, f["a"], f["b"], f"{f['difference']:+.2f}",
             "" if f["standard_error"] is None else f"{f['standard_error']:.2f}", len(f["only_a"]), len(f["only_b"]),
             f"{f['limit_violations'][0]} / {f['limit_violations'][1]}"]
            for name, f in result["families"].items()]  # fmt: skip
    print(table(rows, ["disturbance", "A success", "B success", "A − B", "paired s.e.", "seeds only A",
                       "seeds only B", "limit violations A / B"]))  # fmt: skip
    if result["latency"][0] != result["latency"][1]:
        print(f"latency differs: A {result['latency'][0]}, B {result['latency'][1]}")
    for side in ("a", "b"):
        if result[f"only_in_{side}"]:
            print(f"only in {side.upper()}: {', '.join(result[f'only_in_{side}'])}")
    write_json(args.json, result)
    return 0


def _bench_replan(args: argparse.Namespace) -> int:
    from odeplan.bench_replan import bench_checkpoint, bench_replan
    from odeplan.world import ODEWorld
    from sims import registry
    from sims.core.drivers import checkpoint_image_size
    from sims.runs import default_checkpoint, run

    quick = args.size == "ci"
    task = args.task or "push"
    checkpoint = args.checkpoint or default_checkpoint(task)
    env = registry.make_env(task, image_size=checkpoint_image_size(checkpoint))
    try:
        observation = env.reset(args.seed)
        assert env.goal is not None
        goal = env.goal.observation()
    finally:
        env.close()
    trained = bench_checkpoint(checkpoint, observation, goal, repeats=50 if quick else 300, progress=not args.quiet,
                               onnx=_has_onnx())  # fmt: skip
    print(checkpoint_table(trained))
    world = ODEWorld.load(Path(checkpoint) / "world")
    state_dim = int(world.backbone.tokens[1]) if world.backbone.tokens[0] == 1 else 16
    result = bench_replan(
        latents=(64,) if quick else (32, 64, 128), solver_steps=(1, 2) if quick else (1, 2, 5),
        repeats=10 if quick else 50, progress=not args.quiet, state_dim=state_dim,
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
    loop = run(task, "planner", episodes=2 if quick else 5, checkpoint=checkpoint, progress=not args.quiet)
    result["checkpoint"] = trained
    result["realtime_factor"] = loop["realtime_factor"]
    result["closed_loop"] = {k: v for k, v in loop.items() if k != "episodes_detail"}
    print(f"closed loop ({loop['obs']} planner, {loop['task']}): real-time factor {loop['realtime_factor']:.2f}, "
          f"replan p50 {loop['replan_ms_p50']:.2f} ms, missed deadlines {loop['missed_deadlines']}")  # fmt: skip
    write_json(args.json, result)
    return 0


WORLD_MODEL_DEMOS = {"ci": 40, "default": 100}  # Push episodes bench world-model collects by --size


def world_model_demos(args: argparse.Namespace) -> int:
    """How many Push episodes ``bench world-model`` collects without --data: --demos, or by --size."""
    return int(args.demos) if args.demos is not None else WORLD_MODEL_DEMOS[args.size]


def _bench_world(args: argparse.Namespace) -> int:
    from odeplan.bench_world import bench_world_model

    data = args.data
    if args.backbone and data is None:
        raise UsageError("bench world-model --backbone needs --data: the frames the backbone encodes")
    if data is None:  # collect Push demonstrations first
        from sims.runs import collect

        episodes = world_model_demos(args)
        data = str(Path(args.out or "runs/bench_world") / f"push_state_{episodes}.hdf5")
        collect("push", episodes, data, image_size=0, progress=not args.quiet)
    result = bench_world_model(
        data, args.size, out=args.out, seeds=args.train_seeds, progress=not args.quiet, lr=args.lr or 1e-4,
        backbone_dir=args.backbone, std_floor=args.std_floor, limit=args.limit,
        variants=args.variants.split(",") if args.variants else None, inside_share=args.inside_share,
        rescore=args.rescore,
    )  # fmt: skip
    print(world_model_tables(result))
    write_json(args.json, result)
    return 0


def _pm(entry: dict[str, Any] | None) -> str:
    """mean ± std over seeds ('' when absent)."""
    if not entry:
        return ""
    noise = entry["std"] > 1e-9 * abs(entry["mean"])  # seeds that agree to round-off have no spread
    return f"{entry['mean']:.4g} ± {entry['std']:.2g}" if noise else f"{entry['mean']:.4g}"


def world_model_tables(result: dict[str, Any]) -> str:
    """The test-episode table (mean ± std over seeds), the baselines, per-group errors and
    the targets with pass/fail."""
    test = result["test"]
    pixels = any("psnr_16" in v for v in test.values())
    unit = "feature" if result["obs"] != "state" else "state"
    cols = ["model_16", "model_64", "model_64_all", "dyn_recon_mse", "planned_rank_16", "effective_rank"]
    cols += ["psnr_16", "psnr_64", "ssim_64", "dyn_recon_psnr"] if pixels else []
    rows = [[name, *(_pm(scores.get(c)) for c in cols)] for name, scores in test.items() if "model_16" in scores]
    base = test.get("odeworld") or next(iter(test.values()))
    for name, label in (("copy", "copy first frame"), ("linear", "linear extrapolation"), ("goal", "copy the goal")):
        rows.append([label, _pm(base.get(f"{name}_16")), _pm(base.get(f"{name}_64")), _pm(base.get(f"{name}_64_all")),
                     *[""] * (len(cols) - 3)])  # fmt: skip
    header = ["model (test episodes)", f"{unit} MSE 16", f"{unit} MSE 64", "MSE 64 incl. past end",
              "dyn recon MSE", "planned rank @16", "encoded rank", *cols[6:]]  # fmt: skip
    parts = [table(rows, header)]
    groups = sorted({k.split("/")[1] for k in base if "/" in k})
    if groups:
        grows = [[name, *(_pm(scores.get(f"model_64/{g}")) for g in groups)] for name, scores in test.items()
                 if "model_16" in scores]  # fmt: skip
        grows += [[f"{b} baseline", *(_pm(base.get(f"{b}_64/{g}")) for g in groups)] for b in ("copy", "goal")]
        parts.append(table(grows, ["MSE at 64 frames by group", *groups]))
    drift = ["field_fit", "latent_error_1", "latent_error_16", "latent_error_64", "latent_norm_drift_64",
             "decode_floor_64", "decoded_error_64", "decoder_gain_64"]  # fmt: skip
    drows = [[name, *(_pm(scores.get(c)) for c in drift)] for name, scores in test.items() if "field_fit" in scores]
    if drows:
        parts.append(table(drows, ["where it drifts (latent)", "‖v−ż‖²/‖ż‖²", "latent err 1", "latent err 16",
                                   "latent err 64", "off the sphere @64", "exact-latent floor @64",
                                   "decoded err @64", "state err per latent err @64"]))  # fmt: skip
    interpolators = ("interp_mse", "interp_bridge_mse", "linear_interp_mse", "interp_forward_mse", "hold_interp_mse")
    extra = {**{k: base.get(k) for k in ("backward_16", "backward_copy_16", "past_end_share_64")},
             **{k: test.get("odeworld_every_third", {}).get(k) for k in interpolators}}  # fmt: skip
    parts.append(table([[k, _pm(v)] for k, v in extra.items() if v], ["", "value (test)"]))
    checks = [_check_row(c) for c in result["targets"]]
    parts.append(table(checks, ["target", "metric", "ours", "theirs", "beyond spread"]))
    return "\n\n".join(parts)


def _check_row(check: dict[str, Any]) -> list[str]:
    """One target: the ordering, the metric, both sides (mean ± std) and the verdict."""
    verdict = {True: "pass", False: "FAIL", None: "n/a"}[check["passed"]]
    row = [f"{check['better']} < {check['worse']}", check["metric"]]
    if check["passed"] is None:
        return [*row, "", "", verdict]
    ours = _pm({"mean": check["better_mean"], "std": check["better_std"]})
    theirs = _pm({"mean": check["worse_mean"], "std": check["worse_std"]})
    return [*row, ours, theirs, verdict]


def checkpoint_table(result: dict[str, Any]) -> str:
    """One row per head and batch size: plan stages p50, p99, the share outside the networks,
    replans per second; and step as the closed loop calls it (batch 1)."""
    rows = []
    for head, r in result["heads"].items():
        for row in r["plan"]:
            step = f"{r['step_ms_p50']:.3g} / {r['step_ms_p99']:.3g}" if row["batch"] == 1 else ""
            share = row["outside_networks_share"]
            stages = [row.get(f"{k}_ms_p50", "") for k in ("encode", "integrate", "inverse_dynamics")]
            rows.append([head, row["batch"], *stages, row["total_ms_p50"], row["total_ms_p99"],
                         f"{share:.0%}" if share is not None else "", row["replans_per_s"], step])  # fmt: skip
    header = ["head", "batch", "encode ms", "integrate ms", "head ms", "plan p50 ms", "plan p99 ms",
              "outside networks", "replans/s", "step p50 / p99 ms"]  # fmt: skip
    machine = f", one small tensor operation here {result['torch_op_us']:.1f} µs" if "torch_op_us" in result else ""
    floors = [f"{head} {r['head_weights_mb']:.2f} MB, {r['head_floor_us']:.0f} µs"
              for head, r in result["heads"].items() if "head_floor_us" in r]  # fmt: skip
    note = ("\nhead weights and their bare matrix-vector products at batch 1 (numpy; the least a backend "
            "takes for the head): " + "; ".join(floors)) if floors else ""  # fmt: skip
    return f"{result['checkpoint']} (one thread{machine})\n" + table(rows, header) + note


def _has_onnx() -> bool:
    """Whether the ``onnx`` extra is installed (then bench replan also times ONNX Runtime)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("onnx", "onnxscript", "onnxruntime"))


def _one_count(envs: tuple[int, ...] | None) -> int:
    if envs is None:
        return 1
    if len(envs) != 1:
        raise UsageError(f"--envs takes one count here, got {','.join(map(str, envs))}")
    return envs[0]


def _bench_envs(args: argparse.Namespace) -> int:
    from sims.bench.vector import bench_envs

    result = bench_envs(
        args.task or "push", args.policy, args.mode, args.checkpoint, args.envs or (1, 8, 32), args.episodes,
        args.seed, 4.0 if args.latency_ms is None else args.latency_ms, args.backend, progress=not args.quiet,
    )  # fmt: skip
    rows = [[r["envs"], r["gather"] or "", r["episodes_per_min"], r["speedup"], r["success_rate"], r["mean_batch"],
             f"{r['same_as_one_env']}/{result['episodes']}"] for r in result["rows"].values()]  # fmt: skip
    print(table(rows, ["envs", "gather", "episodes/min", "× one env", "success", "mean batch", "same as one env"]))
    print(f"{result['policy']} on {result['task']}, {result['backend']}, latency {result['latency']}")
    write_json(args.json, result)
    return 0
