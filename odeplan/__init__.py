"""odeplan: model-predictive latent planning with ODEWorld.

The world model and the planner live here (torch). Low-level tracking is in
``controllers`` and the MuJoCo tasks in ``sims``; only ``odeplan.cli`` imports
those, lazily, inside the commands that need them.

Where a user starts::

    from odeplan import ODEWorld, Planner, train_world_model, train_idm

    train_world_model("data/push.hdf5", "runs/push", size="default")    # PT-Flow
    world = ODEWorld.load("runs/push/checkpoint")                     # predict, integrate
    planner = Planner.load("runs/push/checkpoint", "runs/idm/checkpoint")
    planner.reset(goal_observation)
    plan = planner.step(observation, time)                            # receding horizon

The names below are imported on first use, so ``import odeplan`` (and its command line)
stays quick and does not load torch until a model is asked for.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from odeplan.exceptions import OdeplanError, UsageError

if TYPE_CHECKING:  # what type checkers and editors see; at run time the names load on first use
    from odeplan.data import Episode, EpisodeReader
    from odeplan.episode_writer import EpisodeWriter
    from odeplan.idm import IDMConfig, IDMTrainConfig, load_idm
    from odeplan.idm_training import train_idm
    from odeplan.planner import Plan, Planner, PlannerConfig
    from odeplan.ptflow import LossConfig, ModelConfig
    from odeplan.solvers import integrate
    from odeplan.train import TrainConfig, Trainer, train_world_model
    from odeplan.world import ODEWorld

__version__ = "0.1.0"

_PUBLIC = {
    "ODEWorld": "odeplan.world",
    "Planner": "odeplan.planner",
    "PlannerConfig": "odeplan.planner",
    "Plan": "odeplan.planner",
    "TrainConfig": "odeplan.train",
    "Trainer": "odeplan.train",
    "train_world_model": "odeplan.train",
    "IDMConfig": "odeplan.idm",
    "IDMTrainConfig": "odeplan.idm",
    "train_idm": "odeplan.idm_training",
    "load_idm": "odeplan.idm",
    "ModelConfig": "odeplan.ptflow",
    "LossConfig": "odeplan.ptflow",
    "integrate": "odeplan.solvers",
    "Episode": "odeplan.data",
    "EpisodeReader": "odeplan.data",
    "EpisodeWriter": "odeplan.episode_writer",
}


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'odeplan' has no attribute {name!r}")


__all__ = [
    "Episode",
    "EpisodeReader",
    "EpisodeWriter",
    "IDMConfig",
    "IDMTrainConfig",
    "LossConfig",
    "ModelConfig",
    "ODEWorld",
    "OdeplanError",
    "Plan",
    "Planner",
    "PlannerConfig",
    "TrainConfig",
    "Trainer",
    "UsageError",
    "__version__",
    "integrate",
    "load_idm",
    "train_idm",
    "train_world_model",
]
