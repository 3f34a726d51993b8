"""MJCF composition: the table scene, the Panda and a task's objects in one model.

The scene is plain MJCF text: a template with the robot (``assets/panda.xml``)
and the task's bodies pasted in. Objects collide with the arm and the table; the
arm's own links do not collide with each other (their capsules are coarse and
overlap near the joints).
"""

from __future__ import annotations

from pathlib import Path

import mujoco

ASSETS = Path(__file__).parent / "assets"
PHYSICS_DT = 0.002  # [s] 500 Hz

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"act_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
GRIPPER_ACTUATOR = "act_gripper"
GRIP_SITE = "grip_site"
CAMERA = "agentview"  # the policy's camera
OVERVIEW = "overview"  # a wider view for videos

# Franka's published limits.
TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # [Nm]
VELOCITY_LIMITS = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)  # [rad/s]
GRIPPER_FORCE = 70.0  # [N]
GRIPPER_MAX_OPENING = 0.08  # [m], both fingers together

_TEMPLATE = """
<mujoco model="odeplan_{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="{offwidth}" offheight="{offheight}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.004 1"/>
    <default class="panda">
      <joint axis="0 0 1" armature="0.1" damping="1"/>
      <default class="panda_link">
        <geom type="capsule" rgba="0.92 0.92 0.95 1" contype="2" conaffinity="1"/>
      </default>
      <default class="panda_hand">
        <geom rgba="0.25 0.25 0.28 1" contype="2" conaffinity="1"/>
      </default>
      <default class="panda_finger">
        <joint type="slide" range="0 0.04" armature="0.01" damping="2"/>
      </default>
      <default class="panda_finger_pad">
        <geom type="box" size="0.01 0.009 0.02" rgba="0.2 0.2 0.22 1" contype="2" conaffinity="1"
              condim="4" friction="1.5 0.02 0.002" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
    <default class="object">
      <geom contype="1" conaffinity="3" condim="4" friction="1 0.01 0.001"/>
    </default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64"
             rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3"/>
    <material name="table" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 3" dir="0 0 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="table" type="plane" size="1.2 1.2 0.05" material="table" contype="1" conaffinity="3"/>
    <camera name="{camera}" pos="1.2 0 0.75" xyaxes="0 1 0 -0.680 0 0.733" fovy="55"/>
    <camera name="{overview}" pos="1.35 -0.9 1.0" xyaxes="0.555 0.832 0 -0.42 0.28 0.863" fovy="50"/>
    {robot}
    {objects}
  </worldbody>
  <tendon>
    <fixed name="gripper">
      <joint joint="finger_joint1" coef="0.5"/>
      <joint joint="finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>
  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solref="0.005 1"/>
  </equality>
  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>
  <actuator>
    {actuators}
    <motor name="{gripper}" tendon="gripper" ctrlrange="-{gripper_force} {gripper_force}"/>
  </actuator>
</mujoco>
"""


def _robot_body() -> str:
    text = (ASSETS / "panda.xml").read_text()
    start = text.index("<mujocoinclude>") + len("<mujocoinclude>")
    return text[start : text.index("</mujocoinclude>")]


def scene_xml(name: str, objects: str, image_size: int = 64) -> str:
    """The MJCF text of the table scene with the Panda and ``objects`` (MJCF bodies)."""
    actuators = "\n    ".join(
        f'<motor name="{a}" joint="{j}" ctrlrange="-{t} {t}"/>'
        for a, j, t in zip(ARM_ACTUATORS, ARM_JOINTS, TORQUE_LIMITS, strict=True)
    )
    size = max(int(image_size), 64)
    return _TEMPLATE.format(
        name=name,
        dt=PHYSICS_DT,
        offwidth=size,
        offheight=size,
        camera=CAMERA,
        overview=OVERVIEW,
        robot=_robot_body(),
        objects=objects,
        actuators=actuators,
        gripper=GRIPPER_ACTUATOR,
        gripper_force=GRIPPER_FORCE,
    )


def build_model(name: str, objects: str = "", image_size: int = 64) -> mujoco.MjModel:
    """Compile the scene. Raises ``mujoco.FatalError``-derived ``ValueError`` on bad MJCF."""
    return mujoco.MjModel.from_xml_string(scene_xml(name, objects, image_size))
