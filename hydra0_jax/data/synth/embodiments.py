"""Procedural embodiments of the built-in MuJoCo corpus (paper §3, Table 1's embodiment mix).

Each `Embodiment` is a set of MJCF fragments (assets, defaults, worldbody, actuators, equalities) that
`generate.scene_xml` composes with a table, objects and cameras into one scene, plus what the scripted
controllers need: the end effectors (site, IK-driven actuators or a mocap body, gripper actuators) and
the body roots whose subtrees are category 1 (embodiment) in the ground-truth tracks (§2.1). The bodies
of the end effectors (`end_effector_bodies`) mark the gripper tracks of the gripper EPE (§4 "Metrics").

  - `arm7`: the flow module's 7-DoF arm with a parallel gripper (DROID-like), taken from `arm.py`.
  - `bimanual`: two smaller 5-DoF arms with parallel grippers (ABC / MolmoAct-like).
  - `handheld`: a floating parallel gripper on a mocap body (UMI / Deform360-like).
  - `hand`: a floating four-finger hand, mocap-driven wrist, 2-3 hinges per finger (EgoDex-like).
  - `scara`: a 4-DoF SCARA with a suction-like paddle, held out of training for zero-shot tests.

Real robot MJCFs read from PyPI packages (ALOHA, Panda, UMI, UR5e) and any user MJCF live in
real_robots.py / mjcf_embodiment.py: `get` builds them on request, but they are not in EMBODIMENTS (the
default mix), so a corpus without their packages installed is what it was.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from typing import Callable

import numpy as np

from hydra0_jax.data.synth import arm as arm_lib

FINGER_OPEN = 0.04  # parallel-gripper finger travel (m), as in arm.py
HAND_CURL = 1.1  # finger hinge target when the hand is closed (rad)
WRIST_CAMERA = "wrist"
# Wrist camera on a hand whose local z points along the fingers (arm.py's mounting, reused).
_WRIST_CAM_XYAXES = "0 -1 0 -0.958 0 -0.287"


@dataclasses.dataclass(frozen=True)
class Effector:
  """One end effector. IK-driven when `arm_actuators` is set, else moved by `mocap_body`.

  grip: (actuator, open target, closed target) triples; a grip command g in [0, 1] (1 open) sets each
  actuator to closed + g (open - closed).
  """

  site: str
  arm_actuators: tuple[str, ...] = ()
  mocap_body: str | None = None
  grip: tuple[tuple[str, float, float], ...] = ()
  point_down: bool = True  # IK keeps the site's z axis pointing at the table


@dataclasses.dataclass(frozen=True)
class Embodiment:
  name: str
  description: str  # Table 1's "Embodiment" column
  noun: str  # caption subject ("the robot arm")
  roots: tuple[str, ...]  # bodies whose subtrees are embodiment (category 1)
  effectors: tuple[Effector, ...]
  assets: str
  defaults: str
  body: str
  actuators: str
  equality: str = ""
  home_qpos: tuple[tuple[str, float], ...] = ()  # joint name -> home value
  # (mocap body, pos, quat (w x y z), free joint of the body welded to it): floating effectors are free
  # bodies welded to a mocap target, since a kinematically moved mocap body has no velocity and its
  # fingers' friction cannot carry an object.
  mocap_home: tuple[tuple[str, tuple[float, ...], tuple[float, ...], str], ...] = ()
  tasks: tuple[str, ...] = ("reach", "push", "pick_place")
  workspace: tuple[tuple[float, float], tuple[float, float]] = ((0.38, 0.56), (-0.18, 0.18))
  held_out: bool = False
  has_wrist_camera: bool = True
  plural: bool = False  # caption verb agreement ("the bimanual arms push")
  push_grip: float = 0.0  # grip command while pushing (0: closed fingers as a pusher)
  # MJCF robots (mjcf_embodiment.py): scene XML -> MjModel with the robot attached to the scene's MjSpec
  # (the fragments above are then empty): their meshes, classes and compiler settings survive no splicing.
  compile_scene: Callable | None = None
  # Whether rope / cloth episodes are drawn for it (deformables.supports decides if they can be): False
  # where deformable_plans.fingertip_reach, which bounds a mesh geom by its largest half-size, misjudges the hand.
  deformables: bool = True


def _attrs(element: ET.Element) -> str:
  return " ".join(f'{k}="{v}"' for k, v in element.attrib.items())


def _arm7() -> Embodiment:
  """arm.py's arm, cut out of its scene: the body tree, its materials, mesh, servos and finger coupling.

  arm.py sets joint, geom and servo defaults globally; here they become the `arm7` class so they do not
  leak onto objects and other embodiments.
  """
  root = ET.fromstring(arm_lib.arm_scene_xml(0, cameras=False))
  default = root.find("default")
  defaults = "".join(f"<{child.tag} {_attrs(child)}/>" for child in default)
  assets = "".join(ET.tostring(m, encoding="unicode") for m in root.find("asset")
                   if m.get("name") in ("arm_mat", "joint_mat", "finger_mat", "mount_mesh"))
  body = root.find("worldbody").find(f"body[@name='{arm_lib.ROBOT_ROOT}']")
  body.set("childclass", "arm7")
  actuators = root.find("actuator")
  for act in actuators:
    act.set("class", "arm7")
  return Embodiment(
      name="arm7", description="single arm (7-DoF, parallel gripper)", noun="the robot arm",
      roots=(arm_lib.ROBOT_ROOT,),
      effectors=(Effector(site=arm_lib.EE_SITE, arm_actuators=tuple(f"a{i}" for i in range(1, 8)),
                          grip=(("gripper", FINGER_OPEN, 0.0),)),),
      assets=assets, defaults=f'<default class="arm7">{defaults}</default>',
      body=ET.tostring(body, encoding="unicode"),
      actuators="".join(ET.tostring(a, encoding="unicode") for a in actuators),
      equality="".join(ET.tostring(e, encoding="unicode") for e in root.find("equality")),
      home_qpos=tuple(zip(arm_lib.ARM_JOINTS, arm_lib.HOME_ARM_QPOS.tolist()))
      + (("finger_left_joint", FINGER_OPEN), ("finger_right_joint", FINGER_OPEN)))


def _parallel_fingers(prefix: str, cls: str) -> tuple[str, str, str]:
  """Two coupled slide fingers along the hand's z: (bodies, equality, gripper actuator)."""
  fingers = "".join(f"""
      <body name="{prefix}finger_{side}" pos="0 0 0.025" gravcomp="1">
        <joint name="{prefix}finger_{side}_joint" type="slide" axis="0 {sign} 0" range="0 {FINGER_OPEN}" damping="5"/>
        <geom name="{prefix}finger_{side}_geom" type="box" size="0.009 0.007 0.04" pos="0 {0.007 * sign} 0.04"
              material="synth_finger_mat" contype="2" conaffinity="2" friction="1.5 0.01 0.001"/>
      </body>""" for side, sign in (("left", 1), ("right", -1)))
  equality = f'<joint joint1="{prefix}finger_right_joint" joint2="{prefix}finger_left_joint" polycoef="0 1 0 0 0"/>'
  actuator = (f'<position class="{cls}" name="{prefix}gripper" joint="{prefix}finger_left_joint" kp="200" kv="20" '
              f'ctrlrange="0 {FINGER_OPEN}"/>')
  return fingers, equality, actuator


