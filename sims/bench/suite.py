"""``odeplan bench suite``: planner, behaviour cloning and the expert over a benchmark's tasks.

For every task of the suite (Meta-World's six by default, or Gymnasium's Pusher-v5) the checkpoint folder
``<root>/<task>/ck`` (``world/``, ``idm-<mode>/``, ``bc/``) is run in closed loop on
the same seeds for the ODEWorld planner, the behaviour-cloning head and the scripted
expert. With ``prepare`` a missing folder is made first by the project's own commands,
the same for every task (nothing task-specific): ``collect`` expert demonstrations,
``train`` the world model, ``train-idm`` the planner's head and the baseline's.

Two recipes (``--recipe``): ``clean``, the expert's own demonstrations and plain training;
``robust``, the Panda tasks' recipe that the README's robustness tables for Meta-World were
measured with: the clean demonstrations, as many again with noise on the executed targets
(DART) and half as many recovering from a shove, merged; the world model with a 1 cm std
floor, L_v in dz/dτ and observation noise; both heads four-member ensembles trained 16000
steps on noisy copies of every frame, the planner's with the plan hidden on half the samples.
``extra_dart`` adds that many more DART demonstrations (seeds from ``EXTRA_DART_SEED``) to the
robust recipe's data: the README's door-open-v3 and push-v3 checkpoints at 1000 demonstrations.
``settle_frames`` records that many frames after each demonstration's success, the expert going
on (``odeplan collect --settle-frames``), so the demonstrations show the goal held.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from sims.exceptions import MissingCheckpointError, SimConfigError
from sims.registry import suite_tasks

RECIPES = ("clean", "robust")
# the robust recipe's observation noise, by kind of quantity (rad, m; as `bench robust`'s noise)
ROBUST_NOISE = {"joint_states": 0.005, "gripper_states": 0.0005, "ee_pos": 0.003, "object_state": 0.003}
ROBUST_TARGET_NOISE = 0.01  # [m or rad] DART noise on the executed targets
ROBUST_STD_FLOOR = 0.01  # [m or rad] the world model's normalisation floor
ROBUST_HEAD_STEPS = 16000
ROBUST_NOISE_COPIES = 4  # noisy copies of every frame for the heads
ROBUST_MEMBERS = 4  # MLPs per head, their targets averaged
ROBUST_PLAN_DROPOUT = 0.5  # share of the planner head's samples with the plan hidden
EXTRA_DART_SEED = 11000  # first seed of the robust recipe's extra DART demonstrations


def prepare(
    task: str, folder: Path, demos: int, size: str, lr: float, mode: str, progress: bool,
    world_steps: int | None = None, head_steps: int | None = None, target_noise: float = 0.0,
    recipe: str = "clean", extra_dart: int = 0, settle_frames: int = 0,
) -> Path:  # fmt: skip
    """Make ``folder/ck`` for ``task`` as ``odeplan collect``, ``train`` and ``train-idm`` do
    (state observations; stages already done are skipped, so an interrupted run resumes).
    ``recipe`` 'robust' collects and trains as the module docstring says (``target_noise``
    is then its own, 1 cm; ``extra_dart`` more DART demonstrations); ``settle_frames``, either
    recipe: frames recorded after each success; the manifest lists the steps either way."""
    if recipe not in RECIPES:
        raise SimConfigError(f"recipe must be one of {RECIPES}, got {recipe!r}")
    if extra_dart < 0 or (extra_dart and recipe != "robust"):
        raise SimConfigError(f"extra_dart must be >= 0 and only with the robust recipe, got {extra_dart} "
                             f"with recipe {recipe!r}")  # fmt: skip
    if extra_dart and 10000 + demos + max(1, demos // 2) > EXTRA_DART_SEED:  # the shoved part's seeds end there
        raise SimConfigError(
            f"demos {demos} would take the robust recipe's seeds past {EXTRA_DART_SEED}, "
            f"where extra_dart's begin; at most {(EXTRA_DART_SEED - 10000) * 2 // 3} with extra_dart"
        )
    folder.mkdir(parents=True, exist_ok=True)
    if recipe == "robust":
        data, collected = robust_demos(task, folder, demos, progress, extra_dart, settle_frames)
    else:
        from sims.runs import collect

        data = folder / "demos.hdf5"
        kw: dict[str, Any] = {"target_noise": target_noise} if target_noise else {}
        kw.update({"settle_frames": settle_frames} if settle_frames else {})
        collect(task, demos, data, image_size=0, progress=progress, **kw)
        collected = [
            f"odeplan collect --task {task} --episodes {demos} --seed 0 --image-size 0{options(kw)} --out {data}"
        ]
    return train_checkpoint(folder, data, size, lr, mode, progress, world_steps, head_steps, recipe, collected)


def options(kw: dict[str, Any]) -> str:
    """Keyword arguments as the command line's options: ``obs_noise=(("ee_pos", 0.003),)`` is
    `` --obs-noise ee_pos=0.003`` (the manifest's commands, from the values that ran)."""

    def value(v: Any) -> str:
        if isinstance(v, tuple):
            return ",".join(f"{k}={x:g}" for k, x in v)
        return f"{v:g}" if isinstance(v, float) else str(v)

    return "".join(f" --{k.replace('_', '-')} {value(v)}" for k, v in kw.items())


def robust_demos(
    task: str, folder: Path, demos: int, progress: bool, extra_dart: int = 0, settle_frames: int = 0
) -> tuple[Path, list[str]]:
    """``folder/demos.hdf5``: ``demos`` clean expert demonstrations (seeds from 0), ``demos``
    with DART noise on the executed targets (seeds from 10000), ``demos // 2`` (at least
    one) in which the arm is shoved and the expert recovers (seeds from 10000 + ``demos``)
    and ``extra_dart`` more with DART noise (seeds from ``EXTRA_DART_SEED``), merged; each
    part is kept, so an interrupted run resumes. Also the commands that make them."""
    from odeplan.episode_writer import merge_files
    from sims.runs import collect

    data = folder / "demos.hdf5"
    parts = [folder / "clean.hdf5", folder / "dart.hdf5", folder / "shove.hdf5"]
    plan: list[tuple[Path, int, int, dict[str, Any]]] = [  # file, episodes, first seed, collect's options
        (parts[0], demos, 0, {}),
        (parts[1], demos, 10000, {"target_noise": ROBUST_TARGET_NOISE}),
        (parts[2], max(1, demos // 2), 10000 + demos, {"disturbances": "shove"}),
    ]
    if extra_dart:
        parts.append(folder / "dart_extra.hdf5")
        plan.append((parts[3], extra_dart, EXTRA_DART_SEED, {"target_noise": ROBUST_TARGET_NOISE}))
    if settle_frames:
        plan = [(out, n, seed, {**kw, "settle_frames": settle_frames}) for out, n, seed, kw in plan]
    commands = [f"odeplan collect --task {task} --episodes {n} --seed {seed} --image-size 0{options(kw)} --out {out}"
                for out, n, seed, kw in plan]  # fmt: skip
    commands.append(f"merge_files {data} {' '.join(str(p) for p in parts)}  (odeplan.episode_writer)")
    if not data.exists():
        for out, n, seed, kw in plan:
            collect(task, n, out, image_size=0, seed=seed, progress=progress, **kw)
        merge_files(data, [str(p) for p in parts])
    return data, commands


def _noise_for(data: Path) -> tuple[tuple[str, float], ...]:
    """The robust recipe's observation noise on the keys ``data`` records with values (Pusher's
    arm has no fingers: no noise on an empty key)."""
    from odeplan.data import EpisodeReader

    episode = EpisodeReader(data).episode(0)
    return tuple((k, v) for k, v in ROBUST_NOISE.items() if k in episode.obs and episode.obs[k].size)


def recipe_settings(
    recipe: str, data: Path, mode: str, world_steps: int | None, head_steps: int | None
) -> tuple[dict[str, Any], dict[str, tuple[dict[str, Any], dict[str, Any]]]]:
    """What ``recipe`` sets beyond the size and lr: ``train_world_model``'s keywords, and per
    head (the planner's ``mode`` and 'bc') those of ``IDMTrainConfig`` and of ``IDMConfig``
    besides the mode; each keyword is also the command line's option of that name."""
    from odeplan.idm import IDMTrainConfig

    robust = recipe == "robust"
    noise = _noise_for(data) if robust else ()
    world: dict[str, Any] = {"steps": world_steps} if world_steps else {}
    if robust:
        world.update(std_floor=ROBUST_STD_FLOOR, velocity_units="tau", obs_noise=noise)
    heads = {}
    for head in dict.fromkeys((mode, "bc")):
        train: dict[str, Any] = {"steps": head_steps or (ROBUST_HEAD_STEPS if robust else IDMTrainConfig.steps)}
        config: dict[str, Any] = {}
        if robust:
            train.update(obs_noise=noise, obs_noise_copies=ROBUST_NOISE_COPIES)
            train.update({"plan_dropout": ROBUST_PLAN_DROPOUT} if head != "bc" else {})
            config["members"] = ROBUST_MEMBERS
        heads[head] = (train, config)
    return world, heads


def train_checkpoint(
    folder: Path, data: Path, size: str, lr: float, mode: str, progress: bool,
    world_steps: int | None = None, head_steps: int | None = None, recipe: str = "clean",
    collected: list[str] | None = None,
) -> Path:  # fmt: skip
    """World model and heads on ``data`` into ``folder`` (skipping what exists), trained as
    ``recipe`` says (``recipe_settings``); ``folder/ck``, whose manifest lists the commands
    that made it (``collected``: those that made ``data``)."""
    from odeplan.checkpoint import source_commit
    from odeplan.idm import IDMConfig, IDMTrainConfig
    from odeplan.idm_training import train_idm
    from odeplan.train import train_world_model
    from odeplan.world import ODEWorld

    world_kw, heads = recipe_settings(recipe, data, mode, world_steps, head_steps)
    world_dir = folder / "wm" / "checkpoint"
    commands = [f"odeplan train --data {data} --out {folder / 'wm'} --size {size} --lr {lr:g}{options(world_kw)}"]
    if not world_dir.exists():
        train_world_model(data, folder / "wm", size=size, lr=lr, progress=progress, **world_kw)
    for head, (train_kw, config_kw) in heads.items():
        out = folder / f"idm_{head}"
        commands.append(f"odeplan train-idm --world {world_dir} --data {data} --out {out} --mode {head}"
                        f"{options({**train_kw, **config_kw})}")  # fmt: skip
        if not (out / "checkpoint").exists():
            config = IDMConfig(mode=head, **config_kw)
            train_idm(ODEWorld.load(world_dir), world_dir, data, out, config, IDMTrainConfig(**train_kw), progress)
    ck = folder / "ck"
    for src, dst in [(folder / "wm", "world"), (folder / f"idm_{mode}", f"idm-{mode}"), (folder / "idm_bc", "bc")]:
        (ck / dst).mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "model.safetensors"):
            shutil.copyfile(src / "checkpoint" / name, ck / dst / name)
    manifest = {
        "data": str(data), "size": size, "lr": lr, "mode": mode, "world_steps": world_steps, "head_steps": head_steps,
        "recipe": recipe, "commands": [*(collected or []), *commands],
        "made_by": "odeplan bench suite --prepare (sims.bench.suite.train_checkpoint)", "commit": source_commit(),
    }  # fmt: skip
    (ck / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return ck


def bench_suite(
    suite: str, tasks: str | None, root: str | Path, episodes: int = 50, seed: int = 1000, mode: str = "sequential",
    prepare_size: str | None = None, demos: int = 200, lr: float = 1e-3, progress: bool = True,
    world_steps: int | None = None, head_steps: int | None = None, multitask: bool = False,
    target_noise: float = 0.0, envs: int = 1, recipe: str = "clean", extra_dart: int = 0, settle_frames: int = 0,
) -> dict[str, Any]:  # fmt: skip
    """Success per task of planner, bc and expert (``odeplan bench suite`` JSON), and their means;
    ``envs`` > 1 runs each policy's episodes in that many worker processes (``sims.core.vector``);
    ``recipe``, ``extra_dart`` and ``settle_frames``: how ``prepare_size`` makes a missing checkpoint (``prepare``).

    ``multitask``: also one world model and heads trained on every task's demonstrations
    together (``<root>/multitask``), each task told apart only by its goal observation,
    run on the same seeds (``planner_multitask``, ``bc_multitask``)."""
    from odeplan.episode_writer import merge_files
    from sims.runs import run

    root = Path(root)
    result: dict[str, Any] = {"suite": suite, "episodes": episodes, "seed": seed, "mode": mode, "tasks": {}}
    if prepare_size is not None:
        result["prepare"] = {"size": prepare_size, "demos": demos, "lr": lr, "target_noise": target_noise,
                             "recipe": recipe, "extra_dart": extra_dart, "settle_frames": settle_frames}  # fmt: skip
    for task in suite_tasks(suite, tasks):
        folder = root / task.split(":")[-1]
        ck = folder / "ck"
        if prepare_size is not None:
            ck = prepare(task, folder, demos, prepare_size, lr, mode, progress, world_steps, head_steps, target_noise,
                         recipe, extra_dart, settle_frames)  # fmt: skip
        if not (ck / "world").exists():
            raise MissingCheckpointError(f"no checkpoint for {task} at {ck} (pass --prepare ci|default to make one)")
        row: dict[str, Any] = {}
        for policy in ("planner", "bc", "expert"):
            ck_or_none = None if policy == "expert" else ck
            r = run(task, policy, episodes, seed, ck_or_none, mode, progress=progress, envs=envs)
            row[policy] = r["success_rate"]
            row[f"{policy}_diverged"] = r["diverged"]
            if "return_mean" in r:  # the environment's own return, beside success (Pusher)
                row[f"{policy}_return"] = r["return_mean"]
            if policy == "planner":
                row.update(replan_ms_p50=r["replan_ms_p50"], missed_deadlines=r["missed_deadlines"],
                           faults=r["faults"], realtime_factor=r["realtime_factor"])  # fmt: skip
        result["tasks"][task] = row
        if progress:
            print(f"{task}: " + json.dumps({k: row[k] for k in ("planner", "bc", "expert")}))
    names = list(result["tasks"])
    if multitask and names:
        folder = root / "multitask"
        data = folder / "demos.hdf5"
        if not data.exists():
            sources = [root / t.split(":")[-1] / "demos.hdf5" for t in names]
            missing = [str(s) for s in sources if not s.exists()]
            if missing:
                raise MissingCheckpointError(f"multitask needs every task's demonstrations; missing {missing}")
            merge_files(data, sources)
        ck = train_checkpoint(folder, data, prepare_size or "default", lr, mode, progress, world_steps, head_steps,
                              recipe)  # fmt: skip
        for task in names:
            for policy in ("planner", "bc"):
                r = run(task, policy, episodes, seed, ck, mode, progress=progress, envs=envs)
                result["tasks"][task][f"{policy}_multitask"] = r["success_rate"]
    rows = list(result["tasks"].values())
    policies = ["planner", "bc", "expert"] + (["planner_multitask", "bc_multitask"] if multitask else [])
    result["mean"] = {p: sum(r[p] for r in rows) / len(rows) for p in policies} if rows else {}
    return result
