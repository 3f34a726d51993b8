"""The arm as the controllers see it: indices into a MuJoCo model, limits, and state.

``Arm`` resolves joint and actuator names once; ``Arm.read_state`` turns an
``MjData`` (after ``mj_step1`` or ``mj_forward``, so that the mass matrix and bias
forces belong to the current state) into an ``ArmState`` of plain arrays, which is
all the trackers need. A real robot can fill an ``ArmState`` from its own model.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from controllers.exceptions import ConfigError, InputError, UnknownNameError


@dataclass
class ArmState:
    """The arm's state at one control instant.

    q: (n,) joint positions [rad]; qd: (n,) joint velocities [rad/s];
    mass_matrix: (n, n) joint-space inertia [kg m²] (armature included);
    bias: (n,) forces that the motors must cancel to hold q̈ = 0: Coriolis,
    centrifugal and gravity minus passive (damping, springs) [Nm];
    gripper: opening of the gripper [m]; gripper_vel: its rate [m/s];
    external: (n,) joint torques the surroundings exert [Nm] (contacts and end stops, one
    control step old; forces applied to the bodies), as a joint-torque sensor estimates
    them; None when unknown.
    """

    q: np.ndarray
    qd: np.ndarray
    mass_matrix: np.ndarray
    bias: np.ndarray
    gripper: float = 0.0
    gripper_vel: float = 0.0
    external: np.ndarray | None = None


@dataclass(frozen=True)
class GripperSpec:
    """A parallel gripper: finger joints whose positions add up to the opening [m],
    one force actuator (positive opens) and its force range [N]."""

    joints: tuple[str, ...]
    actuator: str
    max_opening: float


def is_finite(value: np.ndarray) -> bool:
    """True when every entry is finite (and none so large that its square overflows).

    One dot product instead of ``np.isfinite(...).all()``: NaN and ±inf propagate
    into the sum of squares, and this runs at control rate."""
    flat = np.ravel(value)
    return math.isfinite(float(flat @ flat))


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: Sequence[str], what: str) -> np.ndarray:
    ids = []
    for name in names:
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            known = [mujoco.mj_id2name(model, kind, k) for k in range(_count(model, kind))]
            raise UnknownNameError(f"unknown {what} {name!r}; the model has {known}")
        ids.append(i)
    return np.asarray(ids, dtype=int)


def _count(model: mujoco.MjModel, kind: mujoco.mjtObj) -> int:
    return {
        mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
        mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu,
        mujoco.mjtObj.mjOBJ_SITE: model.nsite,
    }[kind]


@dataclass
class Arm:
    """Indices and limits of a torque-controlled serial arm inside a MuJoCo model.

    Joint position limits come from the model's joint ranges and torque limits
    from the actuators' control ranges (each actuator must drive one arm joint
    with gear 1); velocity limits are given [rad/s], since MJCF has none.
    """

    model: mujoco.MjModel
    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    velocity_limits: np.ndarray
    site: str | None = None
    gripper: GripperSpec | None = None
    qpos_idx: np.ndarray = field(init=False)
    dof_idx: np.ndarray = field(init=False)
    actuator_idx: np.ndarray = field(init=False)
    q_min: np.ndarray = field(init=False)
    q_max: np.ndarray = field(init=False)
    tau_max: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        m = self.model
        self.joints = tuple(self.joints)
        self.actuators = tuple(self.actuators)
        if len(self.joints) != len(self.actuators):
            raise ConfigError(f"{len(self.joints)} joints but {len(self.actuators)} actuators; expected one each")
        jids = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, self.joints, "joint")
        for j, name in zip(jids, self.joints, strict=True):
            if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ConfigError(f"joint {name!r} is not a hinge or slide joint")
            if not m.jnt_limited[j]:
                raise ConfigError(f"joint {name!r} has no range; the tracker needs position limits")
        self.qpos_idx = m.jnt_qposadr[jids].copy()
        self.dof_idx = m.jnt_dofadr[jids].copy()
        self.q_min = m.jnt_range[jids, 0].copy()
        self.q_max = m.jnt_range[jids, 1].copy()
        self.actuator_idx = _ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, self.actuators, "actuator")
        for a, j, name in zip(self.actuator_idx, jids, self.actuators, strict=True):
            if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT) or m.actuator_trnid[a, 0] != j:
                raise ConfigError(f"actuator {name!r} does not drive joint {m.joint(j).name!r}")
            if abs(m.actuator_gear[a, 0] - 1.0) > 1e-12 or not m.actuator_ctrllimited[a]:
                raise ConfigError(f"actuator {name!r} must be a motor with gear 1 and a control range")
        lo, hi = m.actuator_ctrlrange[self.actuator_idx].T
        if np.any(np.abs(lo + hi) > 1e-9):
            raise ConfigError(f"actuator control ranges must be symmetric, got {list(zip(lo, hi, strict=True))}")
        self.tau_max = hi.copy()
        self.velocity_limits = np.asarray(self.velocity_limits, dtype=float).copy()
        if self.velocity_limits.shape != (self.n,) or np.any(self.velocity_limits <= 0):
            raise ConfigError(f"velocity_limits must be {self.n} positive values [rad/s], got {self.velocity_limits}")
        if self.site is not None:
            self.site_id = int(_ids(m, mujoco.mjtObj.mjOBJ_SITE, [self.site], "site")[0])
        if self.gripper is not None:
            gj = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, self.gripper.joints, "gripper joint")
            self.gripper_qpos_idx = m.jnt_qposadr[gj].copy()
            self.gripper_dof_idx = m.jnt_dofadr[gj].copy()
            ga = int(_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, [self.gripper.actuator], "actuator")[0])
            self.gripper_actuator_idx = ga
            self.gripper_force = float(m.actuator_ctrlrange[ga, 1])
            self._gripper_qpos = [int(i) for i in self.gripper_qpos_idx]
            self._gripper_dofs = [int(i) for i in self.gripper_dof_idx]
        self._contiguous = bool(np.all(np.diff(self.dof_idx) == 1) and np.all(np.diff(self.qpos_idx) == 1))
        self._dofs = slice(int(self.dof_idx[0]), int(self.dof_idx[-1]) + 1)
        self._qpos = slice(int(self.qpos_idx[0]), int(self.qpos_idx[-1]) + 1)
        self._mass = np.zeros((m.nv, m.nv))
        self._views: tuple[np.ndarray, ...] = ()
        self._views_of: mujoco.MjData | None = None

    @property
    def n(self) -> int:
        return len(self.joints)

    def read_state(self, data: mujoco.MjData) -> ArmState:
        """The ArmState of ``data``; call after ``mj_step1`` or ``mj_forward``."""
        views = self._views if self._views_of is data else self._bind(data)
        qpos, qvel, bias, passive, constraint, applied, xfrc, full_qpos, full_qvel = views
        mujoco.mj_fullM(self.model, data, self._mass)
        if self._contiguous:
            s = self._dofs
            mass = self._mass[s, s].copy()
            q, qd = qpos.copy(), qvel.copy()
        else:
            mass = self._mass[np.ix_(self.dof_idx, self.dof_idx)]
            q, qd = qpos[self.qpos_idx], qvel[self.dof_idx]
            bias, passive = bias[self.dof_idx], passive[self.dof_idx]
            constraint, applied = constraint[self.dof_idx], applied[self.dof_idx]
        b = bias - passive
        external = constraint + applied
        if xfrc.any():  # a force on a body (someone pushing the arm): in joint space too
            external = external + self._applied_forces(data)
        g = gv = 0.0
        if self.gripper is not None:
            for i in self._gripper_qpos:
                g += float(full_qpos[i])
            for i in self._gripper_dofs:
                gv += float(full_qvel[i])
        return ArmState(q=q, qd=qd, mass_matrix=mass, bias=b, gripper=g, gripper_vel=gv, external=external)

    def _bind(self, data: mujoco.MjData) -> tuple[np.ndarray, ...]:
        """Views of ``data``'s arrays that ``read_state`` reads, made once per ``MjData``: its
        buffers never move, and taking a view costs about as much as the arithmetic on it."""
        s, p = (self._dofs, self._qpos) if self._contiguous else (slice(None), slice(None))
        self._views = (
            data.qpos[p], data.qvel[s], data.qfrc_bias[s], data.qfrc_passive[s], data.qfrc_constraint[s],
            data.qfrc_applied[s], data.xfrc_applied, data.qpos, data.qvel,
        )  # fmt: skip
        self._views_of = data
        return self._views

    def _applied_forces(self, data: mujoco.MjData) -> np.ndarray:
        """The joint torques (n,) of the Cartesian forces and torques applied to bodies
        (``xfrc_applied``, at each body's centre of mass)."""
        qfrc = np.zeros(self.model.nv)
        for body in np.flatnonzero(np.any(data.xfrc_applied != 0.0, axis=1)):
            wrench = data.xfrc_applied[body]
            mujoco.mj_applyFT(self.model, data, wrench[:3], wrench[3:], data.xipos[body], int(body), qfrc)
        return qfrc[self.dof_idx]

    def check_state(self, state: ArmState) -> None:
        """Raise InputError unless ``state`` has this arm's shapes and finite values."""
        q, qd, mass, bias = state.q, state.qd, state.mass_matrix, state.bias
        n = self.n
        try:
            shapes_ok = q.shape == qd.shape == bias.shape == (n,) and mass.shape == (n, n)
            finite = math.isfinite(float(q @ q + qd @ qd + bias @ bias) + float(mass.sum()))
        except (AttributeError, TypeError, ValueError):
            shapes_ok = finite = False
        if shapes_ok and finite:
            return
        for name, shape in (("q", (n,)), ("qd", (n,)), ("mass_matrix", (n, n)), ("bias", (n,))):
            value = getattr(state, name)
            if np.shape(value) != shape:
                raise InputError(f"state.{name} has shape {np.shape(value)}, expected {shape}")
            if not is_finite(np.asarray(value, dtype=float)):
                raise InputError(f"state.{name} is not finite: {value}")
