"""``odeplan export``: one plan as one ONNX graph, for a robot's computer without torch.

The graph takes the feature tokens of the observation and of the goal (the state
normalised as the checkpoint's backbone does it), the head's proprioception and the
values its relative targets are measured from, and returns the targets (B, L, dim):
f_dyn encodes z_0 and the goal condition, the fixed Runge–Kutta steps of the head's
solver integrate the latent field to its subgoals (unrolled; the velocity-conditioned
head evaluates v once instead), and the head maps them to targets. Everything else the
runtime needs (the normalisation, the keys it reads, the subgoals' times, the replanning
period) is written into the file's metadata as JSON under ``odeplan``, so that
``odeplan.runtime`` plans from the file alone.

State observations only: a pixel checkpoint's image backbone is not exported yet.
"""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from odeplan.backbones.camera import CameraStateBackbone
from odeplan.backbones.state import StateBackbone
from odeplan.exceptions import UsageError
from odeplan.idm import InverseDynamics, context_features, load_idm
from odeplan.ptflow import inference
from odeplan.solvers import TABLEAUS, integrate
from odeplan.world import ODEWorld

METADATA_KEY = "odeplan"
FORMAT = 1
INPUTS = ("s", "goal", "proprio", "reference")


class PlanGraph(nn.Module):
    """One plan, from tokens to targets, with the head's grid and solver fixed."""

    def __init__(self, world: ODEWorld, idm: InverseDynamics, method: str, step: float) -> None:
        super().__init__()
        if method not in TABLEAUS:
            raise UsageError(f"only fixed-step solvers ({list(TABLEAUS)}) can be exported, got {method!r}")
        self.model, self.idm = world.model, idm
        self.method, self.step = method, step
        cfg = idm.config
        taus = cfg.taus[1:] if cfg.mode == "sequential" else [cfg.single_tau]
        self.points = [0.0, *(float(t) for t in taus)]

    def forward(self, s: torch.Tensor, goal: torch.Tensor, proprio: torch.Tensor, reference: torch.Tensor) -> Any:
        cfg, model = self.idm.config, self.model
        goal = model.masked_goal(goal)  # the head sees the goal as f_dyn does
        if cfg.mode == "bc":
            x = torch.cat([s.flatten(1), goal.flatten(1), proprio], dim=1)
            return self.idm.targets(x, reference)
        z_0, c = model.encode_start(s, goal)  # the state and the goal in one pass of f_dyn
        if cfg.mode == "velocity":
            at_zero = torch.zeros(1, dtype=s.dtype, device=s.device)  # one constant τ: FiLM terms folded
            v = inference.frozen_field(model.velocity, z_0, c, keep=False)(z_0.flatten(1), at_zero)
            feats = torch.cat([z_0.flatten(1), v], dim=1)
        else:
            field = inference.frozen_field(model.velocity, z_0, c, keep=False)  # the [z_0, c] part once
            z = integrate(field, z_0.flatten(1), self.points, self.method, self.step, grad=True, dense=True,
                          check_values=False)  # fmt: skip
            feats = z.transpose(0, 1).flatten(1)  # (B, L·K·D): the current latent and the subgoals
        x = torch.cat([*context_features(cfg, s, goal), feats, proprio], dim=1)
        return self.idm.targets(x, reference)


def metadata(world: ODEWorld, idm: InverseDynamics, method: str, step: float) -> dict[str, Any]:
    """What the runtime needs besides the graph."""
    backbone = world.backbone
    if not isinstance(backbone, StateBackbone):
        raise UsageError("only state checkpoints can be exported for now: this one reads images")
    camera = isinstance(backbone, CameraStateBackbone)
    state = backbone.state if isinstance(backbone, CameraStateBackbone) else backbone
    cfg = idm.config
    return {
        "format": FORMAT,
        "mode": cfg.mode,
        "state": state.state_dict(),
        "reads_camera": camera,  # the graph takes tokens; the frame's estimator runs in torch
        "proprio_keys": list(cfg.proprio_keys),
        "layout": {
            "dim": idm.layout.dim,
            "relative_to": idm.layout.relative_to,
            "relative_dims": idm.layout.relative_dims,
        },
        "taus": [float(t) for t in cfg.taus],
        "horizon_s": world.horizon_s,
        "solver": {"method": method, "step": step},
    }


