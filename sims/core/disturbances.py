"""Disturbances: what goes wrong between plans, in physical units, for ``bench robust``.

A disturbance acts only on what the policy sees (``observe``) or on the world (``act``:
MuJoCo's state, applied forces, the goal), never on the policy's own internals; the loop
charges late plans to simulated time as it does the measured compute time. Each draws
from a generator seeded by the episode's seed and its own name, so the same seeds give
the same disturbances for every policy. Adding one is a small class and an entry in
``DISTURBANCES``; ``scaled(k)`` gives the same disturbance at k times its magnitudes.

What an environment offers them (``sims.core.loop.LoopEnv``): ``observation_units()`` (the
kind of quantity of every observed value), ``disturbable()`` (which of 'object', 'goal' and
'arm' it can have moved; a disturbance needing another is not applicable there),
``displace_object(offset)``, ``move_goal(offset)`` (the new goal), ``shove_body()`` (the
link an external force pushes) and, with camera frames, ``observed_camera()`` (the model and
the id of the camera the policy sees through) and ``reobserve()`` (the observation made again).
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np

from sims.core.goal import Goal
from sims.exceptions import SimConfigError


@dataclass(frozen=True)
class Event:
    """Something a disturbance did: what (with when), and the new goal if it moved one."""

    message: str
    goal: Goal | None = None


class NotApplicableError(SimConfigError):
    """The environment cannot take this disturbance (no object to displace, no goal to move)."""


@dataclass
class Disturbance:
    """Base: no effect. ``reset`` at the start of every episode, ``observe`` on what the driver
    is handed, ``act`` before every control step; ``episode`` wraps the whole episode (the
    driver it yields drives it; whatever it changed is put back after)."""

    name: ClassVar[str] = "nominal"
    needs: ClassVar[str | None] = None  # what of the world it changes (see ``LoopEnv.disturbable``)

    def check(self, env: Any) -> None:
        """``NotApplicableError`` before an episode starts if ``env`` cannot take this disturbance."""
        if self.needs is not None and self.needs not in env.disturbable():
            raise NotApplicableError(f"{env.task} cannot take the {self.name!r} disturbance (it has no {self.needs})")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value >= 0):
                raise SimConfigError(f"{self.name}: {f.name} must be finite and >= 0, got {value}")
        self.rng = np.random.default_rng(0)

    def reset(self, env: Any, seed: int) -> None:
        self.rng = np.random.default_rng([seed, zlib.crc32(self.name.encode())])

    def observe(self, obs: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
        return obs

    def act(self, env: Any, t: float) -> Event | None:
        return None

    @contextmanager
    def episode(self, env: Any, driver: Any) -> Iterator[Any]:
        yield driver

    def scaled(self, factor: float) -> Disturbance:
        """The same disturbance with every magnitude (not its timing) times ``factor``."""
        timing = {"at_s", "duration_s"}
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name) * factor for f in dataclasses.fields(self) if f.name not in timing}
        )

    def describe(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass
class SensorNoise(Disturbance):
    """Gaussian noise on every observed value, by kind of quantity (standard deviations): joint
    encoders [rad], joint velocities [rad/s], finger positions [m], the end effector's position
    [m] and orientation [rad], object positions [m] and angles [rad] (a depth camera's pose
    estimate) and velocities [m/s]. Dimensions that hardly move in the demonstrations get the
    same noise. Object velocities draw from a stream of their own, so that the other values'
    noise is what it was before environments observed them."""

    name: ClassVar[str] = "noise"
    joint_rad: float = 0.005  # an encoder behind a flexible gearbox (Franka's resolve ~1e-4 rad)
    joint_vel_rad_s: float = 0.05  # differentiated encoder readings at 1 kHz, filtered
    gripper_m: float = 0.0005
    ee_m: float = 0.003  # a tracked marker on the hand, as a motion-capture or camera gives it
    ee_rad: float = 0.005
    object_m: float = 0.003  # a cheap depth camera's pose estimate at under a metre
    object_rad: float = 0.02
    object_m_s: float = 0.03  # positions 3 mm apart differenced over 0.15 s (Pusher's ``object_vel``)

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        sigma = {"joint_rad": self.joint_rad, "joint_vel": self.joint_vel_rad_s, "gripper_m": self.gripper_m,
                 "ee_m": self.ee_m, "object_m": self.object_m, "object_rad": self.object_rad,
                 "object_m_s": self.object_m_s}  # fmt: skip
        self.sigmas, self.quaternions, self.own = {}, [], {}
        for key, units in env.observation_units().items():
            if units and units[0] == "quat":
                self.quaternions.append(key)
            else:
                self.sigmas[key] = np.array([sigma[u] for u in units])
            if units and units[0] == "object_m_s":
                self.own[key] = np.random.default_rng([seed, zlib.crc32(key.encode())])

    def observe(self, obs: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
        out = dict(obs)
        for key, sigma in self.sigmas.items():
            if key in out and sigma.size:
                out[key] = out[key] + self.own.get(key, self.rng).normal(0.0, 1.0, sigma.shape) * sigma
        for key in self.quaternions:  # a small rotation: half-angle noise on the vector part, renormalised
            if key in out:
                q = out[key] + np.r_[0.0, self.rng.normal(0.0, self.ee_rad / 2, 3)]
                out[key] = q / np.linalg.norm(q)
        return out


@dataclass
class StaleObservations(Disturbance):
    """A share of the observations the driver is handed are the previous one again (a dropped
    camera or state-estimator message)."""

    name: ClassVar[str] = "stale"
    share: float = 0.3

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        self.last: dict[str, np.ndarray] | None = None

    def observe(self, obs: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
        if self.last is not None and self.rng.random() < self.share:
            return self.last
        self.last = obs
        return obs


def _direction(rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(-np.pi, np.pi)
    return np.array([np.cos(angle), np.sin(angle)])


@dataclass
class Once(Disturbance):
    """Base of a disturbance that happens once, at ``at_s`` [s] of simulated time."""

    at_s: float = 2.0

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        self.done = False

    def act(self, env: Any, t: float) -> Event | None:
        if self.done or t < self.at_s:
            return None
        self.done = True
        return self.happen(env, t)

    def happen(self, env: Any, t: float) -> Event:
        raise NotImplementedError


@dataclass
class ObjectDisplaced(Once):
    """Once, at ``at_s`` [s], the object moved ``distance_m`` [m] in a random direction over the
    table (pushed; a cube in the gripper is knocked out onto the table)."""

    name: ClassVar[str] = "displace"
    needs: ClassVar[str | None] = "object"
    distance_m: float = 0.05

    def happen(self, env: Any, t: float) -> Event:
        d = _direction(self.rng)  # its heading is in the message: which moves fail is read from it
        moved = env.displace_object(self.distance_m * d)
        return Event(f"object {'displaced' if moved else 'could not be displaced'} {self.distance_m * 100:.1f} cm at "
                     f"{t:.2f} s, heading {np.degrees(np.arctan2(d[1], d[0])):+.0f} deg from the x axis")  # fmt: skip


@dataclass
class ArmShoved(Disturbance):
    """Once, at ``at_s`` [s], an external force of ``force_n`` [N] in a random horizontal
    direction on the arm's end link for ``duration_s`` [s] (someone bumps the arm)."""

    name: ClassVar[str] = "shove"
    needs: ClassVar[str | None] = "arm"
    force_n: float = 40.0
    duration_s: float = 0.1
    at_s: float = 1.5

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        self.state, self.force = "before", np.r_[self.force_n * _direction(self.rng), 0.0]

    def act(self, env: Any, t: float) -> Event | None:
        if self.state == "before" and t >= self.at_s:
            self.state, self.body = "pushing", env.shove_body()
            env.data.xfrc_applied[self.body, :3] = self.force
            return Event(f"arm shoved with {self.force_n:.0f} N for {self.duration_s:.2f} s at {t:.2f} s")
        if self.state == "pushing" and t >= self.at_s + self.duration_s:
            self.state = "after"
            env.data.xfrc_applied[self.body, :] = 0.0
        return None


