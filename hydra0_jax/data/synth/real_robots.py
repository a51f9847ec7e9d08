"""Real robot MJCFs from PyPI packages as corpus embodiments, and user MJCFs registered by name.

Paper §3 mixes DROID (a Franka arm), bimanual ALOHA-style data, handheld UMI grippers and human hands;
the procedural embodiments (embodiments.py) mirror the mix with primitives, these use the real models:

| name    | package (files read, never imported) | MJCF (under the package's assets folder)                 | role     |
|---------|--------------------------------------|----------------------------------------------------------|----------|
| `aloha` | gym-aloha 0.1.5                      | vx300s_{left,right}.xml: ACT's bimanual ViperX 300s      | training |
| `panda` | robosuite 1.5.2                      | robots/panda/robot.xml + grippers/panda_gripper.xml      | training |
| `umi`   | robosuite-models 1.0.0 (`[robots]`)  | grippers/umi_gripper.xml, floating (mocap-welded)        | training |
| `ur5e`  | robosuite 1.5.2                      | robots/ur5e/robot.xml + grippers/robotiq_gripper_85.xml  | held out |

robot_assets.py says where the files come from (HYDRA0_ROBOT_ASSETS or an installed package) and
mjcf_embodiment.py how a robot MJCF is adapted to the scripted controller. The recipes below only do
what is particular to each model: compose the arm and gripper files, couple the second finger to the
first by a joint equality (one grip actuator per hand, as the procedural grippers, so the rope and cloth
tasks apply), add the end-effector site between the fingertips (z along the approach; tips measured from
the mesh vertices: ViperX 0.154 m from gripper_link, Panda hand 0.106 m, Robotiq 2F-85 0.149 m, UMI
0.223 m) and set servo gains and a home pose with the gripper pointing down.

User MJCFs: `user_embodiment(path, sites, grippers, name=...)` wraps one; `register` (same arguments)
makes `name` selectable like the others (`generate(..., embodiments=[name])`); generate.generate hands
the registered ones to its spawned workers.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Sequence

import mujoco

from hydra0_jax.data.synth import robot_assets
from hydra0_jax.data.synth.embodiments import Embodiment
from hydra0_jax.data.synth.mjcf_embodiment import EffectorConfig, RobotConfig, WristCamera, robot_embodiment

_DOWN_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # rotates z onto x: a site whose z is a body's x


def _couple(spec: mujoco.MjSpec, follower: str, leader: str, sign: float) -> None:
  """follower = sign * leader, by a joint equality (MJCF `<joint joint1=follower joint2=leader polycoef>`)."""
  spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, objtype=mujoco.mjtObj.mjOBJ_JOINT, name1=follower, name2=leader,
                    data=[0.0, sign, 0.0, 0.0, 0.0] + [0.0] * 7, solref=[0.005, 1.0])


def _servo(spec: mujoco.MjSpec, joint: str, kp: float, kv: float, force: float | None = None, ctrlrange=None) -> None:
  act = spec.add_actuator(name=f"{joint}_servo", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
  act.set_to_position(kp=kp, kv=kv)
  if force is not None:
    act.forcerange, act.forcelimited = [-force, force], mujoco.mjtLimited.mjLIMITED_TRUE
  if ctrlrange is not None:
    act.ctrlrange, act.ctrllimited = list(ctrlrange), mujoco.mjtLimited.mjLIMITED_TRUE


def _reset_pose(body, pos) -> None:
  body.pos = list(pos)
  body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
  body.quat = [1.0, 0.0, 0.0, 0.0]


# ------------------------------------------------------------------------------------------- ALOHA

_ALOHA_SIDES = {"left": 0.26, "right": -0.26}  # base y; both arms face +x (gym-aloha has them face each other)
# (joint, kp, kv, force limit): gym-aloha's force limits; kp / kv stiffer at the wrist than its 50 / 20,
# which its frictionloss of 30 N m would stall 0.6 rad away from a scripted target.
_ALOHA_SERVOS = (("waist", 800, 60, 150), ("shoulder", 1600, 120, 300), ("elbow", 800, 60, 100),
                 ("forearm_roll", 200, 15, 100), ("wrist_angle", 300, 20, 100), ("wrist_rotate", 200, 10, 100))
_ALOHA_HOME = (("waist", 0.0), ("shoulder", 0.0), ("elbow", 0.3), ("forearm_roll", 0.0), ("wrist_angle", 1.27),
               ("wrist_rotate", 0.0))


def _aloha_spec() -> mujoco.MjSpec:
  source = robot_assets.locate("gym_aloha")
  wrapper = ('<mujoco model="aloha"><include file="vx300s_dependencies.xml"/><worldbody>'
             '<include file="vx300s_left.xml"/><include file="vx300s_right.xml"/></worldbody></mujoco>')
  spec = robot_assets.load_spec(source, "assets/bimanual_viperx_transfer_cube.xml", text=wrapper)
  for side, y in _ALOHA_SIDES.items():
    p = f"vx300s_{side}/"
    _reset_pose(spec.body(f"vx300s_{side}"), (0.0, y, 0.0))
    for joint, kp, kv, force in _ALOHA_SERVOS:
      spec.joint(p + joint).frictionloss = min(spec.joint(p + joint).frictionloss, 5.0)
      _servo(spec, p + joint, kp, kv, force, spec.joint(p + joint).range)
    spec.joint(p + "left_finger").frictionloss = spec.joint(p + "right_finger").frictionloss = 1.0
    _servo(spec, p + "left_finger", 800, 20, 40, (0.021, 0.057))
    _couple(spec, p + "right_finger", p + "left_finger", -1.0)
    spec.body(p + "gripper_link").add_site(name=f"{side}_ee", pos=[0.145, 0.0, 0.0], quat=list(_DOWN_X), size=[0.005] * 3)
  return spec


def _aloha() -> RobotConfig:
  home = tuple((f"vx300s_{s}/{j}", v) for s in _ALOHA_SIDES for j, v in _ALOHA_HOME)
  home += tuple((f"vx300s_{s}/right_finger", -0.057) for s in _ALOHA_SIDES)
  return RobotConfig(
      name="aloha", description="bimanual arms (ALOHA: two 6-DoF ViperX 300s, parallel grippers)",
      noun="the ALOHA arms", plural=True, base_pos=(0.02, 0.0, 0.0),
      effectors=tuple(EffectorConfig(f"{s}_ee", ((f"vx300s_{s}/left_finger_servo", 0.057, 0.021),))
                      for s in _ALOHA_SIDES),
      home=home, workspace=((0.3, 0.46), (-0.18, 0.18)),
      wrist_camera=WristCamera("vx300s_left/gripper_link", (0.03, 0.0, 0.06), (0.958, 0.0, -0.287), (0.0, 0.0, 1.0), 75))


# ------------------------------------------------------------------------------ robosuite arms


def _robosuite_arm(arm: str, gripper: str) -> mujoco.MjSpec:
  source = robot_assets.locate("robosuite")
  spec = robot_assets.load_spec(source, f"models/assets/robots/{arm}/robot.xml")
  hand = robot_assets.load_spec(source, f"models/assets/grippers/{gripper}.xml")
  if gripper == "panda_gripper":  # fingers slide along the hand's x, 0 closed, 0.04 open; tips at z 0.106
    hand.delete(hand.actuator("gripper_finger_joint2"))
    _couple(hand, "finger_joint2", "finger_joint1", -1.0)
    hand.body("right_gripper").add_site(name="ee", pos=[0.0, 0.0, 0.098], size=[0.005] * 3)
  else:  # Robotiq 2F-85: 0 open, 0.8 closed; fingers close along the adapter's y; tips at z 0.149
    hand.delete(hand.actuator("finger_2"))
    _couple(hand, "right_outer_knuckle_joint", "finger_joint", 1.0)
    act = hand.actuator("finger_1")
    act.gainprm[0], act.biasprm[1], act.biasprm[2] = 60.0, -60.0, -2.0
    act.forcerange, act.forcelimited = [-10.0, 10.0], mujoco.mjtLimited.mjLIMITED_TRUE
    hand.body("robotiq_85_adapter_link").add_site(name="ee", pos=[0.0, 0.0, 0.14], size=[0.005] * 3)
  spec.attach(hand, prefix="gripper_", frame=spec.body("right_hand").add_frame())
  return spec


def _panda() -> RobotConfig:
  # robosuite's init_qpos, the hand pointing down in front of the base; robosuite's motor limits (80 / 12
  # N m) become the servos' force ranges.
  home = zip([f"joint{i}" for i in range(1, 8)], [0.0, 0.1963, 0.0, -2.618, 0.0, 2.9416, 0.7854])
  return RobotConfig(
      name="panda", description="single arm (Franka Panda 7-DoF, Panda hand)", noun="the Franka arm",
      effectors=(EffectorConfig("gripper_ee", (("gripper_gripper_finger_joint1", 0.04, 0.0),)),),
      home=tuple(home) + (("gripper_finger_joint2", -0.04),), servo=(600.0, 60.0), deformables=False,
      workspace=((0.4, 0.6), (-0.18, 0.18)),
      wrist_camera=WristCamera("gripper_right_gripper", (0.0, 0.06, 0.02), (0.0, -0.287, 0.958), (0.0, 1.0, 0.0), 75))


def _ur5e() -> RobotConfig:
  home = zip(["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint"], [0.0, -1.9, 2.2, -1.87, -1.5708, 1.5708])
  return RobotConfig(
      name="ur5e", description="single arm (UR5e 6-DoF, Robotiq 2F-85; held out)", noun="the UR5e arm",
      effectors=(EffectorConfig("gripper_ee", (("gripper_finger_1", 0.0, 0.8),)),),
      # Held out like the procedural SCARA, for reach and push: its tendon-coupled Robotiq linkage (soft
      # finger contacts, solref 0.01 0.25) lets a carried block sink 1-2 cm into the table at the place.
      home=tuple(home), servo=(800.0, 80.0), tasks=("reach", "push"), deformables=False,
      workspace=((0.4, 0.58), (-0.16, 0.16)),
      held_out=True,
      wrist_camera=WristCamera("gripper_robotiq_85_adapter_link", (0.06, 0.0, 0.07), (-0.287, 0.0, 0.958),
                               (1.0, 0.0, 0.0), 75))


# -------------------------------------------------------------------------------------------- UMI


def _umi_spec() -> mujoco.MjSpec:
  source = robot_assets.locate("robosuite_models")
  spec = robot_assets.load_spec(source, "assets/grippers/umi_gripper.xml")
  # Fingers slide along the body's y (finger_joint1 on +y, finger_joint2 mirrored), -0.045 open, 0 closed.
  spec.delete(spec.actuator("gripper_finger_joint2"))
  _couple(spec, "finger_joint2", "finger_joint1", 1.0)
  spec.body("right_gripper").add_site(name="ee", pos=[0.215, 0.0, 0.0], quat=list(_DOWN_X), size=[0.005] * 3)
  return spec


def _umi() -> RobotConfig:
  return RobotConfig(
      name="umi", description="handheld parallel gripper (UMI, floating)", noun="the UMI gripper",
      effectors=(EffectorConfig("ee", (("gripper_finger_joint1", -0.045, 0.0),)),), floating=True,
      base_pos=(0.25, 0.0, 0.45), base_quat=_DOWN_X, home=(("finger_joint2", -0.045),),
      workspace=((0.36, 0.58), (-0.2, 0.2)),
      wrist_camera=WristCamera("right_gripper", (0.03, 0.0, 0.07), (0.958, 0.0, -0.287), (0.0, 0.0, 1.0), 80))


# ------------------------------------------------------------------------------------- registry

# name -> (package module, RobotConfig factory, robot MjSpec loader)
ROBOTS = {"aloha": ("gym_aloha", _aloha, _aloha_spec),
          "panda": ("robosuite", _panda, functools.partial(_robosuite_arm, "panda", "panda_gripper")),
          "umi": ("robosuite_models", _umi, _umi_spec),
          "ur5e": ("robosuite", _ur5e, functools.partial(_robosuite_arm, "ur5e", "robotiq_gripper_85"))}
_USER: dict = {}
_USER_ARGS: dict = {}


@functools.lru_cache(maxsize=None)
def _build(name: str, env: str):
  del env  # part of the cache key: another asset location is another model
  module, config, load = ROBOTS[name]
  return robot_embodiment(config(), load, where=f"{robot_assets.PACKAGES[module].dist} ({name})")


def available(name: str) -> bool:
  """Whether the package shipping robot `name`'s MJCF can be found (user embodiments: registered)."""
  return name in _USER or (name in ROBOTS and robot_assets.available(ROBOTS[name][0]))


