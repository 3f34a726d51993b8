"""``--device``: where the networks run. Tested on the CPU: the names resolve, a GPU that is
not there is a clear error before any work, and planning and training on an explicit device
give what they give by default."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.idm import IDMTrainConfig
from odeplan.train import TrainConfig

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here")


def test_device_names_resolve():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(UsageError, match="'tpu'"):
        resolve_device("tpu")
    with pytest.raises(UsageError, match="'meta'"):
        resolve_device("meta")


@no_gpu
def test_a_gpu_that_is_not_there_is_refused_before_any_work():
    with pytest.raises(UsageError, match="sees no GPU"):
        resolve_device("cuda")
    with pytest.raises(UsageError, match="sees no GPU"):
        TrainConfig(device="cuda")
    with pytest.raises(UsageError, match="sees no GPU"):
        IDMTrainConfig(device="cuda:1")


@no_gpu
def test_the_command_line_says_so_in_one_line(capsys):
    from odeplan.cli import main

    assert main(["run", "--task", "push", "--episodes", "1", "--device", "cuda", "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "sees no GPU" in err and "Traceback" not in err


def test_planning_on_an_explicit_device_gives_the_default_targets():
    from odeplan.planner import Planner
    from sims import registry
    from sims.runs import default_checkpoint

    root = default_checkpoint("push")
    env = registry.make_env("push")
    obs = env.reset(1000)
    assert env.goal is not None
    goal = env.goal.observation()
    env.close()
    for mode in ("sequential", "velocity", "bc"):
        head = root / ("bc" if mode == "bc" else f"idm-{mode}")
        default = Planner.load(root / "world", head)
        explicit = Planner.load(root / "world", head, device="auto")
        assert explicit.world.device == explicit.device == resolve_device("auto")
        a, b = default.plan(obs, goal=goal), explicit.plan(obs, goal=goal)
        assert np.allclose(a.targets, b.targets, atol=1e-5)
    with pytest.raises(UsageError, match="'tpu'"):
        Planner.load(root / "world", root / "idm-velocity", device="tpu")