@dataclass
class LatePlans(Disturbance):
    """Every decision takes effect ``extra_s`` [s] later than its compute time alone would make
    it (a slower computer, a network hop): charged to simulated time, as the loop charges the
    measured compute time. The planner charges it itself; other drivers are delayed around."""

    name: ClassVar[str] = "late"
    extra_s: float = 0.1

    @contextmanager
    def episode(self, env: Any, driver: Any) -> Iterator[Any]:
        planner = getattr(driver, "planner", None)
        if planner is not None and hasattr(planner.config, "extra_latency_s"):
            config = planner.config
            planner.config = dataclasses.replace(config, extra_latency_s=config.extra_latency_s + self.extra_s)
            try:
                yield driver
            finally:
                planner.config = config
        else:
            yield Delayed(driver, self.extra_s)


class Delayed:
    """A driver whose every decision takes effect ``delay_s`` [s] after it was asked for; the
    previous target holds meanwhile."""

    def __init__(self, inner: Any, delay_s: float) -> None:
        self.inner, self.delay_s, self.name = inner, delay_s, inner.name
        self.previous: np.ndarray | None = None
        self.effective = 0.0

    def reset(self, obs: dict[str, np.ndarray], goal: Goal) -> None:
        self.previous, self.effective = None, 0.0
        self.inner.reset(obs, goal)

    def due(self, time: float) -> bool:
        return bool(self.inner.due(time))

    def step(self, obs: dict[str, np.ndarray], time: float) -> None:
        try:
            self.previous = np.array(self.inner.target(time), dtype=np.float64)
        except Exception:  # no decision yet: nothing to hold
            self.previous = None
        self.inner.step(obs, time)
        self.effective = time + self.delay_s

    def target(self, time: float) -> np.ndarray:
        if self.previous is not None and self.previous.size and time < self.effective:
            return self.previous
        return np.asarray(self.inner.target(time))

    def report(self) -> dict[str, Any]:
        return dict(self.inner.report())

    def defer(self, time: float) -> None:
        self.inner.defer(time)

    def set_goal(self, goal: Goal) -> None:
        self.inner.set_goal(goal)

    def __getattr__(self, name: str) -> Any:  # what else the delayed driver offers (a label, a preview)
        return getattr(self.__dict__["inner"], name)


