"""Many closed-loop episodes at once: physics in worker processes, plans batched.

``run_many`` keeps ``num_envs`` sub-environments, each in its own worker process, as
gymnasium's ``AsyncVectorEnv`` does; a worker runs whole episodes through the one loop
(``sims.core.loop.run_episode``), seed after seed as the main process hands them out. A
planning driver in a worker keeps its receding horizon (schedule, latency, blending) in the
worker (``RemotePlanner``) and sends only the observation when a plan is due; the main
process waits until every busy worker is waiting for a plan, then plans for all of them in
one batched call (``odeplan.Planner.plan_many``) and sends each its own. So physics runs on
every core while the networks see batches of ``num_envs``. (``gather='ready'`` plans for
whoever waits instead, so that planning overlaps physics: smaller batches, more episodes a
minute on a CPU; ``VectorLoop``'s 'auto' takes 'ready' for a planner on the CPU, 'all' on a
GPU.)

An episode depends only on its seed: each worker resets its environment, tracker and driver
at every episode, so the same seeds give the same episodes whatever ``num_envs`` is. With a
fixed charged latency (``PlannerConfig.charged_latency_s``) on ONNX Runtime the results
equal those of one environment bit for bit; torch's batched matrix products differ from
batch 1 in the last float32 bit, which a contact can amplify.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np

from odeplan.receding import Plan, PlannerConfig, RecedingHorizon
from sims.core.disturbances import Disturbance
from sims.core.drivers import ExpertDriver, PlannerDriver
from sims.core.loop import EpisodeResult, run_episode
from sims.exceptions import SimConfigError, SimError


class WorkerError(SimError, RuntimeError):
    """A worker process failed outside an episode's own fault handling (or died)."""


@dataclass(frozen=True)
class EpisodeSpec:
    """What a worker needs to build its environment and driver: the task, who drives
    ('expert' or a planning policy), the camera size, the planner's settings and replanning
    period [s] (planning policies), the disturbance and what to do on divergence."""

    task: str
    policy: str
    image_size: int = 0
    config: PlannerConfig = field(default_factory=PlannerConfig)
    period_s: float = 0.125
    disturbance: Disturbance = field(default_factory=Disturbance)
    on_divergence: str = "fault"


class RemotePlanner(RecedingHorizon):
    """The receding horizon of one worker's episode; its plans are made by the main process."""

    def __init__(self, conn: Connection, config: PlannerConfig, period_s: float) -> None:
        self.conn, self.config, self.period_s = conn, config, period_s
        self.reset()

    def reset(self, goal: Mapping[str, np.ndarray] | None = None) -> None:
        self.reset_schedule()
        if goal is not None:
            self.set_goal(goal)

    def set_goal(self, goal: Mapping[str, np.ndarray]) -> None:
        self.conn.send(("goal", {k: np.asarray(v) for k, v in goal.items()}))

    def _make_plan(self, observation: Mapping[str, np.ndarray], time: float, shift_s: float) -> Plan:
        self.conn.send(("plan", {k: np.asarray(v) for k, v in observation.items()}, time, shift_s))
        kind, value = self.conn.recv()
        if kind != "plan":
            raise SimError(f"planning failed in the main process: {value}")
        assert isinstance(value, Plan)
        return value


def _worker(conn: Connection, spec: EpisodeSpec, inherited: Any = None) -> None:
    """A worker: one environment, episodes on the seeds it is sent until it is sent None.
    ``inherited``: the main process's environment, this worker's own copy after a fork."""
    from sims import registry

    env = None
    try:
        env = inherited if inherited is not None else registry.make_env(spec.task, image_size=spec.image_size)
        if spec.policy == "expert":
            driver: Any = ExpertDriver(env)
        else:
            driver = PlannerDriver(RemotePlanner(conn, spec.config, spec.period_s), spec.policy)
        while (seed := conn.recv()) is not None:
            result = run_episode(env, driver, seed, disturbance=spec.disturbance, on_divergence=spec.on_divergence)
            result.frames = []
            conn.send(("done", result))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        pass
    except BaseException:
        with contextlib.suppress(BrokenPipeError, OSError):
            conn.send(("failed", traceback.format_exc()))
    finally:
        if env is not None:
            env.close()