_SHARED_ASSETS = """
    <material name="synth_link_mat" rgba="0.85 0.86 0.9 1"/>
    <material name="synth_joint_mat" rgba="0.3 0.3 0.35 1"/>
    <material name="synth_finger_mat" rgba="0.18 0.18 0.2 1"/>
    <material name="synth_skin_mat" rgba="0.86 0.68 0.55 1"/>"""


def _small_arm(prefix: str, base: tuple[float, float], camera: bool) -> tuple[str, str, str]:
  """A 5-DoF arm (yaw, three pitches, wrist roll): (body, equality, actuators)."""
  fingers, equality, grip = _parallel_fingers(prefix, "small")
  cam = f'<camera name="{WRIST_CAMERA}" pos="0.05 0 0.0" xyaxes="{_WRIST_CAM_XYAXES}" fovy="75"/>' if camera else ""
  body = f"""
    <body name="{prefix}base" pos="{base[0]} {base[1]} 0" childclass="small">
      <geom name="{prefix}base_geom" type="cylinder" size="0.05 0.03" pos="0 0 0.03" material="synth_joint_mat"/>
      <body name="{prefix}link1" pos="0 0 0.06" gravcomp="1">
        <joint name="{prefix}j1" axis="0 0 1" range="-2.6 2.6"/>
        <geom name="{prefix}link1_geom" type="capsule" size="0.035" fromto="0 0 0 0 0 0.14"/>
        <body name="{prefix}link2" pos="0 0 0.16" gravcomp="1">
          <joint name="{prefix}j2" axis="0 1 0" range="-1.8 1.8"/>
          <geom name="{prefix}link2_geom" type="capsule" size="0.03" fromto="0 0 0 0.25 0 0"/>
          <body name="{prefix}link3" pos="0.25 0 0" gravcomp="1">
            <joint name="{prefix}j3" axis="0 1 0" range="-2.6 2.6"/>
            <geom name="{prefix}link3_geom" type="capsule" size="0.026" fromto="0 0 0 0.22 0 0"/>
            <body name="{prefix}link4" pos="0.22 0 0" gravcomp="1">
              <joint name="{prefix}j4" axis="0 1 0" range="-2.6 2.6"/>
              <geom name="{prefix}link4_geom" type="sphere" size="0.03" material="synth_joint_mat"/>
              <body name="{prefix}hand" pos="0.03 0 0" euler="0 1.5708 0" gravcomp="1">
                <joint name="{prefix}j5" axis="0 0 1" range="-2.9 2.9"/>
                <geom name="{prefix}hand_geom" type="box" size="0.02 0.07 0.02" contype="2" conaffinity="2"/>
                {cam}
                <site name="{prefix}ee" pos="0 0 0.095" size="0.005" rgba="0 0 0 0"/>{fingers}
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""
  actuators = "".join(f'<position class="small" name="{prefix}a{i}" joint="{prefix}j{i}"/>' for i in range(1, 6)) + grip
  return body, equality, actuators


def _bimanual() -> Embodiment:
  parts = [_small_arm("left_", (0.08, 0.24), camera=True), _small_arm("right_", (0.08, -0.24), camera=False)]
  effectors = tuple(Effector(site=f"{p}ee", arm_actuators=tuple(f"{p}a{i}" for i in range(1, 6)),
                             grip=((f"{p}gripper", FINGER_OPEN, 0.0),)) for p in ("left_", "right_"))
  # A home with the hands pointing down in front of each base (three pitches summing to pi/2).
  home = []
  for p in ("left_", "right_"):
    home += [(f"{p}j1", 0.0), (f"{p}j2", -0.35), (f"{p}j3", 1.1), (f"{p}j4", 0.8222), (f"{p}j5", 0.0),
             (f"{p}finger_left_joint", FINGER_OPEN), (f"{p}finger_right_joint", FINGER_OPEN)]
  return Embodiment(
      name="bimanual", description="bimanual arms (two 5-DoF arms, parallel grippers)", noun="the bimanual arms", plural=True,
      roots=("left_base", "right_base"), effectors=effectors, assets=_SHARED_ASSETS,
      defaults=('<default class="small"><joint damping="1.5" armature="0.02"/>'
                '<geom contype="0" conaffinity="0" material="synth_link_mat"/>'
                '<position kp="250" kv="25" forcerange="-40 40"/></default>'),
      body="".join(p[0] for p in parts), equality="".join(p[1] for p in parts),
      actuators="".join(p[2] for p in parts), home_qpos=tuple(home),
      workspace=((0.3, 0.46), (-0.18, 0.18)))


_DOWN = (0.0, 1.0, 0.0, 0.0)  # mocap quaternion turning the body's z axis to point down (-world z)


def _handheld() -> Embodiment:
  fingers, equality, grip = _parallel_fingers("umi_", "mocap")
  body = f"""
    <body name="umi_target" mocap="true" pos="0.45 0 0.25" quat="{' '.join(map(str, _DOWN))}"/>
    <body name="umi_hand" pos="0.45 0 0.25" quat="{' '.join(map(str, _DOWN))}" childclass="mocap" gravcomp="1">
      <freejoint name="umi_free"/>
      <geom name="umi_body_geom" type="box" size="0.022 0.06 0.022" material="synth_joint_mat" contype="2" conaffinity="2"/>
      <geom name="umi_handle_geom" type="capsule" size="0.018" fromto="0 0 -0.02 0 0 -0.13" material="synth_link_mat"/>
      <camera name="{WRIST_CAMERA}" pos="0.05 0 0.0" xyaxes="{_WRIST_CAM_XYAXES}" fovy="80"/>
      <site name="umi_ee" pos="0 0 0.09" size="0.005" rgba="0 0 0 0"/>{fingers}
    </body>"""
  return Embodiment(
      name="handheld", description="handheld parallel gripper (floating, UMI-like)", noun="the handheld gripper",
      roots=("umi_hand",), effectors=(Effector(site="umi_ee", mocap_body="umi_target",
                                               grip=(("umi_gripper", FINGER_OPEN, 0.0),)),),
      assets=_SHARED_ASSETS, defaults='<default class="mocap"><joint damping="1.0"/><geom contype="0" conaffinity="0"/></default>',
      body=body, equality=equality + '<weld body1="umi_target" body2="umi_hand" solref="0.01 1"/>', actuators=grip,
      home_qpos=(("umi_finger_left_joint", FINGER_OPEN), ("umi_finger_right_joint", FINGER_OPEN)),
      mocap_home=(("umi_target", (0.45, 0.0, 0.25), _DOWN, "umi_free"),), workspace=((0.36, 0.58), (-0.2, 0.2)))


# Finger name, base position on the palm (palm frame, z along the fingers), hinge axis, phalanx lengths.
# A positive hinge angle curls each finger toward the opposing thumb (rotation about -y moves +z to -x).
_FINGERS = (("index", (0.035, 0.03), (0, -1, 0), (0.04, 0.03, 0.025)),
            ("middle", (0.035, 0.0), (0, -1, 0), (0.045, 0.032, 0.025)),
            ("ring", (0.035, -0.03), (0, -1, 0), (0.04, 0.03, 0.022)),
            ("thumb", (-0.035, 0.01), (0, 1, 0), (0.035, 0.03)))


def _finger(name: str, base, axis, lengths) -> tuple[str, list[str]]:
  xml, joints, close = "", [], ""
  for k, length in enumerate(lengths):
    joint = f"hand_{name}_j{k}"
    joints.append(joint)
    pos = f"{base[0]} {base[1]} 0.045" if k == 0 else f"0 0 {lengths[k - 1]}"
    xml += f"""<body name="hand_{name}{k}" pos="{pos}" gravcomp="1">
        <joint name="{joint}" axis="{axis[0]} {axis[1]} {axis[2]}" range="-0.2 1.6"/>
        <geom name="hand_{name}{k}_geom" type="capsule" size="0.009" fromto="0 0 0 0 0 {length}" material="synth_skin_mat"
              contype="2" conaffinity="2" friction="1.5 0.01 0.001"/>"""
    close += "</body>"
  return xml + close, joints


def _hand() -> Embodiment:
  fingers, joints = zip(*(_finger(*f) for f in _FINGERS))
  joints = [j for js in joints for j in js]
  body = f"""
    <body name="hand_target" mocap="true" pos="0.45 0 0.25" quat="{' '.join(map(str, _DOWN))}"/>
    <body name="hand_palm" pos="0.45 0 0.25" quat="{' '.join(map(str, _DOWN))}" childclass="mocap" gravcomp="1">
      <freejoint name="hand_free"/>
      <geom name="hand_palm_geom" type="box" size="0.05 0.045 0.018" pos="0 0 0.022" material="synth_skin_mat"
            contype="2" conaffinity="2"/>
      <geom name="hand_forearm_geom" type="capsule" size="0.03" fromto="0 0 0 0 0 -0.12" material="synth_skin_mat"/>
      <camera name="{WRIST_CAMERA}" pos="0.06 0 0.0" xyaxes="{_WRIST_CAM_XYAXES}" fovy="85"/>
      <site name="hand_ee" pos="0 0 0.13" size="0.005" rgba="0 0 0 0"/>
      {''.join(fingers)}
    </body>"""
  actuators = "".join(f'<position class="mocap" name="{j}_act" joint="{j}" kp="5" kv="0.3"/>' for j in joints)
  return Embodiment(
      name="hand", description="human-like hand (floating, four fingers)", noun="the hand",
      roots=("hand_palm",), effectors=(Effector(site="hand_ee", mocap_body="hand_target",
                                                grip=tuple((f"{j}_act", 0.0, HAND_CURL) for j in joints)),),
      assets=_SHARED_ASSETS, defaults='<default class="mocap"><joint damping="0.2" armature="0.002"/><geom contype="0" conaffinity="0"/></default>',
      body=body, actuators=actuators, mocap_home=(("hand_target", (0.45, 0.0, 0.25), _DOWN, "hand_free"),),
      equality='<weld body1="hand_target" body2="hand_palm" solref="0.01 1"/>',
      workspace=((0.36, 0.58), (-0.2, 0.2)), push_grip=1.0,
      # Scripted curling flicks small objects away instead of enclosing them: no pick and place yet.
      tasks=("reach", "push"))


def _scara() -> Embodiment:
  body = """
    <body name="scara_base" pos="0 0 0" childclass="scara">
      <geom name="scara_column_geom" type="cylinder" size="0.06 0.22" pos="0 0 0.22" material="synth_joint_mat"/>
      <body name="scara_link1" pos="0 0 0.46">
        <joint name="scara_j1" axis="0 0 1" range="-2.5 2.5"/>
        <geom name="scara_link1_geom" type="box" size="0.15 0.04 0.025" pos="0.15 0 0"/>
        <body name="scara_link2" pos="0.3 0 0">
          <joint name="scara_j2" axis="0 0 1" range="-2.6 2.6"/>
          <geom name="scara_link2_geom" type="box" size="0.13 0.035 0.02" pos="0.13 0 -0.045"/>
          <body name="scara_quill" pos="0.26 0 -0.07">
            <joint name="scara_j3" type="slide" axis="0 0 1" range="-0.44 0.0" damping="20"/>
            <geom name="scara_quill_geom" type="cylinder" size="0.014 0.1" pos="0 0 -0.1" material="synth_joint_mat"/>
            <body name="scara_tool" pos="0 0 -0.2">
              <joint name="scara_j4" axis="0 0 1" range="-3 3"/>
              <geom name="scara_paddle_geom" type="box" size="0.04 0.03 0.006" pos="0 0 -0.006"
                    contype="2" conaffinity="2" friction="1.2 0.01 0.001"/>
              <site name="scara_ee" pos="0 0 -0.012" size="0.005" rgba="0 0 0 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>"""
  actuators = "".join(f'<position class="scara" name="scara_a{i}" joint="scara_j{i}"/>' for i in (1, 2, 4))
  actuators += '<position class="scara" name="scara_a3" joint="scara_j3" kp="3000" kv="200" forcerange="-200 200"/>'
  return Embodiment(
      name="scara", description="SCARA arm with a suction paddle (4-DoF, held out)", noun="the SCARA arm",
      roots=("scara_base",), effectors=(Effector(site="scara_ee", arm_actuators=("scara_a1", "scara_a2", "scara_a3"),
                                                 point_down=False),),
      assets=_SHARED_ASSETS, defaults=('<default class="scara"><joint damping="3" armature="0.05"/>'
                                       '<geom contype="0" conaffinity="0" material="synth_link_mat"/>'
                                       '<position kp="300" kv="30" forcerange="-60 60"/></default>'),
      body=body, actuators=actuators, home_qpos=(("scara_j1", 0.4), ("scara_j2", -1.2), ("scara_j3", -0.1)),
      tasks=("reach", "push"), workspace=((0.34, 0.5), (-0.16, 0.16)), held_out=True, has_wrist_camera=False)