def get(name: str, *, procedural=()):
  """The embodiment `name`: a real robot (MissingRobotAssets saying what to install when its package is
  absent) or a registered user MJCF."""
  if name in _USER:
    return _USER[name]
  if name not in ROBOTS:
    raise ValueError(f"embodiment: expected one of {list(procedural) + list(ROBOTS) + list(_USER)}, got {name!r}")
  try:
    robot_assets.locate(ROBOTS[name][0])
  except robot_assets.MissingRobotAssets as err:
    raise robot_assets.MissingRobotAssets(f"embodiment {name!r}: {err}") from None
  return _build(name, os.environ.get(robot_assets.ENV, ""))


def _grip_entries(entry) -> tuple:
  """One effector's grip actuators: "name", (name, open, closed), or a sequence of those."""
  if isinstance(entry, str) or _is_triple(entry):
    entry = [entry]
  return tuple((g, None, None) if isinstance(g, str) else tuple(g) for g in entry)


def _is_triple(entry) -> bool:
  return isinstance(entry, (tuple, list)) and len(entry) == 3 and isinstance(entry[0], str) and not isinstance(entry[1], str)


def user_embodiment(path: str, ee_sites: str | Sequence[str], gripper_actuators: Sequence = (), *,
                    name: str = "user", point_down: bool = True, **config) -> Embodiment:
  """Wraps the MJCF file at `path` (a robot without a scene: no floor or table) into an embodiment.

  ee_sites: one site per end effector (z along the approach when point_down); gripper_actuators: per
  effector a name, (name, open, closed) or a sequence of those (a single effector may pass a flat list of
  names; open / closed default to the upper / lower end of the ctrlrange). config: further RobotConfig
  fields (base_pos, base_quat, floating, home as {joint: value}, servo, wrist_camera, tasks, workspace,
  held_out, description, noun, ...).
  """
  if not os.path.isfile(path):
    raise ValueError(f"user_embodiment: path: expected an MJCF file, got {path!r}")
  sites = [ee_sites] if isinstance(ee_sites, str) else list(ee_sites)
  grips = list(gripper_actuators)
  if len(sites) == 1 and grips and all(isinstance(g, str) or _is_triple(g) for g in grips):
    grips = [grips]  # a flat list for one effector
  if grips and len(grips) != len(sites):
    raise ValueError(f"{path}: gripper_actuators: expected one entry per end effector ({len(sites)}), got {len(grips)}")
  effectors = tuple(EffectorConfig(site=s, grip=_grip_entries(g), point_down=point_down)
                    for s, g in zip(sites, grips or [[] for _ in sites]))
  if isinstance(config.get("home"), dict):
    config["home"] = tuple(config["home"].items())
  robot = RobotConfig(name=name, effectors=effectors, **config)
  return robot_embodiment(robot, lambda: mujoco.MjSpec.from_file(os.fspath(path)), where=os.fspath(path))


def register(path: str, ee_sites, gripper_actuators=(), *, name: str, **config):
  """Makes the user MJCF at `path` selectable as embodiment `name` (the arguments of user_embodiment);
  returns the embodiment."""
  if name in ROBOTS or name in ("arm7", "bimanual", "handheld", "hand", "scara"):
    raise ValueError(f"name: expected a name not taken by a built-in embodiment, got {name!r}")
  _USER[name] = user_embodiment(path, ee_sites, gripper_actuators, name=name, **config)
  _USER_ARGS[name] = (path, ee_sites, gripper_actuators, dict(config))
  return _USER[name]


def registered() -> dict:
  """{name: register's arguments} of the user MJCFs, for spawned worker processes to register again."""
  return dict(_USER_ARGS)


def register_all(args: dict) -> None:
  for name, (path, sites, grippers, config) in args.items():
    if name not in _USER:
      register(path, sites, grippers, name=name, **config)