@dataclass
class PlanServer:
    """The main process's side of planning: goal tokens per worker and batched plans.
    ``planner``: an ``odeplan.Planner`` (torch or ONNX Runtime backend)."""

    planner: Any
    batches: list[int] = field(default_factory=list)  # the batch size of every call

    def goal(self, goal: Mapping[str, np.ndarray]) -> Any:
        return self.planner.goal_tokens(goal)

    def plan(self, requests: Sequence[tuple[Mapping[str, np.ndarray], float, float]], goals: Sequence[Any]) -> list:
        """One reply per request: ('plan', Plan) or ('error', why). Requests with different
        grid shifts (latency compensation) are planned in one call per shift."""
        replies: list[Any] = [None] * len(requests)
        for i, goal in enumerate(goals):
            if isinstance(goal, Exception):
                replies[i] = ("error", f"unusable goal: {type(goal).__name__}: {goal}")
        for shift in sorted({r[2] for i, r in enumerate(requests) if replies[i] is None}):
            rows = [i for i, r in enumerate(requests) if r[2] == shift and replies[i] is None]
            try:
                plans = self.planner.plan_many(
                    [requests[i][0] for i in rows], [goals[i] for i in rows], [requests[i][1] for i in rows], shift
                )
                self.batches.append(len(rows))
                for i, p in zip(rows, plans, strict=True):
                    replies[i] = ("plan", p)
            except Exception as err:  # a bad plan is the episode's fault, counted there
                for i in rows:
                    replies[i] = ("error", f"{type(err).__name__}: {err}")
        return replies


GATHER = ("all", "ready")


def run_many(
    spec: EpisodeSpec, seeds: Sequence[int], num_envs: int, server: PlanServer | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None, gather: str = "all", context: str | None = None,
) -> list[EpisodeResult]:  # fmt: skip
    """The episodes of ``seeds`` on ``num_envs`` worker processes; results in seed order.
    ``server`` plans for planning policies (None for the expert); ``on_result`` is called as
    each episode ends (a progress bar); ``gather``: 'all' plans once every busy environment
    waits for a plan (one call per replan, the batch a GPU wants), 'ready' plans at once for
    those that wait, so that planning overlaps the others' physics (faster on CPU cores);
    ``context``: the multiprocessing start method (default: 'fork' where there is one, as
    workers import no torch, else 'spawn')."""
    if num_envs < 1:
        raise SimConfigError(f"num_envs must be >= 1, got {num_envs}")
    if gather not in GATHER:
        raise SimConfigError(f"gather must be one of {GATHER}, got {gather!r}")
    if spec.policy != "expert" and server is None:
        raise SimConfigError(f"policy {spec.policy!r} plans: run_many needs a PlanServer")
    if len(set(seeds)) != len(seeds):
        raise SimConfigError(f"seeds must differ from one another, got {list(seeds)}")
    methods = mp.get_all_start_methods()
    ctx: Any = mp.get_context(context or ("fork" if "fork" in methods else "spawn"))
    queue = list(seeds)
    results: dict[int, EpisodeResult] = {}
    procs, busy, waiting, goals = [], {}, {}, {}
    finished = False
    # Building a scene takes about 0.5 s: forked workers copy one made here instead of each
    # building its own (not a camera's: a GL context does not survive a fork).
    inherited = None
    if ctx.get_start_method() == "fork" and spec.image_size == 0:
        from sims import registry

        inherited = registry.make_env(spec.task, image_size=0)
    try:
        for _ in range(min(num_envs, len(queue))):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, spec, inherited), daemon=True)
            proc.start()
            child.close()
            procs.append(proc)
            busy[parent] = queue.pop(0)
            parent.send(busy[parent])
        while busy:
            for conn in wait([c for c in busy if c not in waiting]):
                assert isinstance(conn, Connection)
                msg = _receive(conn, busy[conn])
                if msg[0] == "goal":
                    assert server is not None
                    try:
                        goals[conn] = server.goal(msg[1])
                    except Exception as err:  # this episode's plans fail and say why; the others go on
                        goals[conn] = err
                elif msg[0] == "plan":
                    waiting[conn] = msg[1:]
                elif msg[0] == "done":
                    result = msg[1]
                    results[result.seed] = result
                    if on_result is not None:
                        on_result(result)
                    if queue:
                        busy[conn] = queue.pop(0)
                        conn.send(busy[conn])
                    else:
                        del busy[conn]
                        conn.send(None)
                else:
                    why = str(msg[1]).strip().splitlines()[-1]
                    raise WorkerError(f"{spec.task} worker on seed {busy[conn]} failed: {why}\n{msg[1]}")
            if waiting and (gather == "ready" or len(waiting) == len(busy)):
                assert server is not None
                order = list(waiting)
                replies = server.plan([waiting[c] for c in order], [goals[c] for c in order])
                for c, reply in zip(order, replies, strict=True):
                    c.send(reply)
                waiting.clear()
        finished = True
    finally:
        for proc in procs:  # after a failure (or Ctrl-C) the others are stopped, not waited for
            if finished:
                proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        if inherited is not None:
            inherited.close()
    return [results[s] for s in seeds]