_BUILDERS = {"arm7": _arm7, "bimanual": _bimanual, "handheld": _handheld, "hand": _hand, "scara": _scara}
EMBODIMENTS = tuple(_BUILDERS)


def get(name: str) -> Embodiment:
  """A procedural embodiment, a real robot or a registered user MJCF (real_robots.get)."""
  if name in _BUILDERS:
    return _BUILDERS[name]()
  from hydra0_jax.data.synth import real_robots

  return real_robots.get(name, procedural=list(_BUILDERS))


def end_effector_bodies(model, emb: Embodiment) -> np.ndarray:
  """Sorted ids of the bodies of `emb`'s end effectors in a compiled scene: per effector the subtree of the
  lowest common ancestor of its site's body and the bodies its grip actuators move (the gripper: hand and
  fingers; the whole floating gripper or hand; the SCARA's tool, which has no grip). The rule
  mjcf_embodiment.prepare uses for the gripper of a robot MJCF. Tracks on these bodies are the paper's
  gripper tracks (§4 "Metrics", gripper EPE), written as tracks.npz `end_effector`."""
  import mujoco

  parent = np.asarray(model.body_parentid)

  def chain(body: int) -> list[int]:  # the body and its ancestors, up to the world
    out = [int(body)]
    while out[-1] != 0:
      out.append(int(parent[out[-1]]))
    return out

  roots = []
  for effector in emb.effectors:
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, effector.site)
    if site < 0:
      raise ValueError(f"{emb.name}: effector site: expected a site of the scene, got {effector.site!r}")
    bodies = [int(model.site_bodyid[site])]
    for actuator, _, _ in effector.grip:
      a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, actuator)
      if a >= 0 and model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
        bodies.append(int(model.jnt_bodyid[model.actuator_trnid[a, 0]]))
    common = chain(bodies[0])
    for body in bodies[1:]:
      common = [b for b in common if b in chain(body)]
    if common[0] == 0:
      raise ValueError(f"{emb.name}: effector {effector.site!r}: expected its site and grip joints in one body "
                       f"tree, got no common body below the world")
    roots.append(common[0])
  in_tree = np.zeros(model.nbody, bool)
  in_tree[roots] = True
  for body in range(1, model.nbody):  # MuJoCo orders every parent before its children
    in_tree[body] |= in_tree[parent[body]]
  in_tree[0] = False
  return np.flatnonzero(in_tree)


def training_embodiments() -> tuple[str, ...]:
  return tuple(n for n in EMBODIMENTS if not get(n).held_out)