@dataclass
class GoalMoved(Once):
    """Once, at ``at_s`` [s], the goal moves ``distance_m`` [m] in a random direction (Push's
    target region, PickPlace's plate); the driver is told the new goal observation."""

    name: ClassVar[str] = "goal"
    needs: ClassVar[str | None] = "goal"
    distance_m: float = 0.06
    at_s: float = 1.5

    def happen(self, env: Any, t: float) -> Event:
        goal = env.move_goal(self.distance_m * _direction(self.rng))
        what = "goal could not be moved" if goal is None else f"goal moved {self.distance_m * 100:.1f} cm"
        return Event(f"{what} at {t:.2f} s", goal)


@dataclass
class Brightness(Disturbance):
    """Camera frames brighter or darker by up to ``share`` of full scale, one draw per episode
    (pixel models; state observations are unchanged)."""

    name: ClassVar[str] = "brightness"
    share: float = 0.2

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        self.offset = 255.0 * self.share * self.rng.choice([-1.0, 1.0])

    def observe(self, obs: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
        if "agentview_rgb" not in obs:
            return obs
        image = np.clip(obs["agentview_rgb"].astype(np.float64) + self.offset, 0, 255).astype(np.uint8)
        return {**obs, "agentview_rgb": image}


@dataclass
class CameraShift(Disturbance):
    """The camera knocked ``shift_m`` [m] in a random direction and turned ``turn_rad`` [rad]
    about a random axis, one draw per episode, from the first frame on (pixel models; the goal
    image was taken before). Put back after the episode."""

    name: ClassVar[str] = "camera"
    needs: ClassVar[str | None] = "camera"
    shift_m: float = 0.02
    turn_rad: float = np.deg2rad(2.0)

    def reset(self, env: Any, seed: int) -> None:
        super().reset(env, seed)
        model, cam = env.observed_camera()
        self.fresh = env
        if not hasattr(self, "home"):
            self.home = model.cam_pos[cam].copy(), model.cam_quat[cam].copy()
        direction, axis = self.rng.normal(size=3), self.rng.normal(size=3)
        turn = np.r_[np.cos(self.turn_rad / 2), np.sin(self.turn_rad / 2) * axis / np.linalg.norm(axis)]
        model.cam_pos[cam] = self.home[0] + self.shift_m * direction / np.linalg.norm(direction)
        mujoco.mju_mulQuat(model.cam_quat[cam], self.home[1], turn)  # the Hamilton product quat ⊗ turn

    def observe(self, obs: dict[str, np.ndarray], t: float) -> dict[str, np.ndarray]:
        env = getattr(self, "fresh", None)
        if env is not None:  # the episode's first frame was rendered before the knock
            self.fresh = None
            if "agentview_rgb" in obs:
                obs = {**obs, "agentview_rgb": env.reobserve()["agentview_rgb"]}
        return obs

    @contextmanager
    def episode(self, env: Any, driver: Any) -> Iterator[Any]:
        try:
            yield driver
        finally:
            if hasattr(self, "home"):
                model, cam = env.observed_camera()
                model.cam_pos[cam], model.cam_quat[cam] = self.home
                del self.home


DISTURBANCES: dict[str, type[Disturbance]] = {
    d.name: d
    for d in (SensorNoise, StaleObservations, ObjectDisplaced, ArmShoved, LatePlans, GoalMoved, Brightness, CameraShift)
}
DEFAULT_SET = ("noise", "stale", "displace", "shove", "late", "goal")
PIXEL_SET = ("brightness", "camera")  # what only a policy that sees camera frames meets


def make_disturbances(names: str | None, scale: float = 1.0) -> list[Disturbance]:
    """The disturbances of comma-separated ``names`` (``DEFAULT_SET`` when None) at ``scale`` times
    their default magnitudes; ``name:field=value…`` sets fields, unscaled, in their units
    (``goal:at_s=0:distance_m=0.03``: the goal moved 3 cm from the first frame on)."""
    if not (np.isfinite(scale) and scale > 0):
        raise SimConfigError(f"scale must be a positive factor, got {scale}")
    chosen = [n.strip() for n in names.split(",") if n.strip()] if names else list(DEFAULT_SET)
    families = [entry.split(":")[0].strip() for entry in chosen]
    unknown = [n for n in families if n not in DISTURBANCES]
    if unknown:
        raise SimConfigError(f"unknown disturbance(s) {unknown}; expected some of {', '.join(DISTURBANCES)}")
    if twice := sorted({n for n in families if families.count(n) > 1}):  # results are keyed by name
        raise SimConfigError(f"disturbance(s) {twice} given more than once in {names!r}; give each family once")
    return [_with_fields(DISTURBANCES[n]().scaled(scale), entry) for n, entry in zip(families, chosen, strict=True)]


def _with_fields(disturbance: Disturbance, entry: str) -> Disturbance:
    """``disturbance`` with the ``:field=value`` settings of ``entry`` (its name first)."""
    fields = {f.name for f in dataclasses.fields(disturbance)}
    values: dict[str, float] = {}
    for part in entry.split(":")[1:]:
        key, sep, text = (piece.strip() for piece in part.partition("="))
        if not sep or key not in fields:
            expected = f"field=value for a field of {disturbance.name!r}, one of {', '.join(sorted(fields))}"
            raise SimConfigError(f"{entry!r}: {part!r} is not {expected}")
        try:
            values[key] = float(text)
        except ValueError:
            raise SimConfigError(f"{entry!r}: {key} must be a number, got {text!r}") from None
    return dataclasses.replace(disturbance, **values)
