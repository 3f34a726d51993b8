"""The planner on a robot's computer: ONNX Runtime and the QP tracker, without torch.

Two steps, run by ``.ci/run`` in two virtual environments:

- ``write DIR`` (the full environment): export the shipped Push checkpoint's velocity head,
  and save held-out observations (report seeds 3000–3004, a few frames into each
  episode), their goals, torch's targets for them, the scene's MJCF and the arm's names
  and limits;
- ``check DIR [--no-torch]`` (an environment with odeplan installed without its
  dependencies, plus numpy, onnxruntime and the tracker's): plan with
  ``odeplan.runtime.OnnxPlanner``, require torch's targets within 1e-4, then close the
  loop: the receding horizon replans every 0.125 s and ``controllers.QPTracker`` follows
  its targets in MuJoCo for 1.5 s within every limit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SEEDS = range(3000, 3005)


def write(folder: Path) -> None:
    from odeplan.export import export_planner
    from odeplan.planner import Planner
    from sims import registry
    from sims.core.drivers import shipped_checkpoint
    from sims.panda import scene

    folder.mkdir(parents=True, exist_ok=True)
    checkpoint = shipped_checkpoint("push")
    export_planner(checkpoint, "velocity", folder / "push_velocity.onnx")
    planner = Planner.load(checkpoint / "world", checkpoint / "idm-velocity")
    env = registry.make_env("push", image_size=0)
    observations, goals = [], []
    try:
        for seed in SEEDS:
            obs = env.reset(seed)
            assert env.goal is not None
            for k in range(int(seed) % 5 * 50):  # up to 0.4 s in, the expert moving the arm
                if k % 25 == 0:  # a new expert target every 20 Hz frame
                    obs, target = env.observe(), env.expert_target(obs)
                env.control_step(target)
            observations.append(env.observe())
            goals.append(env.goal.observation())
    finally:
        env.close()
    stacked = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    goal = {k: np.stack([g[k] for g in goals]) for k in goals[0]}
    targets = planner.plan(stacked, goal).targets
    np.savez(folder / "observations.npz", **{f"obs/{k}": v for k, v in stacked.items()},
             **{f"goal/{k}": v for k, v in goal.items()}, targets=targets)  # fmt: skip
    (folder / "scene.xml").write_text(scene.scene_xml("push", "", image_size=64))
    arm = {"joints": scene.ARM_JOINTS, "actuators": scene.ARM_ACTUATORS, "velocity_limits": scene.VELOCITY_LIMITS,
           "site": scene.GRIP_SITE, "fingers": scene.FINGER_JOINTS, "gripper": scene.GRIPPER_ACTUATOR,
           "max_opening": scene.GRIPPER_MAX_OPENING, "dt": scene.PHYSICS_DT}  # fmt: skip
    (folder / "arm.json").write_text(json.dumps(arm))
    print(f"wrote {folder}: the ONNX planner, {len(SEEDS)} observations and torch's targets, the scene")


def check(folder: Path, no_torch: bool) -> None:
    if no_torch:
        try:
            import torch  # noqa: F401
        except ImportError:
            pass
        else:
            raise SystemExit("torch is importable here: this check must run without it")
    import mujoco

    from controllers import Arm, GripperSpec, QPTracker, TrackerConfig, TrackingTarget
    from odeplan.runtime import OnnxPlanner

    data = np.load(folder / "observations.npz")
    obs = {k.removeprefix("obs/"): data[k] for k in data.files if k.startswith("obs/")}
    goal = {k.removeprefix("goal/"): data[k] for k in data.files if k.startswith("goal/")}
    planner = OnnxPlanner(folder / "push_velocity.onnx")
    worst = float(np.abs(planner.plan(obs, goal).targets - data["targets"]).max())
    assert worst < 1e-4, f"ONNX Runtime targets differ from torch's by {worst:.2e}"

    spec = json.loads((folder / "arm.json").read_text())
    model = mujoco.MjModel.from_xml_string((folder / "scene.xml").read_text())
    sim = mujoco.MjData(model)
    gripper = GripperSpec(tuple(spec["fingers"]), spec["gripper"], spec["max_opening"])
    limits = np.array(spec["velocity_limits"])
    arm = Arm(model, tuple(spec["joints"]), tuple(spec["actuators"]), limits, site=spec["site"], gripper=gripper)
    tracker = QPTracker(arm, TrackerConfig(dt=spec["dt"]))
    first = {k: v[0] for k, v in obs.items()}
    sim.qpos[arm.qpos_idx] = first["joint_states"]
    sim.qpos[arm.gripper_qpos_idx] = first["gripper_states"]
    mujoco.mj_forward(model, sim)
    planner.reset({k: v[0] for k, v in goal.items()})
    steps, replans, fallbacks, beyond = int(1.5 / spec["dt"]), 0, 0, 0
    for k in range(steps):
        t = k * spec["dt"]
        state = arm.read_state(sim)
        if planner.due(t):  # the world model sees the arm as it is now (objects as first observed)
            planner.step({**first, "joint_states": state.q.copy()}, t)
            replans += 1
        target = planner.target(t)[0]
        command = tracker.command(state, TrackingTarget(target[:7], gripper=float(target[7])))
        fallbacks += not command.ok
        tracker.apply(command, sim)
        mujoco.mj_step(model, sim)
        q = sim.qpos[arm.qpos_idx]
        beyond += int(np.any(q < arm.q_min - 1e-3) or np.any(q > arm.q_max + 1e-3))
        beyond += int(np.any(np.abs(sim.qvel[arm.dof_idx]) > arm.velocity_limits * 1.01))
        assert np.all(np.isfinite(sim.qpos)), f"the simulation diverged at t = {t:.3f} s"
    assert replans in (12, 13), replans  # every 0.125 s over 1.5 s
    assert fallbacks == 0 and beyond == 0, (fallbacks, beyond)
    print(f"ONNX Runtime planner: targets within {worst:.1e} of torch's; {replans} replans and {steps} tracked "
          f"control steps in MuJoCo{' without torch' if no_torch else ''}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=("write", "check"))
    parser.add_argument("folder", type=Path)
    parser.add_argument("--no-torch", action="store_true", help="check: require that torch cannot be imported")
    args = parser.parse_args(argv)
    write(args.folder) if args.step == "write" else check(args.folder, args.no_torch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
