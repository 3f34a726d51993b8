"""``odeplan bench suite``: planner, behaviour cloning and the expert over a benchmark's tasks.

For every task of the suite (Meta-World's six by default, or Gymnasium's Pusher-v5) the checkpoint folder
``<root>/<task>/ck`` (``world/``, ``idm-<mode>/``, ``bc/``) is run in closed loop on
the same seeds for the ODEWorld planner, the behaviour-cloning head and the scripted
expert. With ``prepare`` a missing folder is made first by the project's own commands,
the same for every task (nothing task-specific): ``collect`` expert demonstrations,
``train`` the world model, ``train-idm`` the planner's head and the baseline's.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from sims.exceptions import MissingCheckpointError
from sims.registry import suite_tasks


def prepare(
    task: str, folder: Path, demos: int, size: str, lr: float, mode: str, progress: bool,
    world_steps: int | None = None, head_steps: int | None = None, target_noise: float = 0.0,
) -> Path:  # fmt: skip
    """Make ``folder/ck`` for ``task`` as ``odeplan collect``, ``train`` and ``train-idm`` do
    (state observations; stages already done are skipped, so an interrupted run resumes)."""
    from sims.runs import collect

    data = folder / "demos.hdf5"
    folder.mkdir(parents=True, exist_ok=True)
    collect(task, demos, data, image_size=0, progress=progress, target_noise=target_noise)
    return train_checkpoint(folder, data, size, lr, mode, progress, world_steps, head_steps)


def train_checkpoint(
    folder: Path, data: Path, size: str, lr: float, mode: str, progress: bool,
    world_steps: int | None = None, head_steps: int | None = None,
) -> Path:  # fmt: skip
    """World model and heads on ``data`` into ``folder`` (skipping what exists); ``folder/ck``."""
    from odeplan.checkpoint import source_commit
    from odeplan.idm import IDMConfig, IDMTrainConfig
    from odeplan.idm_training import train_idm
    from odeplan.train import train_world_model
    from odeplan.world import ODEWorld

    world_dir = folder / "wm" / "checkpoint"
    if not world_dir.exists():
        train_world_model(data, folder / "wm", size=size, steps=world_steps, lr=lr, progress=progress)
    for head in dict.fromkeys((mode, "bc")):
        out = folder / f"idm_{head}"
        if not (out / "checkpoint").exists():
            train = IDMTrainConfig(steps=head_steps) if head_steps else IDMTrainConfig()
            train_idm(ODEWorld.load(world_dir), world_dir, data, out, IDMConfig(mode=head), train, progress)
    ck = folder / "ck"
    for src, dst in [(folder / "wm", "world"), (folder / f"idm_{mode}", f"idm-{mode}"), (folder / "idm_bc", "bc")]:
        (ck / dst).mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "model.safetensors"):
            shutil.copyfile(src / "checkpoint" / name, ck / dst / name)
    manifest = {
        "data": str(data), "size": size, "lr": lr, "mode": mode, "world_steps": world_steps, "head_steps": head_steps,
        "made_by": "odeplan bench suite --prepare (sims.bench.suite.train_checkpoint)", "commit": source_commit(),
    }  # fmt: skip
    (ck / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return ck


def bench_suite(
    suite: str, tasks: str | None, root: str | Path, episodes: int = 50, seed: int = 1000, mode: str = "sequential",
    prepare_size: str | None = None, demos: int = 200, lr: float = 1e-3, progress: bool = True,
    world_steps: int | None = None, head_steps: int | None = None, multitask: bool = False,
    target_noise: float = 0.0, envs: int = 1,
) -> dict[str, Any]:  # fmt: skip
    """Success per task of planner, bc and expert (``odeplan bench suite`` JSON), and their means;
    ``envs`` > 1 runs each policy's episodes in that many worker processes (``sims.core.vector``).

    ``multitask``: also one world model and heads trained on every task's demonstrations
    together (``<root>/multitask``), each task told apart only by its goal observation,
    run on the same seeds (``planner_multitask``, ``bc_multitask``)."""
    from odeplan.episode_writer import merge_files
    from sims.runs import run

    root = Path(root)
    result: dict[str, Any] = {"suite": suite, "episodes": episodes, "seed": seed, "mode": mode, "tasks": {}}
    if prepare_size is not None:
        result["prepare"] = {"size": prepare_size, "demos": demos, "lr": lr, "target_noise": target_noise}
    for task in suite_tasks(suite, tasks):
        folder = root / task.split(":")[-1]
        ck = folder / "ck"
        if prepare_size is not None:
            ck = prepare(task, folder, demos, prepare_size, lr, mode, progress, world_steps, head_steps, target_noise)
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
        ck = train_checkpoint(folder, data, prepare_size or "default", lr, mode, progress, world_steps, head_steps)
        for task in names:
            for policy in ("planner", "bc"):
                r = run(task, policy, episodes, seed, ck, mode, progress=progress, envs=envs)
                result["tasks"][task][f"{policy}_multitask"] = r["success_rate"]
    rows = list(result["tasks"].values())
    policies = ["planner", "bc", "expert"] + (["planner_multitask", "bc_multitask"] if multitask else [])
    result["mean"] = {p: sum(r[p] for r in rows) / len(rows) for p in policies} if rows else {}
    return result
