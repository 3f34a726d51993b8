"""What drives the arm in closed loop: the scripted expert, the ODEWorld planner or a
behaviour-cloning head, behind one protocol.

A driver is asked for a decision when it is ``due`` and handed the newest observation
only then; between decisions the loop reads its ``target`` at every control step.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sims.core.goal import Goal
from sims.exceptions import MissingCheckpointError, SimConfigError

POLICIES = ("planner", "bc", "expert", "open-loop")


class Driver(Protocol):
    """Decisions from observations, targets at any time (the environment's target layout)."""

    name: str

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None: ...
    def due(self, time: float) -> bool: ...
    def step(self, obs: dict[str, np.ndarray], time: float) -> None: ...
    def target(self, time: float) -> np.ndarray: ...
    def report(self) -> dict[str, Any]: ...
    def defer(self, time: float) -> None: ...
    def set_goal(self, goal: Goal) -> None: ...


class ExpertDriver:
    """The environment's scripted expert (the oracle), asked once per frame."""

    name = "expert"

    def __init__(self, env: Any) -> None:
        self.env = env
        self.period = env.frame_steps * env.control_dt
        self.action = np.zeros(0)
        self.next = 0.0

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.next = self.env.time

    def due(self, time: float) -> bool:
        return time >= self.next - 1e-9

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        self.action = np.asarray(self.env.expert_target(obs), dtype=np.float64)
        self.next += self.period

    def target(self, time: float) -> np.ndarray:
        return self.action

    def report(self) -> dict[str, Any]:
        return {}

    def defer(self, time: float) -> None:
        self.next = time + self.period

    def set_goal(self, goal: Goal) -> None:
        pass  # the expert reads the goal (a target region, a plate) from the state it observes


class PlannerDriver:
    """An ``odeplan.Planner`` (ODEWorld plans, or the behaviour-cloning head)."""

    def __init__(self, planner: Any, name: str = "planner") -> None:
        self.planner, self.name = planner, name

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.planner.reset(goal.observation())

    def due(self, time: float) -> bool:
        return bool(self.planner.due(time))

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        self.planner.step(obs, time)

    def target(self, time: float) -> np.ndarray:
        return np.asarray(self.planner.target(time))[0]

    def report(self) -> dict[str, Any]:
        p = self.planner
        return {"replan_ms": list(p.latencies_ms), "missed_deadlines": int(p.missed_deadlines)}

    def defer(self, time: float) -> None:
        self.planner.next_replan = time + self.planner.period_s

    def set_goal(self, goal: Goal) -> None:
        """A new goal; the plan in force runs on until the next replan."""
        self.planner.set_goal(goal.observation())

    def preview(self) -> Any:
        """The plan in force, for videos."""
        return self.planner.active


class Labelled:
    """One driver acts (``learner``), another labels (``labeller``, the scripted expert): the
    episode goes where the learner takes it and its recording holds the labeller's targets at
    the states the learner reached (DAgger). Both are asked for a decision when due.

    ``takeover_s`` [s of simulated time]: from then on the labeller acts too, so the episode
    finishes as the expert would from wherever the learner had taken it (a demonstration that
    passes through the learner's own states; its labels are the labeller's throughout)."""

    def __init__(self, learner: Driver, labeller: Driver, takeover_s: float = float("inf")) -> None:
        self.learner, self.labeller = learner, labeller
        self.takeover_s = takeover_s
        self.name = f"{learner.name} labelled by {labeller.name}"

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.labeller.reset(obs, goal)
        self.learner.reset(obs, goal)

    def due(self, time: float) -> bool:
        return self.learner.due(time) or self.labeller.due(time)

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        if self.labeller.due(time):
            self.labeller.step(obs, time)
        if self.learner.due(time):
            self.learner.step(obs, time)

    def target(self, time: float) -> np.ndarray:
        return self.labeller.target(time) if time >= self.takeover_s else self.learner.target(time)

    def label(self, time: float) -> np.ndarray:
        return np.asarray(self.labeller.target(time), dtype=np.float64)

    def report(self) -> dict[str, Any]:
        return self.learner.report()

    def defer(self, time: float) -> None:
        self.learner.defer(time)
        if self.labeller.due(time):
            self.labeller.defer(time)

    def set_goal(self, goal: Goal) -> None:
        self.learner.set_goal(goal)
        self.labeller.set_goal(goal)


def shipped_checkpoint(name: str, obs: str = "state") -> Path:
    """The checkpoint folder shipped with odeplan as ``<name>-<obs>``."""
    import odeplan

    path = Path(odeplan.__file__).parent / "checkpoints" / f"{name}-{obs}"
    if not (path / "world").exists():
        raise MissingCheckpointError(
            f"odeplan ships no {obs} checkpoint named {name!r} (looked in {path}); pass --checkpoint DIR"
        )
    return path


def checkpoint_obs(checkpoint: str | Path) -> str:
    """'state' or 'pixels': what the world model of a checkpoint folder reads."""
    config = Path(checkpoint) / "world" / "config.json"
    if not config.exists():
        raise MissingCheckpointError(
            f"no world model at {config.parent}: a checkpoint folder holds world/, idm-<mode>/ and bc/"
        )
    return "state" if json.loads(config.read_text())["backbone"].get("kind") == "state" else "pixels"


PLANNER_MODES = ("sequential", "single", "velocity")  # odeplan.idm.MODES but bc; not imported: that needs torch


def checkpoint_mode(checkpoint: str | Path | None) -> str:
    """The head a checkpoint folder plans with when no mode is named: its manifest's ``mode``
    (the one its report-seed figures were measured with; Push plans best from its velocity
    head, Pusher from its sequential one), else ``velocity`` where that head exists, else its
    only ``idm-<mode>/`` folder, else ``velocity`` (the head's absence is then reported)."""
    if checkpoint is None:
        return "velocity"
    root = Path(checkpoint)
    manifest = root / "manifest.json"
    if manifest.exists():
        mode = json.loads(manifest.read_text()).get("mode")
        if mode is not None:
            if mode not in PLANNER_MODES:
                raise SimConfigError(f"{manifest}: mode must be one of {PLANNER_MODES}, got {mode!r}")
            return str(mode)
    present = [m for m in PLANNER_MODES if (root / f"idm-{m}").is_dir()]
    return "velocity" if "velocity" in present or len(present) != 1 else present[0]


def checkpoint_image_size(checkpoint: str | Path) -> int:
    """The side [pixels] of the camera frames a checkpoint's world model reads; 0 for a state model."""
    if checkpoint_obs(checkpoint) == "state":
        return 0
    world = Path(checkpoint) / "world"
    backbone = json.loads((world / "config.json").read_text())["backbone"]
    if backbone.get("kind") == "camera_state":
        estimator = json.loads((world / str(backbone.get("estimator", "camera")) / "config.json").read_text())
        return int(estimator["camera"]["image_size"])
    return 64  # the image backbones (convolutional, DINOv2) are trained on 64×64 frames here


def make_driver(
    policy: str, env: Any, checkpoint: str | Path | None, mode: str | None = None, backend: str = "torch",
    device: str = "cpu", **planner_kw: Any,
) -> tuple[Driver, Any]:  # fmt: skip
    """(driver, its world model or None) for ``policy`` (one of POLICIES). ``checkpoint``: a
    folder with ``world/`` and a head folder per mode (``idm-<mode>/``, ``bc/``); the expert
    needs ``env`` only; ``backend``: 'torch' or 'onnxruntime' (the ``onnx`` extra); ``device``:
    where the torch networks run ('cpu', 'cuda', 'auto')."""
    if policy not in POLICIES:
        raise SimConfigError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy == "expert":
        return ExpertDriver(env), None
    if checkpoint is None:
        raise MissingCheckpointError(f"policy {policy!r} needs a checkpoint folder (--checkpoint DIR)")
    from odeplan.planner import Planner, PlannerConfig

    root = Path(checkpoint)
    head = root / ("bc" if policy == "bc" else f"idm-{mode or checkpoint_mode(root)}")
    if not head.exists():
        raise MissingCheckpointError(f"no head for policy {policy!r} at {head}; make one with odeplan train-idm")
    config = PlannerConfig(open_loop=policy == "open-loop", **planner_kw)
    planner = Planner.load(root / "world", head, config, backend, device)
    return PlannerDriver(planner, policy), planner.world
