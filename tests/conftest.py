from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # one core per test worker (``pytest -n``): a worker's torch would otherwise start a
    # thread per core, and the workers' threads would crowd one another's timed plans
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import mujoco
import pytest

from sims.panda import scene
from sims.panda.robot import HOME, panda_arm


@pytest.fixture(scope="session")
def panda_model() -> mujoco.MjModel:
    """The Panda on an empty table (no task objects)."""
    return scene.build_model("test")


@pytest.fixture()
def panda(panda_model: mujoco.MjModel):
    """(model, data, arm) with the arm at HOME, at rest."""
    data = mujoco.MjData(panda_model)
    data.qpos[:7] = HOME
    data.qpos[7:9] = 0.04
    mujoco.mj_forward(panda_model, data)
    return panda_model, data, panda_arm(panda_model)


MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``pytest -n auto``: one worker per core this process may use, at most ``MAX_WORKERS``
    (several tests start worker processes of their own: the vectorised loop, two-process
    training)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cores))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--slow-seeds", type=int, default=20, help="seeds per task in the slow expert test")


@pytest.fixture()
def slow_seeds(request: pytest.FixtureRequest) -> int:
    return int(request.config.getoption("--slow-seeds"))


def train_tiny_checkpoint(data, root, head: str, steps: int = 20):
    """``root/ck`` (world/, idm-<head>/, bc/) trained on ``data`` through the CLI, at a tiny size:
    the chain a user runs after ``collect``, short enough for CI."""
    from odeplan.cli import main

    assert main(["train", "--data", str(data), "--out", str(root / "wm"), "--size", "ci", "--steps", str(steps),
                 "--quiet"]) == 0  # fmt: skip
    ck = root / "ck"
    heads = {"world": root / "wm"}
    for mode, folder in ((head, f"idm-{head}"), ("bc", "bc")):
        heads[folder] = root / mode
        assert main(["train-idm", "--world", str(root / "wm" / "checkpoint"), "--data", str(data), "--out",
                     str(root / mode), "--mode", mode, "--steps", str(steps), "--quiet"]) == 0  # fmt: skip
    for folder, run in heads.items():
        (ck / folder).mkdir(parents=True)
        for name in ("config.json", "model.safetensors"):
            (ck / folder / name).write_bytes((run / "checkpoint" / name).read_bytes())
    return ck


@pytest.fixture()
def tiny_checkpoint():
    """``train_tiny_checkpoint`` for tests that run the whole chain."""
    return train_tiny_checkpoint