def export_planner(checkpoint: str | Path, mode: str, out: str | Path) -> Path:
    """Write the ONNX graph of ``checkpoint``'s head ``mode`` (``idm-<mode>/``, or ``bc``)
    with its metadata to ``out``; returns the path."""
    world, idm = load_head(checkpoint, mode)
    if isinstance(world.backbone, CameraStateBackbone):
        raise UsageError(f"{checkpoint} plans from camera frames; its frame estimator is not exported yet, and "
                         "the graph alone would need the object poses a camera robot does not have")  # fmt: skip
    return export_graph(world, idm, out)


def load_head(checkpoint: str | Path, mode: str) -> tuple[ODEWorld, InverseDynamics]:
    """The world model and head ``mode`` of a checkpoint folder, the world set to the head's
    solver (as the planner sets it)."""
    root = Path(checkpoint)
    head = root / ("bc" if mode == "bc" else f"idm-{mode}")
    if not head.is_dir() or not (root / "world").is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise UsageError(f"{root} has no world/ and {head.name}/ to export (folders there: {found})")
    world, idm = ODEWorld.load(root / "world"), load_idm(head, root / "world")
    world.method, world.step = idm.config.method, idm.config.step
    return world, idm


def export_graph(world: ODEWorld, idm: InverseDynamics, out: str | Path) -> Path:
    """Write the plan of ``world`` and ``idm`` (with the solver ``world`` is set to) as ONNX."""
    import onnx

    meta = metadata(world, idm, world.method, world.step)
    graph = PlanGraph(world, idm, world.method, world.step).eval()
    n, c = world.model.config.tokens
    b = 2  # an example batch of 1 would be specialised into the graph
    example = (torch.zeros(b, n, c), torch.zeros(b, n, c), torch.zeros(b, len(idm.proprio_mean)),
               torch.zeros(b, idm.layout.relative_dims))  # fmt: skip
    batch = torch.export.Dim("batch", min=1, max=4096)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():  # the exporter's notes on its own deprecations are not the user's
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                graph, example, input_names=list(INPUTS), output_names=["targets"],
                dynamic_shapes={k: {0: batch} for k in INPUTS}, dynamo=True, verbose=False,
            )  # fmt: skip
    finally:
        quiet.setLevel(level)
    assert program is not None
    model = program.model_proto
    onnx.helper.set_model_props(model, {METADATA_KEY: json.dumps(meta)})
    onnx.save(model, str(tmp))
    tmp.replace(out)  # a cut-off export leaves no half-written file
    return out


def compare_backends(checkpoint: str | Path, mode: str, path: str | Path, samples: int = 8, seed: int = 0) -> float:
    """The largest absolute difference between the targets of the torch graph and of the ONNX
    file at ``path`` on ``samples`` random inputs: tokens of unit spread (the normalised
    state), proprioception around the head's own statistics, references of 0.5 rad spread."""
    import numpy as np

    from odeplan.runtime import OnnxPlanner

    world, idm = load_head(checkpoint, mode)
    graph = PlanGraph(world, idm, world.method, world.step).eval()
    rng = np.random.default_rng(seed)
    n, c = world.model.config.tokens
    proprio_mean, proprio_std = idm.proprio_mean.numpy(), idm.proprio_std.numpy()
    inputs = [
        rng.normal(size=(samples, n, c)),
        rng.normal(size=(samples, n, c)),
        proprio_mean + proprio_std * rng.normal(size=(samples, proprio_mean.shape[0])),
        0.5 * rng.normal(size=(samples, idm.layout.relative_dims)),
    ]
    inputs = [x.astype(np.float32) for x in inputs]
    with torch.inference_mode():
        ours = graph(*(torch.from_numpy(x) for x in inputs)).numpy()
    theirs = OnnxPlanner(path).run_graph(*inputs)
    return float(np.abs(ours - theirs).max())
