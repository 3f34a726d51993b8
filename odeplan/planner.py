"""The planner: observation and goal → latent subgoals → proprioceptive targets.

``Planner.plan`` is one plan: encode the observation (s_0) and the goal, integrate
the latent field from z_0 = f_dyn(s_0; s_0) over the head's τ grid, and turn the
subgoals into targets with the inverse-dynamics head. ``Planner.step`` is the
receding-horizon form used in closed loop:

- a new plan is made every ``replan_dtau`` of normalised time (0.05, i.e.
  0.125 s at a 2.5 s horizon) from the newest observation;
- its compute time δ is measured; the plan takes effect δ after its observation
  (until then the previous plan keeps serving targets, so the control loop never
  waits), and a plan slower than the replanning period counts as a missed deadline;
- a plan's targets are stamped with absolute times, so the plan in force at t + δ serves
  the target it planned for t + δ: latency is accounted for without moving the grid.
  (``compensate_latency`` integrates the grid ahead by the running estimate of δ instead;
  the heads then see a latent from later than their proprioception, and under 0.1 s of
  extra latency Push fell from 15/20 to 6/20 and PickPlace from 19/20 to 0/20 with it, on
  choice seeds: off by default);
- a new plan is warm-started from the previous one: its targets are blended into
  the previous plan's over ``blend_s`` so the tracker sees no jump at a replan;
- ``Plan.target_at(t)`` serves targets at any time, linearly interpolated between
  the subgoals' times (held after the last).

Everything is batched: observations with a leading axis B plan for B environments.
Times are in seconds; τ = t / horizon_s.
"""

from __future__ import annotations

import time as _time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.idm import InverseDynamics, context_features, load_idm, plan_features, proprio
from odeplan.receding import Plan, PlannerConfig, RecedingHorizon
from odeplan.world import ODEWorld

__all__ = ["Plan", "Planner", "PlannerConfig"]


