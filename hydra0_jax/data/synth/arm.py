"""A procedural 7-DoF arm with a parallel gripper on a table: the flow module's test, demo and bench scene.

Franka-like kinematics (z, y, z, y, z, y, z joint axes, about 0.85 m reach) built from primitives plus
one small mesh (the wrist camera mount), so surface sampling sees both kinds of geom. The scene has a
table, coloured blocks, two external cameras (`front`, `side`) and a `wrist` camera on the hand, and
a material on every geom (MJX's ray cast needs one). The data generator of the corpus issue grows this
into the multi-embodiment library; the names below are its stable interface.

Actuators: 7 joint position servos (`a1`..`a7`) and one gripper servo (`gripper`, finger opening in
metres, the second finger coupled by an equality), so a joint-target command has width 8.
"""

from __future__ import annotations

import numpy as np

ROBOT_ROOT = "arm_base"
EE_SITE = "ee"
ARM_JOINTS = tuple(f"j{i}" for i in range(1, 8))
GRIPPER_OPEN = 0.04
# Home pose: elbow bent, gripper pointing down in front of the base.
HOME_ARM_QPOS = np.array([0.0, 0.2731, 0.0, 2.0062, 0.0, -0.7056, 0.0])


def look_at_xyaxes(eye, target, up=(0.0, 0.0, 1.0)) -> str:
  """MuJoCo `xyaxes` for a camera at `eye` looking at `target` (camera looks along its -z)."""
  eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
  back = eye - target
  back /= np.linalg.norm(back)
  x = np.cross(up, back)
  x /= np.linalg.norm(x)
  y = np.cross(back, x)
  return " ".join(f"{v:.6f}" for v in (*x, *y))


def _mount_mesh() -> tuple[str, str]:
  """A small wedge mesh (6 vertices, 8 faces) for the wrist camera mount."""
  verts = [(-0.02, -0.015, 0.0), (0.02, -0.015, 0.0), (0.02, 0.015, 0.0), (-0.02, 0.015, 0.0),
           (-0.02, -0.015, 0.03), (0.02, -0.015, 0.03)]
  faces = [(0, 2, 1), (0, 3, 2), (0, 1, 5), (0, 5, 4), (3, 4, 5), (3, 5, 2), (0, 4, 3), (1, 2, 5)]
  return " ".join(f"{c}" for v in verts for c in v), " ".join(f"{i}" for f in faces for i in f)


