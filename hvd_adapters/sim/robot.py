# ruff: noqa: E501  (MJCF templates read best unwrapped)
"""The WB-Sim robot: an MJCF model shaped like the Galaxea R1.

Layout of the 21 action dims (matches ``hierarchy.PRESETS["r1_21dof"]``)::

    [0:3]   base    (vx, vy, wz) velocity command in the robot frame
    [3:7]   torso   4 joint position targets (knee pitch, hip pitch, waist pitch, waist yaw)
    [7:13]  left arm 6 joint position targets, [13] left gripper (0 open .. 1 closed)
    [14:20] right arm 6 joint position targets, [20] right gripper

The model is deliberately light (primitive geoms, no gravity on the robot, contacts only
between the base and the furniture) so that state-only stepping runs at thousands of steps/s:
the robot is simulated with position servos, task objects are kinematic (mocap) bodies driven by
the task logic (see ``env.py``, assisted grasp).
"""

from __future__ import annotations

import numpy as np

ACTION_DIM = 21
BASE = slice(0, 3)
TORSO = slice(3, 7)
LEFT_ARM = slice(7, 13)
LEFT_GRIPPER = 13
RIGHT_ARM = slice(14, 20)
RIGHT_GRIPPER = 20
SIDES = ("left", "right")
ARM_SLICE = {"left": LEFT_ARM, "right": RIGHT_ARM}
GRIPPER_INDEX = {"left": LEFT_GRIPPER, "right": RIGHT_GRIPPER}

BASE_MAX_LIN = 0.6  # m/s
BASE_MAX_ANG = 1.2  # rad/s
FINGER_OPEN = 0.04  # m, per finger

TORSO_JOINTS = ("torso_1", "torso_2", "torso_3", "torso_4")
TORSO_RANGE = np.array([[-0.3, 1.3], [-2.6, 0.3], [-0.5, 1.5], [-1.8, 1.8]])
# shoulder pitch, shoulder roll, elbow pitch, forearm roll, wrist pitch, wrist roll
# (a spherical wrist: the last three axes meet at the wrist)
ARM_RANGE = np.array(
    [[-3.1, 1.2], [-1.7, 1.7], [-2.7, -0.05], [-2.8, 2.8], [-2.2, 2.2], [-3.1, 3.1]]
)
TORSO_HOME = np.array([0.0, 0.0, 0.0, 0.0])
# Arms held in front, forearms forward, grippers pointing down and forward.
ARM_HOME = {
    "left": np.array([-0.5, 0.15, -1.4, 0.0, 0.6, 0.0]),
    "right": np.array([-0.5, -0.15, -1.4, 0.0, 0.6, 0.0]),
}

UPPER_ARM = 0.32
FOREARM = 0.30
HAND = 0.13  # wrist joint to grasp site
SHOULDER_Y = 0.24
BASE_TOP = 0.27
TORSO_LINK = 0.40
SHOULDER_Z = 0.26  # above the waist joint


def action_low_high() -> tuple[np.ndarray, np.ndarray]:
    low = np.zeros(ACTION_DIM)
    high = np.zeros(ACTION_DIM)
    low[BASE] = [-BASE_MAX_LIN, -BASE_MAX_LIN, -BASE_MAX_ANG]
    high[BASE] = [BASE_MAX_LIN, BASE_MAX_LIN, BASE_MAX_ANG]
    low[TORSO], high[TORSO] = TORSO_RANGE[:, 0], TORSO_RANGE[:, 1]
    for side in SIDES:
        low[ARM_SLICE[side]], high[ARM_SLICE[side]] = ARM_RANGE[:, 0], ARM_RANGE[:, 1]
        low[GRIPPER_INDEX[side]], high[GRIPPER_INDEX[side]] = 0.0, 1.0
    return low.astype(np.float32), high.astype(np.float32)


