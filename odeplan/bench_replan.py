"""``odeplan bench replan``: how fast a plan is made, stage by stage.

One replan = encode the observation and goal (image backbone for pixels, then
f_dyn), integrate the latent field to the head's subgoals, and run the
inverse-dynamics head; ``decode`` (g_dyn, and g_obs for pixels) is timed too but
is only needed for pictures of the plan. Timed on one CPU thread, at batch 1 and
batch 64, for several latent sizes and solver step counts; the same models are
also rolled out with the discrete next-step predictor to the same horizon (one
step per 20 Hz frame) in the same run. Timing does not depend on the weights,
so the models here are freshly initialised at the sizes of the trained ones.

``bench_checkpoint`` times a trained checkpoint instead, every head it holds, from a real
observation dict of its task to targets, as the closed loop calls ``plan`` and ``step``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odeplan.backbones.conv import ConvBackbone, ConvConfig
from odeplan.backbones.state import StateBackbone
from odeplan.exceptions import UsageError
from odeplan.idm import TARGET_DIM, IDMConfig, InverseDynamics
from odeplan.planner import Planner, PlannerConfig
from odeplan.ptflow import ModelConfig, PTFlow, inference
from odeplan.world import ODEWorld

HORIZON_S = 2.5
FRAME_S = 0.05


def _world(obs: str, latent: int, state_dim: int, objective: str = "first_order") -> ODEWorld:
    backbone: Any
    if obs == "pixels":
        backbone = ConvBackbone(ConvConfig(image_size=64)).eval()
    else:
        backbone = StateBackbone([f"x{i}" for i in range(1)], np.zeros(state_dim), np.ones(state_dim))
    model = PTFlow(ModelConfig(tokens=backbone.tokens, latent_dim=latent)).eval()
    return ODEWorld(model, backbone, HORIZON_S, objective=objective, frame_tau=FRAME_S / HORIZON_S)


def _planner(world: ODEWorld, steps: int, mode: str = "sequential") -> Planner:
    config = IDMConfig(mode=mode)
    latent = world.model.config.latent_tokens * world.model.config.latent_dim
    n, c = world.model.config.tokens
    in_dim = 2 * n * c + latent * (1 + config.subgoals) + 9  # s_t and goal tokens, latents, proprioception
    out = (config.subgoals + 1, TARGET_DIM)
    stats = {
        "in_mean": np.zeros(in_dim), "in_std": np.ones(in_dim), "out_mean": np.zeros(out), "out_std": np.ones(out),
        "proprio_mean": np.zeros(9), "proprio_std": np.ones(9),
    }  # fmt: skip
    horizon_tau = config.spacing * config.subgoals
    return Planner(world, InverseDynamics(config, in_dim, stats).eval(), PlannerConfig(step=horizon_tau / steps))


def _observation(obs: str, batch: int, rng: np.random.Generator, state_dim: int) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "joint_states": rng.normal(size=(batch, 7)),
        "gripper_states": rng.normal(size=(batch, 2)),
    }
    if obs == "pixels":
        out["agentview_rgb"] = rng.integers(0, 255, (batch, 64, 64, 3), dtype=np.uint8)
    else:
        out["x0"] = rng.normal(size=(batch, state_dim)).astype(np.float32)
    return out


def torch_op_us(repeats: int = 300) -> float:
    """This machine's cost of one small tensor operation [µs], median over ``repeats``: a chain
    of the operations a plan is made of at batch 1 (a 1×256 by 256×256 product with its bias,
    the two operations of the head's exact GELU), on the calling thread. A plan's time at batch
    1 is mostly its count of such operations, so its time over this figure compares machines
    that differ several times in speed (a figure from another machine is not a baseline)."""
    gen = torch.Generator().manual_seed(0)
    w, b = torch.randn(256, 256, generator=gen) / 16, torch.randn(256, generator=gen)
    x = torch.randn(1, 256, generator=gen)
    samples = []
    with torch.inference_mode():
        for k in range(repeats + 10):
            start = time.perf_counter()
            h = x
            for _ in range(4):
                u = torch.addmm(b, h, w)
                h = torch.addcmul(u, u, torch.erf(u))
            if k >= 10:  # warm-up
                samples.append((time.perf_counter() - start) * 1e6 / 12)
    return float(np.median(samples))


def head_floor(idm: InverseDynamics, repeats: int = 1000) -> dict[str, float]:
    """The least a backend can take for the head's own products at batch 1: its weights in MB
    and the median [µs] of one pass of numpy's matrix-vector products over them (every member's
    layers, with their biases; no activations, no standardisation). At batch 1 each weight is
    read once per plan and used once, so the products are bound by how fast the weights stream
    into the core, and no graph runtime does them in much less than this."""
    layers = [
        (m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
        for member in idm.members
        for m in member.modules()
        if isinstance(m, torch.nn.Linear)
    ]
    depth = len(layers) // len(idm.members)
    x = np.random.default_rng(0).normal(size=(1, idm.in_dim)).astype(np.float32)
    samples = []
    for k in range(repeats + 20):
        start = time.perf_counter()
        for first in range(0, len(layers), depth):
            h = x
            for w, b in layers[first : first + depth]:
                h = h @ w + b
        if k >= 20:  # warm-up, and the weights into whichever cache holds them
            samples.append((time.perf_counter() - start) * 1e6)
    mb = sum(w.nbytes + b.nbytes for w, b in layers) / 1e6
    return {"head_weights_mb": mb, "head_floor_us": float(np.median(samples))}


def time_planner(planner: Planner, obs: str, batch: int, repeats: int, decode: bool = False) -> dict[str, float]:
    """Median and p99 [ms] of each stage over ``repeats`` plans."""
    rng = np.random.default_rng(0)
    state_dim = int(planner.world.backbone.tokens[1])
    observation = _observation(obs, batch, rng, state_dim)
    goal = _observation(obs, batch, rng, state_dim)
    planner.config = dataclasses.replace(planner.config, decode=decode)
    stages: dict[str, list[float]] = {}
    for k in range(repeats + 3):
        plan = planner.plan(observation, goal)
        if k >= 3:  # warm-up
            for name, ms in plan.timing_ms.items():
                stages.setdefault(name, []).append(ms)
    if decode and obs == "pixels":  # decoded tokens to pixels, as a video of the plan would
        images = []
        for _ in range(repeats):
            start = time.perf_counter()
            with torch.inference_mode():
                assert plan.decoded is not None
                planner.world.backbone.decode(plan.decoded.flatten(0, 1))
            images.append((time.perf_counter() - start) * 1e3)
        stages["decode"] = [a + b for a, b in zip(stages["decode"], images, strict=False)]
    out = {f"{name}_ms_p50": float(np.median(v)) for name, v in stages.items()}
    out["replan_ms_p50"] = out.pop("total_ms_p50")
    out["replan_ms_p99"] = float(np.percentile(stages["total"], 99))
    return out


def bench_replan(
    latents: tuple[int, ...] = (32, 64, 128), solver_steps: tuple[int, ...] = (1, 2, 5),
    batches: tuple[int, ...] = (1, 64), obs_kinds: tuple[str, ...] = ("pixels", "state"), repeats: int = 50,
    progress: bool = True, state_dim: int = 16,
) -> dict[str, Any]:  # fmt: skip
    """Rows of figures per (obs, latent, steps, batch) and the headline keys at the default size
    (pixels, latent 64, 2 RK4 steps over the 0.25 horizon as the shipped heads plan, batch 1).
    ``state_dim``: the size of the state observation of the state rows (the command line
    passes the one of the checkpoint it runs in closed loop)."""
    from tqdm import tqdm

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        grid = [(o, d, n, b) for o in obs_kinds for d in latents for n in solver_steps for b in batches]
        for obs, latent, steps, batch in tqdm(grid, desc="bench replan", disable=not progress):
            torch.manual_seed(0)
            world = _world(obs, latent, state_dim)
            ode = time_planner(_planner(world, steps), obs, batch, repeats if batch == 1 else max(5, repeats // 5))
            discrete_world = ODEWorld(world.model, world.backbone, HORIZON_S, objective="discrete",
                                      frame_tau=FRAME_S / HORIZON_S)  # fmt: skip
            disc = time_planner(_planner(discrete_world, steps), obs, batch, repeats if batch == 1 else 5)
            rows.append({
                "obs": obs, "latent_dim": latent, "solver_steps": steps, "batch": batch,
                **ode, "discrete_replan_ms_p50": disc["replan_ms_p50"],
                "discrete_over_ode": disc["replan_ms_p50"] / ode["replan_ms_p50"],
                "replans_per_s": 1e3 * batch / ode["replan_ms_p50"],
            })  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    head = next(
        (r for r in rows if (r["obs"], r["latent_dim"], r["solver_steps"], r["batch"]) == ("pixels", 64, 2, 1)),
        rows[0],
    )
    return {
        "replan_ms_p50": head["replan_ms_p50"],
        "replan_ms_p99": head["replan_ms_p99"],
        "discrete_over_ode": head["discrete_over_ode"],
        "headline": {k: head[k] for k in ("obs", "latent_dim", "solver_steps", "batch")},
        "rows": rows,
    }


class NetworkClock:
    """Wall time spent inside the networks' evaluations, so that the rest of a plan's time can
    be told apart: Python, tensor glue and the framework. The modules' forward passes are
    timed by hooks, and the inference forms a plan calls instead of some of them
    (``odeplan.ptflow.inference``: f_dyn's, v_θ's evaluations, the head's) by wrappers put in
    place until ``close``; a span inside another (a form inside its module's forward) counts
    once."""

    def __init__(self, modules: list[torch.nn.Module]) -> None:
        self.seconds = 0.0
        self._depth, self._start = 0, 0.0
        self.handles = []
        for m in modules:
            self.handles.append(m.register_forward_pre_hook(lambda *_: self._enter()))
            self.handles.append(m.register_forward_hook(lambda *_: self._leave()))
        self._originals = {name: getattr(inference, name) for name in ("encode", "head_targets", "frozen_field")}
        if modules:
            inference.encode = self._timed(self._originals["encode"])
            inference.head_targets = self._timed(self._originals["head_targets"])
            make_field = self._originals["frozen_field"]
            inference.frozen_field = lambda *a, **k: self._timed(make_field(*a, **k))

    def _enter(self) -> None:
        if self._depth == 0:
            self._start = time.perf_counter()
        self._depth += 1

    def _leave(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._start

    def _timed(self, function: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._enter()
            try:
                return function(*args, **kwargs)
            finally:
                self._leave()

        return timed

    def close(self) -> None:
        for h in self.handles:
            h.remove()
        for name, function in self._originals.items():
            setattr(inference, name, function)


def _networks(planner: Planner) -> list[torch.nn.Module]:
    """The top-level networks a plan evaluates: backbone (pixels) or a camera checkpoint's object
    estimator, f_dyn, g_dyn, v_θ, the head."""
    model = planner.world.model
    nets = [model.encoder, model.decoder, model.velocity, *planner.idm.children()]
    backbone = planner.world.backbone
    if isinstance(backbone, torch.nn.Module):
        nets.append(backbone)
    estimator = getattr(backbone, "estimator", None)  # CameraStateBackbone: frames to object poses
    if isinstance(estimator, torch.nn.Module):
        nets.append(estimator)
    return nets


def _stack(observation: dict[str, np.ndarray], batch: int) -> dict[str, np.ndarray]:
    return {k: np.repeat(np.asarray(v)[None], batch, axis=0) for k, v in observation.items()}


def time_checkpoint_head(
    planner: Any, observation: dict[str, np.ndarray], goal: dict[str, np.ndarray],
    batches: tuple[int, ...] = (1, 8, 64), repeats: int = 200,
) -> dict[str, Any]:  # fmt: skip
    """A trained planner timed as the closed loop uses it, from the observation dict to targets,
    on the calling thread: ``plan`` per stage (p50, p99) at each batch size toward a goal
    given to ``reset`` (encoded once, as in an episode), with the share of its time outside the
    networks' own forward passes, and ``step`` (one replan per call, as when one is due every
    Δτ) at batch 1."""
    rows = []
    clock = NetworkClock(_networks(planner) if isinstance(planner, Planner) else [])  # ONNX: one graph
    try:
        for batch in batches:
            obs = _stack(observation, batch)
            planner.reset(_stack(goal, batch))  # the goal encoded once, as an episode does
            n = repeats if batch == 1 else max(10, repeats // (4 * batch) + 10)
            stages: dict[str, list[float]] = {}
            outside = []
            for k in range(n + 5):
                clock.seconds = 0.0
                plan = planner.plan(obs)
                if k >= 5:  # warm-up
                    for name, ms in plan.timing_ms.items():
                        stages.setdefault(name, []).append(ms)
                    outside.append(1.0 - clock.seconds * 1e3 / plan.timing_ms["total"])
            row: dict[str, Any] = {"batch": batch}
            for name, v in stages.items():
                row[f"{name}_ms_p50"], row[f"{name}_ms_p99"] = float(np.median(v)), float(np.percentile(v, 99))
            row["outside_networks_share"] = float(np.median(outside)) if clock.handles else None
            row["replans_per_s"] = 1e3 * batch / row["total_ms_p50"]
            rows.append(row)
    finally:
        clock.close()
    planner.reset(goal)
    period = planner.period_s
    steps = []
    for k in range(repeats + 5):
        start = time.perf_counter()
        planner.step(observation, k * period)  # a plan is due at every call
        if k >= 5:
            steps.append((time.perf_counter() - start) * 1e3)
    return {"plan": rows, "step_ms_p50": float(np.median(steps)), "step_ms_p99": float(np.percentile(steps, 99))}


def bench_checkpoint(
    checkpoint: str | Path, observation: dict[str, np.ndarray], goal: dict[str, np.ndarray],
    modes: tuple[str, ...] | None = None, batches: tuple[int, ...] = (1, 8, 64), repeats: int = 200,
    progress: bool = True, onnx: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Every head of a trained checkpoint (``idm-<mode>/``, ``bc/``) timed on one thread by
    ``time_checkpoint_head`` from a real observation and goal of its task; with ``onnx``,
    each head exported and timed again on ONNX Runtime (``odeplan.runtime``, numpy only
    around the graph; a camera checkpoint's estimator stays in torch), in the same run;
    ``torch_op_us``, the machine's cost of one small operation, to read the figures against;
    and per head its ``head_floor`` (its weights' size and the time of their bare products)."""
    from tqdm import tqdm

    root = Path(checkpoint)
    heads = [p.name for p in sorted(root.iterdir()) if p.name.startswith("idm-") or p.name == "bc"]
    if modes:
        heads = [h for h in heads if h.removeprefix("idm-") in modes]
    if not heads:
        raise UsageError(f"{root} holds no head (idm-<mode>/ or bc/) to time")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict[str, Any] = {"checkpoint": str(root), "threads": 1, "heads": {}}
    try:
        out["torch_op_us"] = torch_op_us()
        for head in tqdm(heads, desc="bench replan (checkpoint)", disable=not progress):
            planner = Planner.load(root / "world", root / head)
            out["heads"][head] = time_checkpoint_head(planner, observation, goal, batches, repeats)
            out["heads"][head].update(head_floor(planner.idm))
            if onnx:
                out["heads"][f"{head} (onnxruntime)"] = _time_onnx(root, head, observation, goal, batches, repeats)
    finally:
        torch.set_num_threads(threads)
    return out


def _time_onnx(
    root: Path, head: str, observation: dict[str, np.ndarray], goal: dict[str, np.ndarray],
    batches: tuple[int, ...], repeats: int,
) -> dict[str, Any]:  # fmt: skip
    import tempfile

    from odeplan.backbones.camera import CameraStateBackbone
    from odeplan.export import export_planner
    from odeplan.runtime import OnnxPlanner

    planner = Planner.load(root / "world", root / head)
    if isinstance(planner.world.backbone, CameraStateBackbone):  # the estimator in torch, the plan on the graph
        planner = Planner.load(root / "world", root / head, backend="onnxruntime")
        return time_checkpoint_head(planner, observation, goal, batches, repeats)
    with tempfile.TemporaryDirectory(prefix="odeplan-bench-") as folder:
        path = export_planner(root, head.removeprefix("idm-"), Path(folder) / "plan.onnx")
        return time_checkpoint_head(OnnxPlanner(path), observation, goal, batches, repeats)
