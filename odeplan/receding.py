"""The receding horizon, apart from what makes a plan: numpy only, no torch.

``RecedingHorizon`` keeps the plan in force, the one being computed and the replanning
clock; a subclass says how one plan is made (``_make_plan``): the torch planner
(``odeplan.planner.Planner``) or the ONNX Runtime one (``odeplan.runtime``), which a
robot's computer can run without torch. See ``odeplan.planner`` for the schedule.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from odeplan.exceptions import UsageError


@dataclass(frozen=True)
class PlannerConfig:
    """replan_dtau: τ between plans; method/step: the ODE solver and its τ step (None: the
    ones the inverse-dynamics head was trained with);
    compensate_latency: integrate ahead by the estimated compute time (off: see the module
    docstring); blend_s [s]: how
    long a new plan is blended in from the previous one; decode: also decode the
    subgoals to feature tokens (for videos; costs a decoder pass); open_loop: the baseline
    that integrates one latent trajectory from the first observation of an episode
    (``open_loop_horizon_s`` long) and later reads its subgoals off that trajectory, the
    head still seeing the measured proprioception; extra_latency_s [s]: charged to every plan
    on top of its compute time (a slower computer, a network hop to a GPU); charged_latency_s
    [s]: the compute time charged to every plan in place of the measured one (None: measured),
    for runs that must not depend on the machine's load (tests, reproductions)."""

    replan_dtau: float = 0.05
    method: str | None = None
    step: float | None = None
    compensate_latency: bool = False
    blend_s: float = 0.05
    decode: bool = False
    open_loop: bool = False
    open_loop_horizon_s: float = 12.0
    extra_latency_s: float = 0.0
    charged_latency_s: float | None = None

    def __post_init__(self) -> None:
        if self.charged_latency_s is not None and not (
            math.isfinite(self.charged_latency_s) and self.charged_latency_s >= 0
        ):
            raise UsageError(f"charged_latency_s must be None or a finite time >= 0 [s], got {self.charged_latency_s}")
        if not (math.isfinite(self.extra_latency_s) and self.extra_latency_s >= 0):
            raise UsageError(f"extra_latency_s must be a finite time >= 0 [s], got {self.extra_latency_s}")
        if not 0 < self.replan_dtau <= 1:
            raise UsageError(f"replan_dtau must be in (0, 1], got {self.replan_dtau}")
        if (self.step is not None and self.step <= 0) or self.blend_s < 0:
            raise UsageError(f"step must be positive and blend_s ≥ 0, got {self.step} and {self.blend_s}")


@dataclass
class Plan:
    """time [s]: when its observation was taken; times (L,) [s]: the instants of the
    targets; taus (L,): the same as τ after the observation; latents (B, L', K, D): the
    current latent and the subgoals the head read (empty for the behaviour-cloning head); targets
    (B, L, dim) in the head's action layout (joint positions [rad] and gripper opening [m] for the Panda
    tasks); decoded: subgoal tokens
    (B, L', N, C) when asked for; timing_ms: encode, integrate, decode,
    inverse_dynamics and total; ready: when it takes effect [s]."""

    time: float
    times: np.ndarray
    taus: np.ndarray
    latents: Any  # a torch tensor from the torch planner, a numpy array from the ONNX one
    targets: np.ndarray
    timing_ms: dict[str, float]
    decoded: Any = None
    ready: float = 0.0
    previous: Plan | None = field(default=None, repr=False)
    blend_s: float = 0.0

    def own_target(self, t: float) -> np.ndarray:
        w = np.interp(t, self.times, np.arange(len(self.times)))
        i = min(int(w), len(self.times) - 2)
        a = w - i
        return (1 - a) * self.targets[:, i] + a * self.targets[:, i + 1]

    def target_at(self, t: float) -> np.ndarray:
        """Targets (B, dim) at time t [s]."""
        own = self.own_target(t)
        if self.previous is None or self.blend_s <= 0 or t >= self.ready + self.blend_s:
            return own
        a = max(0.0, (t - self.ready) / self.blend_s)
        return a * own + (1 - a) * self.previous.own_target(t)


class RecedingHorizon:
    """The receding-horizon state and ``step``; subclasses make the plans (``_make_plan``)."""

    config: PlannerConfig
    period_s: float

    def _make_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        raise NotImplementedError

    def reset_schedule(self) -> None:
        """Forget the plans and the clock (a new episode)."""
        self.active: Plan | None = None
        self.pending: Plan | None = None
        self.next_replan = -np.inf
        self.latency_s = 0.0
        self.missed_deadlines = 0
        self.replans = 0
        self.latencies_ms: list[float] = []

    def due(self, time: float) -> bool:
        """Whether a new plan is due at ``time`` [s]."""
        return time >= self.next_replan - 1e-9

    def step(self, observation: Mapping[str, np.ndarray], time: float) -> Plan:
        """Replan from ``observation`` if one is due at ``time``; returns the plan in force."""
        self._activate(time)
        if self.due(time):
            shift = self.latency_s if self.config.compensate_latency else 0.0
            plan = self._make_plan(observation, time, shift)
            compute = plan.timing_ms["total"] / 1e3
            if self.config.charged_latency_s is not None:
                compute = self.config.charged_latency_s
            delay = compute + self.config.extra_latency_s
            self.latencies_ms.append(delay * 1e3)
            self.latency_s = delay if self.replans == 0 else 0.8 * self.latency_s + 0.2 * delay
            self.replans += 1
            if self.active is None:  # the first plan of an episode: nothing to follow meanwhile
                plan.ready = time
                self.active = plan
            else:
                if delay > self.period_s:
                    self.missed_deadlines += 1
                plan.ready = time + delay
                plan.previous, plan.blend_s = self.active, self.config.blend_s
                self.active.previous = None  # keep one plan of history
                self.pending = plan
            self.next_replan = time + self.period_s if self.replans == 1 else self.next_replan + self.period_s
            if self.next_replan <= time:  # fell behind: the next plan is one period from now
                self.next_replan = time + self.period_s
            if self.pending is not None:  # one computer plans: the next plan starts once this one is done
                self.next_replan = max(self.next_replan, self.pending.ready)
            self._activate(time)
        assert self.active is not None
        return self.active

    def _activate(self, time: float) -> None:
        if self.pending is not None and time >= self.pending.ready - 1e-12:
            self.active, self.pending = self.pending, None

    def target(self, time: float) -> np.ndarray:
        """Targets (B, dim) at ``time`` [s] from the plan in force (call ``step`` first)."""
        self._activate(time)
        if self.active is None:
            raise UsageError("no plan yet: call step(observation, time) first")
        return self.active.target_at(time)
