"""MJCF generator for FetchRotTable: the Fetch robot of gymnasium-robotics next to a round table that turns.

The scene reuses gymnasium-robotics' ``shared.xml`` (assets, weld, defaults) and ``robot.xml`` (the Fetch arm)
through *absolute* include paths: MuJoCo resolves a relative include against the folder of the main file, which is
a temporary folder here, so relative paths would not be found.

Collision bits (MuJoCo collides geoms a, b when ``contype_a & conaffinity_b`` or ``contype_b & conaffinity_a``):

============  =======  ===========  ==================================================
geom          contype  conaffinity  collides with
============  =======  ===========  ==================================================
robot (stock)    1          1       itself, object, floor, stop plate
object           2          1       robot, table, floor
table            4          2       object only
stop plate       8          1       robot only (keeps the gripper above the table top)
floor (stock)    1          1       robot, object
============  =======  ===========  ==================================================

The table turns, so the robot would be swept along if it touched it; instead the robot rests on a static invisible
plate whose top is at table height and whose footprint is the table's disc. The object collides with the table
(and is carried by it) and with the robot, never with the plate.
"""

import os

import gymnasium_robotics

#: Table geometry of the spec (cai-method.md §4): a cylinder of radius 0.38 and half-height 0.2 centred here.
TABLE_CENTER = (1.37, 0.75, 0.21)
TABLE_RADIUS = 0.38
TABLE_HALF_HEIGHT = 0.2
TABLE_MASS = 1.0
#: Hinge damping and servo gain of the spec. With dt = 0.04 s, damping / dt = kp / 2, so a servo whose target
#: leads the angle by delta each step moves the table by about delta per step in steady state.
TABLE_DAMPING = 6.0
TABLE_KP = 300.0
#: z of the table top (0.41).
TABLE_TOP_Z = TABLE_CENTER[2] + TABLE_HALF_HEIGHT
#: Half-size of the cube (as in FetchPickAndPlace).
OBJECT_HALF_SIZE = 0.025
#: Thickness of the invisible stop plate below the table top: thick enough that the weld-driven gripper cannot
#: tunnel through it in one 2 ms substep.
STOP_PLATE_HALF_HEIGHT = 0.02

TABLE_JOINT = "table0:hinge"
TABLE_ACTUATOR = "table0:servo"


def fetch_assets_dir() -> str:
    """Return the absolute folder of gymnasium-robotics' Fetch assets (``shared.xml``, ``robot.xml``)."""
    return os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets", "fetch")


def _fmt(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def build_fetch_rot_table_xml() -> str:
    """Return the MJCF text of the FetchRotTable scene with absolute asset and include paths.

    Body and site order follows ``pick_and_place.xml`` where gymnasium-robotics depends on it: ``target0`` is the
    first site (``_render_callback`` uses site 0's offset), and the two finger actuators come first
    (``ctrl_set_action`` writes the gripper command into the first two actuators). The table servo is the third
    actuator and is driven by the environment itself.
    """
    fetch_dir = fetch_assets_dir()
    assets_dir = os.path.dirname(fetch_dir)
    mesh_dir = os.path.join(assets_dir, "stls", "fetch")
    texture_dir = os.path.join(assets_dir, "textures")
    shared = os.path.join(fetch_dir, "shared.xml")
    robot = os.path.join(fetch_dir, "robot.xml")
    cx, cy, _ = TABLE_CENTER
    plate_z = TABLE_TOP_Z - STOP_PLATE_HALF_HEIGHT
    table_pos = _fmt(TABLE_CENTER)
    size = _fmt((TABLE_RADIUS, TABLE_HALF_HEIGHT))
    stripe = _fmt((TABLE_RADIUS * 0.9, 0.01, 0.0005))
    stripe_pos = _fmt((TABLE_RADIUS * 0.45, 0.0, TABLE_HALF_HEIGHT))
    return f"""<?xml version="1.0" encoding="utf-8"?>
<mujoco model="fetch_rot_table">
  <compiler angle="radian" coordinate="local" meshdir="{mesh_dir}" texturedir="{texture_dir}"/>
  <option timestep="0.002">
    <flag warmstart="enable"/>
  </option>
  <include file="{shared}"/>
  <asset>
    <material name="rot_table_mat" specular="0" shininess="0.5" reflectance="0" rgba="0.93 0.93 0.93 1"/>
    <material name="rot_table_mark_mat" specular="0" shininess="0.5" reflectance="0" rgba="0.85 0.35 0.1 1"/>
  </asset>
  <worldbody>
    <geom name="floor0" pos="0.9 0.75 0" size="1.05 0.8 1" type="plane" condim="3" material="floor_mat"/>
    <body name="floor0" pos="0.8 0.75 0">
      <site name="target0" pos="0 0 0.5" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"/>
    </body>
    <include file="{robot}"/>
    <geom name="table0:stop_plate" type="cylinder" pos="{_fmt((cx, cy, plate_z))}"
          size="{_fmt((TABLE_RADIUS, STOP_PLATE_HALF_HEIGHT))}" contype="8" conaffinity="1" rgba="0 0 0 0" group="3"/>
    <body name="table0" pos="{table_pos}">
      <joint name="{TABLE_JOINT}" type="hinge" axis="0 0 1" pos="0 0 0" damping="{TABLE_DAMPING:g}" limited="false"/>
      <geom name="table0" type="cylinder" size="{size}" mass="{TABLE_MASS:g}" contype="4" conaffinity="2"
            condim="3" material="rot_table_mat"/>
      <geom name="table0:mark" type="box" pos="{stripe_pos}" size="{stripe}" mass="0" contype="0" conaffinity="0"
            material="rot_table_mark_mat"/>
    </body>
    <body name="object0" pos="0.025 0.025 0.025">
      <joint name="object0:joint" type="free" damping="0.01"/>
      <geom size="{_fmt((OBJECT_HALF_SIZE,) * 3)}" type="box" condim="3" name="object0" material="block_mat" mass="2"
            contype="2" conaffinity="1"/>
      <site name="object0" pos="0 0 0" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"/>
    </body>
    <light directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3" castshadow="false"
           pos="0 0 4" dir="0 0 -1" name="light0"/>
  </worldbody>
  <actuator>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:l_gripper_finger_joint" kp="30000"
              name="robot0:l_gripper_finger_joint"/>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:r_gripper_finger_joint" kp="30000"
              name="robot0:r_gripper_finger_joint"/>
    <position ctrllimited="false" joint="{TABLE_JOINT}" kp="{TABLE_KP:g}" name="{TABLE_ACTUATOR}"/>
  </actuator>
</mujoco>
"""