def arm_scene_xml(num_blocks: int = 2, *, timestep: float = 0.0025, cameras: bool = True,
                  block_colors=((0.85, 0.15, 0.1), (0.1, 0.3, 0.85), (0.1, 0.7, 0.2))) -> str:
  """MJCF text of the arm scene. Blocks are free bodies named `block0`, `block1`, ..."""
  if not 0 <= num_blocks <= len(block_colors):
    raise ValueError(f"num_blocks: expected 0..{len(block_colors)}, got {num_blocks}")
  mesh_verts, mesh_faces = _mount_mesh()
  blocks = []
  for i in range(num_blocks):
    x, y = 0.45 + 0.05 * i, -0.12 + 0.24 * i
    r, g, b = block_colors[i]
    blocks.append(f"""
    <body name="block{i}" pos="{x} {y} 0.025">
      <freejoint name="block{i}_free"/>
      <geom name="block{i}_geom" type="box" size="0.025 0.025 0.025" mass="0.05" material="block{i}_mat"
            contype="2" conaffinity="3" friction="1.0 0.01 0.001"/>
    </body>""")
    blocks.append("")
  materials = "\n".join(
      f'    <material name="block{i}_mat" rgba="{c[0]} {c[1]} {c[2]} 1"/>' for i, c in enumerate(block_colors[:num_blocks]))
  cams = ""
  if cameras:
    cams = f"""
    <camera name="front" pos="1.45 -0.65 0.9" xyaxes="{look_at_xyaxes((1.45, -0.65, 0.9), (0.3, 0.0, 0.25))}" fovy="50"/>
    <camera name="side" pos="0.35 -1.2 0.55" xyaxes="{look_at_xyaxes((0.35, -1.2, 0.55), (0.35, 0.0, 0.25))}" fovy="55"/>"""
  # Link lengths follow the Franka Panda's DH offsets, shortened slightly.
  return f"""<mujoco model="arm_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast"/>
  <visual><global offwidth="1280" offheight="1280"/><quality shadowsize="1024"/></visual>
  <default>
    <joint damping="2.0" armature="0.05"/>
    <geom contype="0" conaffinity="0" material="arm_mat"/>
    <position kp="400" kv="40" forcerange="-80 80"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="256" height="256"/>
    <material name="table_mat" texture="grid" texrepeat="6 6"/>
    <material name="arm_mat" rgba="0.92 0.92 0.95 1"/>
    <material name="joint_mat" rgba="0.25 0.25 0.3 1"/>
    <material name="finger_mat" rgba="0.2 0.2 0.22 1"/>
    <material name="floor_mat" rgba="0.35 0.38 0.42 1"/>
{materials}
    <mesh name="mount_mesh" vertex="{mesh_verts}" face="{mesh_faces}"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.5 -0.5 2.0" dir="0 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <light name="fill" pos="-0.5 0.8 1.5" dir="0.3 -0.5 -1" diffuse="0.35 0.35 0.35"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor_mat"/>
    <geom name="table" type="box" size="0.8 0.7 0.02" pos="0.35 0 -0.02" material="table_mat" contype="1" conaffinity="3"/>{cams}
    <body name="{ROBOT_ROOT}" pos="0 0 0">
      <geom name="base_geom" type="cylinder" size="0.07 0.04" pos="0 0 0.04"/>
      <body name="link1" gravcomp="1" pos="0 0 0.08">
        <joint name="j1" axis="0 0 1" range="-2.8 2.8"/>
        <geom name="link1_geom" type="capsule" size="0.055" fromto="0 0 0 0 0 0.22"/>
        <body name="link2" gravcomp="1" pos="0 0 0.25">
          <joint name="j2" axis="0 1 0" range="-1.7 1.7"/>
          <geom name="link2_geom" type="sphere" size="0.06" material="joint_mat"/>
          <body name="link3" gravcomp="1" pos="0 0 0">
            <joint name="j3" axis="0 0 1" range="-2.8 2.8"/>
            <geom name="link3_geom" type="capsule" size="0.05" fromto="0 0 0.02 0 0 0.28"/>
            <body name="link4" gravcomp="1" pos="0.06 0 0.3">
              <joint name="j4" axis="0 1 0" range="0.07 3.0"/>
              <geom name="link4_geom" type="cylinder" size="0.055 0.05" euler="1.5708 0 0" material="joint_mat"/>
              <body name="link5" gravcomp="1" pos="-0.06 0 0">
                <joint name="j5" axis="0 0 1" range="-2.8 2.8"/>
                <geom name="link5_geom" type="capsule" size="0.045" fromto="0 0 0.02 0 0 0.3"/>
                <body name="link6" gravcomp="1" pos="0 0 0.32">
                  <joint name="j6" axis="0 1 0" range="-3.0 3.0"/>
                  <geom name="link6_geom" type="ellipsoid" size="0.05 0.06 0.05" material="joint_mat"/>
                  <body name="link7" gravcomp="1" pos="0.08 0 0" euler="0 1.5708 0">
                    <joint name="j7" axis="0 0 1" range="-2.9 2.9"/>
                    <geom name="link7_geom" type="cylinder" size="0.04 0.03" pos="0 0 0.0"/>
                    <body name="hand" gravcomp="1" pos="0 0 0.05">
                      <geom name="hand_geom" type="box" size="0.025 0.09 0.025" contype="2" conaffinity="2"/>
                      <geom name="mount_geom" type="mesh" mesh="mount_mesh" pos="0.025 0 0.0" euler="0 1.5708 0" material="joint_mat"/>
                      <camera name="wrist" pos="0.06 0 0.0" xyaxes="0 -1 0 -0.958 0 -0.287" fovy="75"/>
                      <site name="{EE_SITE}" pos="0 0 0.11" size="0.005" rgba="0 0 0 0"/>
                      <body name="finger_left" gravcomp="1" pos="0 0 0.025">
                        <joint name="finger_left_joint" type="slide" axis="0 1 0" range="0 {GRIPPER_OPEN}" damping="5"/>
                        <geom name="finger_left_geom" type="box" size="0.01 0.008 0.045" pos="0 0.008 0.045"
                              material="finger_mat" contype="2" conaffinity="2" friction="1.5 0.01 0.001"/>
                      </body>
                      <body name="finger_right" gravcomp="1" pos="0 0 0.025">
                        <joint name="finger_right_joint" type="slide" axis="0 -1 0" range="0 {GRIPPER_OPEN}" damping="5"/>
                        <geom name="finger_right_geom" type="box" size="0.01 0.008 0.045" pos="0 -0.008 0.045"
                              material="finger_mat" contype="2" conaffinity="2" friction="1.5 0.01 0.001"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>{"".join(blocks)}
  </worldbody>
  <equality>
    <joint joint1="finger_right_joint" joint2="finger_left_joint" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    {"".join(f'<position name="a{i}" joint="j{i}"/>' for i in range(1, 8))}
    <position name="gripper" joint="finger_left_joint" kp="200" kv="20" ctrlrange="0 {GRIPPER_OPEN}"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="{_home_qpos_text(num_blocks)}" ctrl="{" ".join(map(str, HOME_ARM_QPOS))} {GRIPPER_OPEN}"/>
  </keyframe>
</mujoco>
"""


def _home_qpos_text(num_blocks: int) -> str:
  q = list(HOME_ARM_QPOS) + [GRIPPER_OPEN, GRIPPER_OPEN]
  for i in range(num_blocks):
    q += [0.45 + 0.05 * i, -0.12 + 0.24 * i, 0.025, 1.0, 0.0, 0.0, 0.0]
  return " ".join(f"{v:.6g}" for v in q)


def arm_scene(num_blocks: int = 2, **kwargs):
  """(MjModel, MjData at the `home` keyframe, forward-evaluated)."""
  import mujoco

  model = mujoco.MjModel.from_xml_string(arm_scene_xml(num_blocks, **kwargs))
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, 0)
  mujoco.mj_forward(model, data)
  return model, data