def _arm_xml(side: str) -> str:
    s = 1.0 if side == "left" else -1.0
    p = side[0]
    rng = ARM_RANGE
    col = "0.25 0.25 0.3 1"
    return f"""
          <body name="{p}_shoulder" pos="0 {s * SHOULDER_Y:.3f} {SHOULDER_Z}">
            <joint name="{p}_arm_1" axis="0 1 0" range="{rng[0, 0]} {rng[0, 1]}"/>
            <geom type="sphere" size="0.05" rgba="{col}"/>
            <body name="{p}_shoulder2">
              <inertial pos="0 0 0" mass="0.5" diaginertia="0.005 0.005 0.005"/>
              <joint name="{p}_arm_2" axis="1 0 0" range="{rng[1, 0]} {rng[1, 1]}"/>
              <body name="{p}_upper">
                <geom type="capsule" fromto="0 0 0 0 0 -{UPPER_ARM}" size="0.04" rgba="0.8 0.8 0.82 1"/>
                <body name="{p}_forearm" pos="0 0 -{UPPER_ARM}">
                  <joint name="{p}_arm_3" axis="0 1 0" range="{rng[2, 0]} {rng[2, 1]}"/>
                  <joint name="{p}_arm_4" axis="0 0 1" range="{rng[3, 0]} {rng[3, 1]}"/>
                  <geom type="capsule" fromto="0 0 0 0 0 -{FOREARM}" size="0.035" rgba="0.8 0.8 0.82 1"/>
                  <body name="{p}_wrist" pos="0 0 -{FOREARM}">
                    <inertial pos="0 0 0" mass="0.5" diaginertia="0.005 0.005 0.005"/>
                    <joint name="{p}_arm_5" axis="0 1 0" range="{rng[4, 0]} {rng[4, 1]}"/>
                    <body name="{p}_hand">
                      <joint name="{p}_arm_6" axis="0 0 1" range="{rng[5, 0]} {rng[5, 1]}"/>
                      <geom type="box" size="0.03 0.05 0.025" pos="0 0 -0.04" rgba="{col}"/>
                      <camera name="{side}_wrist" pos="0.05 0 -0.04" xyaxes="0 -1 0 0.98 0 -0.2" fovy="75"/>
                      <body name="{p}_finger_a" pos="0 0.005 -0.09">
                        <joint name="{p}_finger_a" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="2"/>
                        <geom type="box" size="0.01 0.005 0.03" rgba="0.1 0.1 0.1 1"/>
                      </body>
                      <body name="{p}_finger_b" pos="0 -0.005 -0.09">
                        <joint name="{p}_finger_b" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="2"/>
                        <geom type="box" size="0.01 0.005 0.03" rgba="0.1 0.1 0.1 1"/>
                      </body>
                      <site name="{side}_grasp" pos="0 0 -{HAND - 0.0}" quat="0 1 0 0" size="0.01"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>"""


def robot_xml() -> str:
    """The robot's <body> subtree (to be placed in the worldbody)."""
    tr = TORSO_RANGE
    return f"""
    <body name="base" pos="0 0 0">
      <joint name="base_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="0" armature="0"/>
      <geom name="base_body" type="cylinder" size="0.3 0.12" pos="0 0 0.14" mass="40"
            contype="1" conaffinity="0" rgba="0.2 0.2 0.22 1"/>
      <body name="torso_link1" pos="0 0 {BASE_TOP}">
        <joint name="torso_1" axis="0 1 0" range="{tr[0, 0]} {tr[0, 1]}" damping="250"/>
        <geom type="capsule" fromto="0 0 0 0 0 {TORSO_LINK}" size="0.07" rgba="0.85 0.85 0.87 1"/>
        <body name="torso_link2" pos="0 0 {TORSO_LINK}">
          <joint name="torso_2" axis="0 1 0" range="{tr[1, 0]} {tr[1, 1]}" damping="180"/>
          <geom type="capsule" fromto="0 0 0 0 0 {TORSO_LINK}" size="0.07" rgba="0.85 0.85 0.87 1"/>
          <body name="torso_link3" pos="0 0 {TORSO_LINK}">
            <inertial pos="0 0 0" mass="2.0" diaginertia="0.02 0.02 0.02"/>
            <joint name="torso_3" axis="0 1 0" range="{tr[2, 0]} {tr[2, 1]}" damping="90"/>
            <body name="chest">
              <joint name="torso_4" axis="0 0 1" range="{tr[3, 0]} {tr[3, 1]}" damping="60"/>
              <geom type="box" size="0.09 0.2 0.15" pos="0 0 0.15" rgba="0.85 0.85 0.87 1"/>
              <body name="head" pos="0 0 0.42">
                <geom type="sphere" size="0.08" rgba="0.15 0.15 0.15 1"/>
                <camera name="head" pos="0.09 0 0" xyaxes="0 -1 0 0.62 0 0.78" fovy="80"/>
              </body>
              {_arm_xml("left")}
              {_arm_xml("right")}
            </body>
          </body>
        </body>
      </body>
    </body>"""


def actuator_xml() -> str:
    lines = [
        '<velocity name="base_x" joint="base_x" kv="4000"/>',
        '<velocity name="base_y" joint="base_y" kv="4000"/>',
        '<velocity name="base_yaw" joint="base_yaw" kv="800"/>',
    ]
    for j in TORSO_JOINTS:
        lines.append(f'<position name="{j}" joint="{j}" kp="1500"/>')
    for side in SIDES:
        p = side[0]
        for k in range(1, 7):
            kp = 300 if k <= 3 else 120
            lines.append(f'<position name="{p}_arm_{k}" joint="{p}_arm_{k}" kp="{kp}"/>')
        lines.append(f'<position name="{p}_finger_a" joint="{p}_finger_a" kp="300"/>')
        lines.append(f'<position name="{p}_finger_b" joint="{p}_finger_b" kp="300"/>')
    return "\n    ".join(lines)


def scene_xml(world: str, timestep: float = 0.02) -> str:
    """Full MJCF: robot + ``world`` (task furniture and kinematic objects, worldbody XML)."""
    return f"""<mujoco model="wbsim_r1">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" gravity="0 0 0">
    <flag energy="disable" warmstart="enable"/>
  </option>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <joint damping="8" armature="0.05"/>
    <geom contype="0" conaffinity="0" density="400"/>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 4" dir="0.2 0.1 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="6 6 0.1" rgba="0.72 0.7 0.66 1"/>
    {world}
    {robot_xml()}
  </worldbody>
  <actuator>
    {actuator_xml()}
  </actuator>
</mujoco>"""
