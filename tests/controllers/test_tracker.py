"""The QP tracker: limits always hold, targets are reached, failures fall back safely."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from controllers import (
    ConfigError,
    InputError,
    QPTracker,
    TrackerConfig,
    TrackingTarget,
    UnknownNameError,
    make_solver,
)
from sims.panda import scene
from sims.panda.robot import HOME, panda_arm

DT = scene.PHYSICS_DT


def simulate(model, data, arm, tracker, target, seconds):
    """Run the tracker in closed loop; returns the commands."""
    commands = []
    for _ in range(round(seconds / DT)):
        mujoco.mj_step1(model, data)
        cmd = tracker.command(arm.read_state(data), target)
        tracker.apply(cmd, data)
        mujoco.mj_step2(model, data)
        commands.append(cmd)
    return commands


def test_step_response_converges(panda):
    model, data, arm = panda
    tracker = QPTracker(arm)
    goal = HOME + np.array([0.3, -0.2, 0.25, 0.3, -0.4, 0.3, -0.5])
    commands = simulate(model, data, arm, tracker, TrackingTarget(goal, gripper=0.06), 1.5)
    assert np.max(np.abs(data.qpos[:7] - goal)) < 1e-3  # [rad] within 1.5 s
    assert np.max(np.abs(data.qvel[:7])) < 1e-2
    assert abs(data.qpos[7:9].sum() - 0.06) < 2e-3  # the gripper opening
    assert all(c.ok for c in commands)


def test_moving_target_is_tracked_with_small_lag(panda):
    model, data, arm = panda
    tracker = QPTracker(arm)
    errors = []
    for k in range(1000):
        t = k * DT
        q = HOME + 0.2 * np.sin(2 * np.pi * 0.5 * t) * np.ones(7)
        qd = 0.2 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t) * np.ones(7)
        mujoco.mj_step1(model, data)
        tracker.apply(tracker.command(arm.read_state(data), TrackingTarget(q, qd)), data)
        mujoco.mj_step2(model, data)
        if t > 0.5:
            errors.append(np.max(np.abs(data.qpos[:7] - q)))
    assert max(errors) < 0.01  # [rad]


joint_fraction = st.lists(st.floats(0.02, 0.98), min_size=7, max_size=7)
velocity_fraction = st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7)
wild_target = st.lists(st.floats(-4.0, 4.0), min_size=7, max_size=7)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(joint_fraction, velocity_fraction, wild_target)
def test_commands_never_leave_the_actuator_limits(panda, frac, vel, target):
    model, data, arm = panda
    data.qpos[:7] = arm.q_min + np.array(frac) * (arm.q_max - arm.q_min)
    data.qvel[:7] = np.array(vel) * arm.velocity_limits
    mujoco.mj_forward(model, data)
    tracker = QPTracker(arm)
    cmd = tracker.command(arm.read_state(data), TrackingTarget(np.array(target), gripper=0.1))
    assert np.all(np.abs(cmd.torques) <= arm.tau_max + 1e-12)
    assert abs(cmd.gripper_force) <= arm.gripper_force


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(joint_fraction, wild_target)
# found by hypothesis: the warm-started QP ran out of iterations and the fallback let a joint
# overspeed by 1.4 %; a cold retry converges
@example(frac=[0.125, 0.02, 0.02, 0.02, 0.02, 0.02, 0.03125], target=[0.0, 0.0, 0.0, 0.0, 0.0, 2.0, -2.03125])
def test_no_joint_passes_its_limit_in_simulation(panda_model, frac, target):
    """MuJoCo's own joint-limit constraints (and contacts, since random postures can put the
    arm through the table) are switched off: only the tracker's braking margin keeps the
    joints in range, for any target, inside or outside the ranges."""
    model = mujoco.MjModel.from_xml_string(scene.scene_xml("nolimits", ""))
    arm = panda_arm(model)
    model.jnt_limited[:7] = 0
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(model)
    margin = TrackerConfig().position_margin
    data.qpos[:7] = arm.q_min + margin + np.array(frac) * (arm.q_max - arm.q_min - 2 * margin)
    mujoco.mj_forward(model, data)
    tracker = QPTracker(arm)
    q_target = np.array(target)
    worst = np.inf
    for _ in range(round(0.6 / DT)):
        mujoco.mj_step1(model, data)
        tracker.apply(tracker.command(arm.read_state(data), TrackingTarget(q_target)), data)
        mujoco.mj_step2(model, data)
        q = data.qpos[:7]
        worst = min(worst, float(np.min(np.minimum(q - arm.q_min, arm.q_max - q))))
        assert np.all(np.abs(data.qvel[:7]) <= arm.velocity_limits * 1.01)
    assert worst >= 0.0, f"a joint went {-worst:.4f} rad past its limit"


BACKENDS = {
    "osqp": (TrackerConfig(), 1e-4),  # OSQP's own tolerance (eps 1e-5 on the scaled problem)
    "osqp_no_shortcut": (TrackerConfig(unconstrained_shortcut=False), 1e-4),
    "qp:daqp": (TrackerConfig(solver="qp:daqp"), 1e-9),  # an active-set solver: exact
    "qp:osqp": (TrackerConfig(solver="qp:osqp"), 1e-4),
}


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_the_qp_itself_respects_the_torque_limits_before_any_clip(panda_model, backend):
    """The torques the QP plans, M q̈ + h from its own q̈, stay within the limits to the solver's
    tolerance over warm-started closed-loop trajectories toward random far targets; the final
    clip of the command only ever removes solver round-off. Counted: the steps the limits
    were active on (the test must load them) and the steps the clip changed by more than that."""
    config, tolerance = BACKENDS[backend]
    arm = panda_arm(panda_model)
    data = mujoco.MjData(panda_model)
    data.qpos[:7], data.qpos[7:9] = HOME, 0.04
    mujoco.mj_forward(panda_model, data)
    tracker = QPTracker(arm, config)
    rng = np.random.default_rng(0)
    steps = active = clipped = 0
    for _ in range(6):
        target = np.clip(HOME + rng.uniform(-1.5, 1.5, 7), arm.q_min - 0.3, arm.q_max + 0.3)
        for _ in range(150):
            mujoco.mj_step1(panda_model, data)
            state = arm.read_state(data)
            cmd = tracker.command(state, TrackingTarget(target, gripper=0.04))
            assert cmd.ok, cmd.status
            planned = np.abs(state.mass_matrix @ cmd.qdd + state.bias) / arm.tau_max
            steps += 1
            active += bool(np.max(planned) > 1 - 1e-3)
            clipped += bool(np.max(planned) > 1 + tolerance)
            tracker.apply(cmd, data)
            mujoco.mj_step2(panda_model, data)
    assert active >= 0.05 * steps, f"the torque limits were active on {active} of {steps} steps only"
    assert clipped == 0, f"{clipped} of {steps} steps needed the clip beyond the solver's tolerance"


@pytest.mark.parametrize("brake", [True, False])
def test_braking_holds_a_joint_an_impulse_drives_toward_its_range(panda_model, brake):
    """30 Nm on the wrist (joint 6, 12 Nm motor) for 20 ms, 40 mrad from its upper range: the
    QP has no solution while the push lasts. Braking within the torque limits stops the joint
    in range; going limp, it passes the range by tens of mrad. MuJoCo's end stops are off, so
    only the tracker holds the joint."""
    model = mujoco.MjModel.from_xml_string(scene.scene_xml("nolimits", ""))
    arm = panda_arm(model)
    model.jnt_limited[:7] = 0
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(model)
    q0 = HOME.copy()
    q0[5] = arm.q_max[5] - 0.04
    data.qpos[:7] = q0
    mujoco.mj_forward(model, data)
    tracker = QPTracker(arm, TrackerConfig(brake_when_infeasible=brake))
    target = TrackingTarget(np.where(np.arange(7) == 5, arm.q_max + 0.2, q0))  # pressing on, beyond the range
    clearance, statuses = np.inf, set()
    for k in range(round(0.5 / DT)):
        data.qfrc_applied[5] = 30.0 if k * DT < 0.02 else 0.0
        mujoco.mj_step1(model, data)
        cmd = tracker.command(arm.read_state(data), target)
        statuses.add(cmd.status.split(" ")[0])
        tracker.apply(cmd, data)
        mujoco.mj_step2(model, data)
        clearance = min(clearance, float(arm.q_max[5] - data.qpos[5]))
    assert ("braking" in statuses) == brake and ("fallback:" in statuses) != brake
    if brake:
        assert clearance > 0.0
    else:
        assert clearance < -0.02  # [rad] past the range: the case braking is for


def test_bad_input_and_configuration_raise_typed_errors(panda):
    model, data, arm = panda
    tracker = QPTracker(arm)
    state = arm.read_state(data)
    with pytest.raises(InputError, match=r"shape \(6,\), expected \(7,\)"):
        tracker.command(state, TrackingTarget(np.zeros(6)))
    with pytest.raises(InputError, match="not finite"):
        tracker.command(state, TrackingTarget(np.full(7, np.nan)))
    bad = arm.read_state(data)
    bad.qd[2] = np.inf
    with pytest.raises(InputError, match=r"state\.qd"):
        tracker.command(bad, TrackingTarget(HOME))
    with pytest.raises(ConfigError, match="kp"):
        QPTracker(arm, TrackerConfig(kp=-1.0))
    with pytest.raises(ConfigError, match="dt"):
        TrackerConfig(dt=0.0)
    with pytest.raises(ConfigError, match="contact_yield"):
        TrackerConfig(contact_yield=(1.0, 0.5))
    with pytest.raises(ConfigError, match="limit_guard"):
        TrackerConfig(limit_guard=-0.1)
    with pytest.raises(UnknownNameError, match="unknown joint 'elbow'"):
        from controllers import Arm

        Arm(model, ("joint1", "elbow"), ("act_joint1", "act_joint2"), np.ones(2))
    with pytest.raises(UnknownNameError, match="expected 'osqp' or 'qp:<backend>'"):
        make_solver("gurobi")
    with pytest.raises(UnknownNameError, match="not installed"):
        make_solver("qp:no_such_solver")


# Postures from PickPlace where contacts load the wrist (joint 6, 12 Nm) toward its upper range
# while the target presses on: behaviour cloning's seed 5008 (the hand on the plate) and the
# planner's seed 3084 (the hand on the tilted cube, pushing with 14 Nm, more than the motor has).
PRESSED = {
    "hand on plate": (5008, [0.34075, 0.81945, 0.11528, -2.13955, 0.27759, 3.70342, 1.17358, 0.00001, -0.00001,
                             0.46938, -0.18923, 0.02, 0.97999, 0.0, 0.0, -0.19905],
                      [0.07606, 0.11879, 0.03463, -0.00515, 0.25367, 0.47964, -0.27778],
                      [0.33623, 0.93574, 0.12152, -2.09643, 0.27686, 3.69293, 1.16645]),
    "hand on cube": (3084, [-0.54995, 0.80581, 0.1431, -2.23575, -0.77901, 3.7225, 0.22739, 0.02036, 0.019,
                            0.5694, -0.08585, 0.03936, 0.63538, 0.56753, 0.04061, 0.52208],
                     [-0.09161, 0.05435, 0.00998, 0.1171, -0.30967, 0.01637, 0.24497, -0.01023, 0.01324,
                      0.00299, -0.0026, 0.00334, 0.0315, -0.03387, 0.10048],
                     [-0.51311, 0.89956, 0.10938, -2.23158, -0.81502, 3.7525, 0.24049]),
}  # fmt: skip
GUARDS = {
    "both": TrackerConfig(),
    "neither": TrackerConfig(limit_guard=0.0, contact_yield=None),
    "no yield": TrackerConfig(contact_yield=None),
}


@pytest.mark.parametrize(
    ("scene", "guards", "holds"),
    [("hand on plate", "both", True), ("hand on plate", "neither", False),
     ("hand on cube", "both", True), ("hand on cube", "no yield", False)],
)  # fmt: skip
def test_a_contact_does_not_push_a_joint_past_its_range(scene, guards, holds):
    """The QP, blind to contacts, does not brake the wrist against them. With the guard its motor
    cancels the measured push near the range; where the push is beyond the motor, the arm
    yields (stops pressing) too. Without them the wrist ends on its end stop."""
    from sims.panda.env import PandaEnv

    seed, qpos, qvel, q_target = PRESSED[scene]
    env = PandaEnv("pickplace", image_size=0)
    env.reset(seed=seed)
    model, data, arm = env.model, env.data, env.arm
    data.qpos[:] = qpos
    data.qvel[:] = 0.0
    data.qvel[: len(qvel)] = qvel
    mujoco.mj_forward(model, data)
    tracker = QPTracker(arm, GUARDS[guards])
    target = TrackingTarget(np.array(q_target), gripper=0.0)
    clearance = np.inf
    for _ in range(round(2.0 / DT)):
        mujoco.mj_step1(model, data)
        tracker.apply(tracker.command(arm.read_state(data), target), data)
        mujoco.mj_step2(model, data)
        q = data.qpos[:7]
        clearance = min(clearance, float(np.min(np.minimum(q - arm.q_min, arm.q_max - q))))
    env.close()
    if holds:
        assert clearance >= TrackerConfig().position_margin / 2, f"the wrist came within {clearance:.4f} rad"
    else:
        assert clearance < 0.005, "the scenario no longer pushes the wrist to its range"


def test_the_external_torques_include_a_force_pushing_on_a_link(panda):
    """A 20 N push on the hand's centre of mass reads as Jᵀ F on the joints, as a joint-torque
    sensor would see it, so the guard near a range sees a shove as it sees a contact."""
    model, data, arm = panda
    hand = model.body("hand").id
    quiet = arm.read_state(data).external.copy()
    data.xfrc_applied[hand, :3] = [20.0, 0.0, 0.0]
    pushed = arm.read_state(data).external
    jac = np.zeros((3, model.nv))
    mujoco.mj_jacBodyCom(model, data, jac, None, hand)
    np.testing.assert_allclose(pushed - quiet, (jac.T @ np.array([20.0, 0.0, 0.0]))[arm.dof_idx], atol=1e-9)
    data.xfrc_applied[hand] = 0.0