class Planner(RecedingHorizon):
    """ODEWorld + inverse-dynamics head; see the module docstring."""

    def __init__(
        self, world: ODEWorld, idm: InverseDynamics, config: PlannerConfig | None = None, backend: str = "torch",
        device: str | torch.device = "cpu",
    ) -> None:  # fmt: skip
        self.device = resolve_device(device)
        if backend == "onnxruntime" and self.device.type != "cpu":
            raise UsageError(f"the onnxruntime backend plans on the CPU here; got device {str(self.device)!r}")
        self.world, self.idm = world.to(self.device), idm.to(self.device)
        self.config = config or PlannerConfig()
        world.method = self.config.method or idm.config.method
        world.step = self.config.step or idm.config.step
        self.period_s = self.config.replan_dtau * world.horizon_s
        self.graph: Any = None  # the ONNX Runtime planner that computes the plans (backend "onnxruntime")
        if backend == "onnxruntime":
            self.graph = _onnx_graph(world, idm, self.config)
        elif backend != "torch":
            raise UsageError(f"backend must be 'torch' or 'onnxruntime', got {backend!r}")
        self.reset()

    @staticmethod
    def load(
        world_dir: str | Path, idm_dir: str | Path, config: PlannerConfig | None = None, backend: str = "torch",
        device: str | torch.device = "cpu",
    ) -> Planner:  # fmt: skip
        return Planner(ODEWorld.load(world_dir), load_idm(idm_dir, world_dir), config, backend, device)

    @property
    def mode(self) -> str:
        return self.idm.config.mode

    def reset(self, goal: Mapping[str, np.ndarray] | None = None) -> None:
        """Forget the previous plan (a new episode); ``goal`` is the goal observation."""
        self.goal: torch.Tensor | None = None if goal is None else self.world.tokens(goal)
        self.reset_schedule()
        self._trajectory: tuple[float, np.ndarray, torch.Tensor] | None = None

    # --- one plan -----------------------------------------------------------------
    def plan(
        self, observation: Mapping[str, np.ndarray], goal: Mapping[str, np.ndarray] | None = None, time: float = 0.0,
        shift_s: float = 0.0,
    ) -> Plan:  # fmt: skip
        """One plan from ``observation`` (arrays with a leading batch axis, or one
        observation) toward ``goal`` (defaults to the one given to ``reset``); its grid
        starts ``shift_s`` after the observation."""
        start = _time.perf_counter()
        g = self.world.tokens(goal) if goal is not None else self.goal
        if g is None:
            raise UsageError("no goal: pass goal= or call reset(goal) first")
        return self._plan(observation, g, time, shift_s, start)

    def plan_many(
        self, observations: Sequence[Mapping[str, np.ndarray]], goals: Sequence[torch.Tensor],
        times: Sequence[float], shift_s: float = 0.0,
    ) -> list[Plan]:  # fmt: skip
        """One batched plan for several environments: observation b (no batch axis) toward goal
        b (tokens, ``goal_tokens``), its targets stamped from ``times[b]`` [s]. The compute time
        of each plan is the batch's. On ONNX Runtime each row equals the plan of that environment
        alone, bit for bit; torch's batched matrix products can differ from batch 1 in the last
        float32 bit (about 5e-7 rad)."""
        if not (len(observations) == len(goals) == len(times)) or not observations:
            raise UsageError(f"{len(observations)} observations, {len(goals)} goals and {len(times)} times")
        start = _time.perf_counter()
        stacked = {k: np.stack([np.asarray(o[k]) for o in observations]) for k in observations[0]}
        plan = self._plan(stacked, torch.cat(list(goals)), 0.0, shift_s, start)
        latents = plan.latents.cpu().numpy() if isinstance(plan.latents, torch.Tensor) else plan.latents
        return [
            Plan(t, t + plan.times, plan.taus, latents[b : b + 1], plan.targets[b : b + 1], plan.timing_ms, ready=t)
            for b, t in enumerate(times)
        ]

    def goal_tokens(self, goal: Mapping[str, np.ndarray]) -> torch.Tensor:
        """The goal observation as the tokens ``plan_many`` takes (1, ...)."""
        g = self.world.tokens(goal)
        if g.shape[0] != 1:
            raise UsageError(f"goal_tokens takes one goal observation, got a batch of {g.shape[0]}")
        return g

    def _plan(
        self, observation: Mapping[str, np.ndarray], g: torch.Tensor, time: float, shift_s: float, start: float
    ) -> Plan:
        s = self.world.tokens(observation)
        if g.shape[0] != s.shape[0]:
            if g.shape[0] != 1:
                raise UsageError(f"{g.shape[0]} goals for {s.shape[0]} observations")
            g = g.expand(s.shape[0], *g.shape[1:])
        p = self._tensor(proprio(observation, self.idm.config.proprio_keys)).reshape(s.shape[0], -1)
        if self.graph is not None:
            return self._graph_plan(observation, s, g, p, time, start)
        encoded = _time.perf_counter()
        shift = shift_s / self.world.horizon_s
        feats, latents = plan_features(self.world, self.idm.config, s, g, shift)
        integrated = _time.perf_counter()
        decoded = None
        if self.config.decode and latents.numel() and self.mode != "velocity":
            with torch.inference_mode():
                b, n = latents.shape[:2]
                anchors = s.repeat_interleave(n, dim=0)
                decoded = self.world.model.decode(latents.flatten(0, 1), anchors).view(b, n, *s.shape[1:])
        decoded_at = _time.perf_counter()
        with torch.inference_mode():
            ref = self._tensor(self.idm.layout.reference(observation)).reshape(
                s.shape[0], self.idm.layout.relative_dims
            )
            targets = self.idm.targets(torch.cat([feats, p], dim=1), ref).cpu().numpy().astype(np.float64)
        end = _time.perf_counter()
        taus = shift + self.idm.config.taus
        timing = {
            "encode": (encoded - start) * 1e3,
            "integrate": (integrated - encoded) * 1e3,
            "decode": (decoded_at - integrated) * 1e3,
            "inverse_dynamics": (end - decoded_at) * 1e3,
            "total": (end - start) * 1e3,
        }
        times = time + taus * self.world.horizon_s
        return Plan(time, times, taus, latents, targets, timing, decoded, ready=time)

    def _graph_plan(
        self, observation: Mapping[str, np.ndarray], s: torch.Tensor, g: torch.Tensor, p: torch.Tensor, time: float,
        start: float,
    ) -> Plan:  # fmt: skip
        """The plan's network part on ONNX Runtime (the encoded tokens and proprioception in)."""
        ref = self.idm.layout.reference(observation).reshape(s.shape[0], self.idm.layout.relative_dims)
        prepared = _time.perf_counter()
        targets = self.graph.run_graph(s.cpu().numpy(), g.cpu().numpy(), p.cpu().numpy(), ref)
        end = _time.perf_counter()
        timing = {"prepare": (prepared - start) * 1e3, "graph": (end - prepared) * 1e3, "total": (end - start) * 1e3}
        taus = self.idm.config.taus
        return Plan(time, time + taus * self.world.horizon_s, taus, torch.empty(s.shape[0], 0), targets, timing)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """A host array as a tensor on the planner's device."""
        return torch.from_numpy(array).to(self.device)

    # --- receding horizon ---------------------------------------------------------
    def set_goal(self, goal: Mapping[str, np.ndarray]) -> None:
        """A new goal observation mid-episode: the plan in force (and one being computed) runs
        on until the next replan, which plans toward the new goal."""
        self.goal = self.world.tokens(goal)

    def _make_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        if self.config.open_loop:
            return self._open_loop_plan(observation, time, shift_s)
        return self.plan(observation, time=time, shift_s=shift_s)

    def _open_loop_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        """The open-loop baseline: subgoals read off the trajectory integrated at the first step."""
        cfg = self.idm.config
        if cfg.mode not in ("sequential", "single"):
            raise UsageError(f"the open-loop baseline reads subgoals; mode {cfg.mode!r} has none")
        start = _time.perf_counter()
        horizon = self.world.horizon_s
        if self._trajectory is None:
            if self.goal is None:
                raise UsageError("no goal: call reset(goal) first")
            s = self.world.tokens(observation)
            # a whole number of solver steps, so that the solver's own steps land on the grid
            h = self.world.step
            n = int(np.ceil((self.config.open_loop_horizon_s / horizon + 0.5) / h))
            grid = np.linspace(0.0, n * h, 4 * n + 1)
            z = self.world.latents(s, self.goal.expand(s.shape[0], *self.goal.shape[1:]), torch.tensor(grid))
            self._trajectory = (time, grid, z.transpose(0, 1))  # (B, G, K, D)
        t0, grid, z = self._trajectory
        now = (time - t0 + shift_s) / horizon
        ahead = cfg.taus[1:] if cfg.mode == "sequential" else np.array([cfg.single_tau])
        taus = np.concatenate([[now], now + ahead])
        index = np.clip(np.round(taus / (grid[1] - grid[0])).astype(int), 0, len(grid) - 1)
        latents = z[:, index]
        p = self._tensor(proprio(observation, self.idm.config.proprio_keys)).reshape(z.shape[0], -1)
        with torch.inference_mode():
            assert self.goal is not None
            goal = self.world.model.masked_goal(self.goal.expand(z.shape[0], *self.goal.shape[1:]))
            context = context_features(cfg, self.world.tokens(observation), goal)
            x = torch.cat([*context, latents.flatten(1), p], dim=1)
            ref = self._tensor(self.idm.layout.reference(observation)).reshape(
                z.shape[0], self.idm.layout.relative_dims
            )
            targets = self.idm.targets(x, ref).cpu().numpy().astype(np.float64)
        total = (_time.perf_counter() - start) * 1e3
        timing = {"encode": 0.0, "integrate": 0.0, "decode": 0.0, "inverse_dynamics": total, "total": total}
        plan_taus = shift_s / horizon + cfg.taus
        return Plan(time, time + plan_taus * horizon, plan_taus, latents, targets, timing, ready=time)


def _onnx_graph(world: ODEWorld, idm: InverseDynamics, config: PlannerConfig) -> Any:
    """The plan exported to ONNX (in a temporary file, loaded into memory) on ONNX Runtime."""
    import tempfile

    from odeplan.export import export_graph
    from odeplan.runtime import OnnxPlanner

    if config.compensate_latency or config.open_loop or config.decode:
        raise UsageError("the onnxruntime backend plans on a fixed grid: no compensate_latency, open_loop or decode")
    with tempfile.TemporaryDirectory(prefix="odeplan-onnx-") as folder:
        path = export_graph(world, idm, Path(folder) / "planner.onnx")
        return OnnxPlanner(path, config)
