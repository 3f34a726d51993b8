"""Plans on ONNX Runtime from a file ``odeplan export`` wrote: numpy and onnxruntime only.

This module imports no torch, so a robot's computer needs neither torch nor the training
code. ``OnnxPlanner`` plans and steps the receding horizon exactly as ``Planner`` does
(the same schedule, ``odeplan.receding``); the caller composes it with a low-level
tracker (``controllers.QPTracker``) as ``sims`` composes the torch planner::

    planner = OnnxPlanner("push_velocity.onnx")
    planner.reset(goal_observation)
    plan = planner.step(observation, t)     # a new plan when one is due
    q_target = planner.target(t)            # every control step

The grid is fixed in the graph, so the planner cannot integrate ahead by its latency
(``compensate_latency``) and has no open-loop baseline; latents are not returned.
"""

from __future__ import annotations

import json
import time as _time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odeplan.exceptions import UsageError
from odeplan.receding import Plan, PlannerConfig, RecedingHorizon

METADATA_KEY = "odeplan"  # the same key odeplan.export writes
FORMAT = 1


def _concat(observation: Mapping[str, np.ndarray], keys: list[str], what: str) -> np.ndarray:
    missing = [k for k in keys if k not in observation]
    if missing:
        raise UsageError(f"observation lacks {missing}, which the {what} reads (keys here: {sorted(observation)})")
    arrays = [np.asarray(observation[k], dtype=np.float32) for k in keys]
    lead = arrays[0].shape[:-1]
    return np.concatenate([a.reshape(*lead, -1) for a in arrays], axis=-1)


class OnnxPlanner(RecedingHorizon):
    """The planner of an exported checkpoint head on ONNX Runtime (one CPU thread by default)."""

    def __init__(self, path: str | Path, config: PlannerConfig | None = None, threads: int = 1) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise UsageError(f"no ONNX planner at {path}: write one with odeplan export")
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = threads
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        props = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in props:
            raise UsageError(f"{path} is an ONNX file without odeplan's metadata: not written by odeplan export")
        self.meta: dict[str, Any] = json.loads(props[METADATA_KEY])
        if self.meta.get("format") != FORMAT:
            raise UsageError(f"{path} is format {self.meta.get('format')}; this runtime reads format {FORMAT}")
        self.config = config or PlannerConfig()
        if self.config.compensate_latency or self.config.open_loop or self.config.decode:
            raise UsageError("the ONNX planner's grid is fixed: no compensate_latency, open_loop or decode")
        state = self.meta["state"]
        self.keys = list(state["keys"])
        self.mean = np.asarray(state["mean"], dtype=np.float32)
        self.std = np.asarray(state["std"], dtype=np.float32)
        self.taus = np.asarray(self.meta["taus"], dtype=np.float64)
        self.horizon_s = float(self.meta["horizon_s"])
        self.period_s = self.config.replan_dtau * self.horizon_s
        self.reset()

    @property
    def mode(self) -> str:
        return str(self.meta["mode"])

    def tokens(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """The normalised state as feature tokens (B, 1, C), as the checkpoint's backbone makes them."""
        if self.meta.get("reads_camera"):
            raise UsageError("this graph's world model reads camera frames, whose estimator is not in the graph: "
                             "plan with odeplan's Planner(backend='onnxruntime') instead")  # fmt: skip
        x = _concat(observation, self.keys, "world model")
        if x.shape[-1] != self.mean.shape[0]:
            raise UsageError(f"state has {x.shape[-1]} dimensions, the model was fitted on {self.mean.shape[0]}")
        x = (x - self.mean) / self.std
        return x.reshape(-1, 1, x.shape[-1]).astype(np.float32)

    def reset(self, goal: Mapping[str, np.ndarray] | None = None) -> None:
        """Forget the previous plan (a new episode); ``goal`` is the goal observation."""
        self.goal = None if goal is None else self.tokens(goal)
        self.reset_schedule()

    def set_goal(self, goal: Mapping[str, np.ndarray]) -> None:
        """A new goal mid-episode, used from the next replan on."""
        self.goal = self.tokens(goal)

    def plan(
        self, observation: Mapping[str, np.ndarray], goal: Mapping[str, np.ndarray] | None = None, time: float = 0.0
    ) -> Plan:
        """One plan from ``observation`` (arrays with a leading batch axis, or one observation)."""
        start = _time.perf_counter()
        s = self.tokens(observation)
        g = self.tokens(goal) if goal is not None else self.goal
        if g is None:
            raise UsageError("no goal: pass goal= or call reset(goal) first")
        if g.shape[0] != s.shape[0]:
            if g.shape[0] != 1:
                raise UsageError(f"{g.shape[0]} goals for {s.shape[0]} observations")
            g = np.repeat(g, s.shape[0], axis=0)
        layout = self.meta["layout"]
        p = _concat(observation, self.meta["proprio_keys"], "head").reshape(s.shape[0], -1)
        ref = _concat(observation, [layout["relative_to"]], "head")[..., : layout["relative_dims"]]
        prepared = _time.perf_counter()
        targets = self.run_graph(s, g, p, ref.reshape(s.shape[0], -1))
        end = _time.perf_counter()
        timing = {"prepare": (prepared - start) * 1e3, "graph": (end - prepared) * 1e3, "total": (end - start) * 1e3}
        times = time + self.taus * self.horizon_s
        return Plan(time, times, self.taus.copy(), np.empty((s.shape[0], 0)), targets, timing, ready=time)

    def run_graph(self, s: np.ndarray, goal: np.ndarray, proprio: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The exported graph: tokens (B, N, C) of the observation and goal, proprioception and
        the relative targets' reference → targets (B, L, dim)."""
        feed = {"s": s, "goal": goal, "proprio": proprio, "reference": reference}
        feed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in feed.items()}
        return np.asarray(self.session.run(None, feed)[0], dtype=np.float64)

    def _make_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        return self.plan(observation, time=time)
