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
    try:
        arrays = [observation[k] for k in keys]
    except KeyError:
        missing = [k for k in keys if k not in observation]
        raise UsageError(
            f"observation lacks {missing}, which the {what} reads (keys here: {sorted(observation)})"
        ) from None
    try:  # one observation or a batch of them, each key's values along the last axis
        return np.concatenate(arrays, axis=-1, dtype=np.float32)
    except ValueError:  # keys of other ranks (an image-like value): flattened after the lead axes
        lead = np.shape(arrays[0])[:-1]
        return np.concatenate([np.asarray(a, dtype=np.float32).reshape(*lead, -1) for a in arrays], axis=-1)


class _Bound:
    """The graph's inputs and output as numpy buffers bound to the session once (ONNX Runtime's
    IO binding), for one set of input shapes: a plan writes its inputs into ``inputs`` and runs,
    with no conversion of arguments per call. ``run`` returns a float64 copy of the targets, so a
    plan never shares memory with the next one."""

    def __init__(self, session: Any, shapes: dict[str, tuple[int, ...]]) -> None:
        import onnxruntime as ort

        self.session = session
        self.inputs = {name: np.zeros(shape, dtype=np.float32) for name, shape in shapes.items()}
        output = session.get_outputs()[0].name
        self.output = np.array(session.run([output], self.inputs)[0], dtype=np.float32)  # its shape, once
        self.binding = session.io_binding()
        for name, array in self.inputs.items():  # the OrtValues view these arrays' memory
            self.binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(array))
        self.binding.bind_ortvalue_output(output, ort.OrtValue.ortvalue_from_numpy(self.output))

    def run(self) -> np.ndarray:
        self.session.run_with_iobinding(self.binding)
        return self.output.astype(np.float64)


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
        self.times_s = self.taus * self.horizon_s  # the targets' instants after the observation [s]
        self.proprio_keys = list(self.meta["proprio_keys"])
        self.relative_to = str(self.meta["layout"]["relative_to"])
        self.relative_dims = int(self.meta["layout"]["relative_dims"])
        self._bindings: dict[tuple[int, ...], _Bound] = {}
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
        x = _concat(observation, self.keys, "world model")
        if x.shape[-1] != self.mean.shape[0]:
            raise UsageError(f"state has {x.shape[-1]} dimensions, the model was fitted on {self.mean.shape[0]}")
        x = x.reshape(-1, x.shape[-1])
        g = self.tokens(goal) if goal is not None else self.goal
        if g is None:
            raise UsageError("no goal: pass goal= or call reset(goal) first")
        if g.shape[0] not in (1, x.shape[0]):
            raise UsageError(f"{g.shape[0]} goals for {x.shape[0]} observations")
        p = _concat(observation, self.proprio_keys, "head").reshape(x.shape[0], -1)
        ref = _concat(observation, [self.relative_to], "head").reshape(x.shape[0], -1)[:, : self.relative_dims]
        bound = self._bound(x.shape[0], 1, x.shape[1], p.shape[1], ref.shape[1])
        s = bound.inputs["s"][:, 0]
        np.subtract(x, self.mean, out=s)  # the tokens written in place: (x - mean) / std
        np.divide(s, self.std, out=s)
        bound.inputs["goal"][:] = g  # broadcasts one goal to every row
        bound.inputs["proprio"][:] = p
        bound.inputs["reference"][:] = ref
        prepared = _time.perf_counter()
        targets = bound.run()
        end = _time.perf_counter()
        timing = {"prepare": (prepared - start) * 1e3, "graph": (end - prepared) * 1e3, "total": (end - start) * 1e3}
        return Plan(time, time + self.times_s, self.taus.copy(), np.empty((x.shape[0], 0)), targets, timing, ready=time)

    def run_graph(self, s: np.ndarray, goal: np.ndarray, proprio: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The exported graph: tokens (B, N, C) of the observation and goal, proprioception and
        the relative targets' reference → targets (B, L, dim)."""
        batch, tokens, channels = s.shape
        bound = self._bound(batch, tokens, channels, proprio.shape[-1], reference.shape[-1])
        for name, value in (("s", s), ("goal", goal), ("proprio", proprio), ("reference", reference)):
            bound.inputs[name][:] = value
        return bound.run()

    def _bound(self, batch: int, tokens: int, channels: int, proprio: int, reference: int) -> _Bound:
        """The buffers bound to the graph for inputs of these sizes, made on first use."""
        key = (batch, tokens, channels, proprio, reference)
        bound = self._bindings.get(key)
        if bound is None:
            if len(self._bindings) >= 16:  # a few batch sizes recur in a run; keep memory bounded
                self._bindings.clear()
            shapes = {"s": (batch, tokens, channels), "goal": (batch, tokens, channels), "proprio": (batch, proprio),
                      "reference": (batch, reference)}  # fmt: skip
            bound = self._bindings[key] = _Bound(self.session, shapes)
        return bound

    def _make_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        return self.plan(observation, time=time)
