from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import pytest

from sims import scene
from sims.robot import HOME, panda_arm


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


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--slow-seeds", type=int, default=20, help="seeds per task in the slow expert test")


@pytest.fixture()
def slow_seeds(request: pytest.FixtureRequest) -> int:
    return int(request.config.getoption("--slow-seeds"))