def _receive(conn: Connection, seed: int) -> tuple[Any, ...]:
    try:
        msg = conn.recv()
    except (EOFError, OSError) as err:
        raise WorkerError(f"a worker died during the episode of seed {seed} ({type(err).__name__})") from err
    assert isinstance(msg, tuple)
    return msg


class VectorLoop:
    """``num_envs`` environments of ``task`` driven by ``policy`` (see the module docstring);
    the planner (``checkpoint``'s world model and the head of ``mode``, on ``backend``) is
    loaded once in the main process and serves every ``run``."""

    def __init__(
        self, task: str, policy: str, checkpoint: Any = None, mode: str | None = None, num_envs: int = 8,
        image_size: int = 0, backend: str = "torch", on_divergence: str = "fault", gather: str = "auto",
        device: str = "cpu", **planner_kw: Any,
    ) -> None:  # fmt: skip
        from sims.core.drivers import make_driver

        if policy == "open-loop":
            raise SimConfigError(
                "the open-loop baseline keeps one trajectory per episode in its planner: run it with --envs 1"
            )
        if num_envs < 1:
            raise SimConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.task, self.policy, self.num_envs = task, policy, num_envs
        if gather not in (*GATHER, "auto"):
            raise SimConfigError(f"gather must be one of {(*GATHER, 'auto')}, got {gather!r}")
        self.image_size, self.on_divergence = image_size, on_divergence
        self.server: PlanServer | None = None
        if policy != "expert":
            driver, _ = make_driver(policy, None, checkpoint, mode, backend, device, **planner_kw)
            self.server = PlanServer(driver.planner)  # type: ignore[attr-defined]
        if gather == "auto":  # a GPU wants whole batches; on CPU cores overlapping planning with physics pays
            planner_device = getattr(self.server.planner, "device", None) if self.server is not None else None
            gather = "all" if planner_device is not None and planner_device.type == "cuda" else "ready"
        self.gather = gather

    def run(
        self, seeds: Sequence[int], disturbance: Disturbance | None = None,
        on_result: Callable[[EpisodeResult], None] | None = None,
    ) -> list[EpisodeResult]:  # fmt: skip
        planner = None if self.server is None else self.server.planner
        spec = EpisodeSpec(
            self.task, self.policy, self.image_size,
            planner.config if planner is not None else PlannerConfig(),
            planner.period_s if planner is not None else 0.0,
            disturbance or Disturbance(), self.on_divergence,
        )  # fmt: skip
        return run_many(spec, seeds, self.num_envs, self.server, on_result, self.gather)
