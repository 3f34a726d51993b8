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

import math
import time as _time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from odeplan.exceptions import UsageError
from odeplan.idm import InverseDynamics, context_features, load_idm, plan_features, proprio
from odeplan.world import ODEWorld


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
    latents: torch.Tensor
    targets: np.ndarray
    timing_ms: dict[str, float]
    decoded: torch.Tensor | None = None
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


class Planner:
    """ODEWorld + inverse-dynamics head; see the module docstring."""

    def __init__(self, world: ODEWorld, idm: InverseDynamics, config: PlannerConfig | None = None) -> None:
        self.world, self.idm = world, idm
        self.config = config or PlannerConfig()
        world.method = self.config.method or idm.config.method
        world.step = self.config.step or idm.config.step
        self.period_s = self.config.replan_dtau * world.horizon_s
        self.reset()

    @staticmethod
    def load(world_dir: str | Path, idm_dir: str | Path, config: PlannerConfig | None = None) -> Planner:
        return Planner(ODEWorld.load(world_dir), load_idm(idm_dir, world_dir), config)

    @property
    def mode(self) -> str:
        return self.idm.config.mode

    def reset(self, goal: Mapping[str, np.ndarray] | None = None) -> None:
        """Forget the previous plan (a new episode); ``goal`` is the goal observation."""
        self.goal: torch.Tensor | None = None if goal is None else self.world.tokens(goal)
        self.active: Plan | None = None
        self.pending: Plan | None = None
        self.next_replan = -np.inf
        self.latency_s = 0.0
        self.missed_deadlines = 0
        self.replans = 0
        self.latencies_ms: list[float] = []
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
        s = self.world.tokens(observation)
        g = self.world.tokens(goal) if goal is not None else self.goal
        if g is None:
            raise UsageError("no goal: pass goal= or call reset(goal) first")
        if g.shape[0] != s.shape[0]:
            if g.shape[0] != 1:
                raise UsageError(f"{g.shape[0]} goals for {s.shape[0]} observations")
            g = g.expand(s.shape[0], *g.shape[1:])
        p = torch.from_numpy(proprio(observation, self.idm.config.proprio_keys)).reshape(s.shape[0], -1)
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
            ref = torch.from_numpy(self.idm.layout.reference(observation)).reshape(
                s.shape[0], self.idm.layout.relative_dims
            )
            targets = self.idm.targets(torch.cat([feats, p], dim=1), ref).numpy().astype(np.float64)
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

    # --- receding horizon ---------------------------------------------------------
    def set_goal(self, goal: Mapping[str, np.ndarray]) -> None:
        """A new goal observation mid-episode: the plan in force (and one being computed) runs
        on until the next replan, which plans toward the new goal."""
        self.goal = self.world.tokens(goal)

    def due(self, time: float) -> bool:
        """Whether a new plan is due at ``time`` [s]."""
        return time >= self.next_replan - 1e-9

    def step(self, observation: Mapping[str, np.ndarray], time: float) -> Plan:
        """Replan from ``observation`` if one is due at ``time``; returns the plan in force."""
        self._activate(time)
        if self.due(time):
            shift = self.latency_s if self.config.compensate_latency else 0.0
            if self.config.open_loop:
                plan = self._open_loop_plan(observation, time, shift)
            else:
                plan = self.plan(observation, time=time, shift_s=shift)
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
        p = torch.from_numpy(proprio(observation, self.idm.config.proprio_keys)).reshape(z.shape[0], -1)
        with torch.inference_mode():
            assert self.goal is not None
            goal = self.goal.expand(z.shape[0], *self.goal.shape[1:])
            context = context_features(cfg, self.world.tokens(observation), goal)
            x = torch.cat([*context, latents.flatten(1), p], dim=1)
            ref = torch.from_numpy(self.idm.layout.reference(observation)).reshape(
                z.shape[0], self.idm.layout.relative_dims
            )
            targets = self.idm.targets(x, ref).numpy().astype(np.float64)
        total = (_time.perf_counter() - start) * 1e3
        timing = {"encode": 0.0, "integrate": 0.0, "decode": 0.0, "inverse_dynamics": total, "total": total}
        plan_taus = shift_s / horizon + cfg.taus
        return Plan(time, time + plan_taus * horizon, plan_taus, latents, targets, timing, ready=time)

    def _activate(self, time: float) -> None:
        if self.pending is not None and time >= self.pending.ready - 1e-12:
            self.active, self.pending = self.pending, None

    def target(self, time: float) -> np.ndarray:
        """Targets (B, dim) at ``time`` [s] from the plan in force (call ``step`` first)."""
        self._activate(time)
        if self.active is None:
            raise UsageError("no plan yet: call step(observation, time) first")
        return self.active.target_at(time)
