"""Any robot MJCF as a corpus embodiment: given its end-effector site(s) and gripper actuator(s).

The generator (generate.py) drives embodiments through tasks.Controller: position servos on the joints
between the base and each end-effector site (one damped-least-squares IK step per frame sets their
targets), grip actuators interpolated between an open and a closed target, or a mocap body welded to a
free-floating hand. A robot MJCF written for another stack rarely matches that, so `robot_embodiment`
adapts a copy of it (the file itself is never changed):

  - actuators on the arm joints that are not position servos (robosuite's torque motors) are replaced by
    position servos with `servo` gains, keeping the motor's torque limit as the servo's force range; arm
    joints without any actuator get one;
  - every body gets gravity compensation (the procedural arms have it; scripted servo tracking needs it);
  - only the gripper (the subtree that holds the site and the grip joints) collides, with the table and
    the objects (contype / conaffinity 2, as the procedural grippers), with no contacts inside the gripper;
    the arm's links collide with nothing, so scripted paths never jam on self-contact;
  - collision geoms of bodies that also carry visual-only geoms move to group 3, which the renderer
    hides, so RGB, depth and segmentation show the visual meshes; every geom gets a material (MJX's ray
    cast indexes one); sites become invisible; keyframes, sensors and world-level geoms / lights go;
  - a floating robot (`floating=True`, or a root with a free joint) is welded to a mocap target.

The adapted robot is attached to the generator's scene with `mujoco.MjSpec.attach` under the prefix
`<name>_` (so every name is unique and the robot's own compiler settings, e.g. degrees, are kept); the
`wrist` camera, if asked for, is added after attaching, under the generator's camera name.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Sequence

import mujoco
import numpy as np

from hydra0_jax.data.synth import embodiments as emb_lib

_POS, _FIXED, _AFFINE = mujoco.mjtTrn.mjTRN_JOINT, mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
HIDDEN_GROUP = 3  # mujoco.Renderer draws geom groups 0-2 only


@dataclasses.dataclass(frozen=True)
class EffectorConfig:
  """site: a site of the robot MJCF (unprefixed); with point_down its z axis is the approach direction.
  grip: (actuator, open, closed) per grip actuator; None for open / closed takes the actuator's ctrlrange
  (upper end open, lower end closed)."""

  site: str
  grip: tuple[tuple[str, float | None, float | None], ...] = ()
  point_down: bool = True


@dataclasses.dataclass(frozen=True)
class WristCamera:
  """A camera named `wrist` on `body` (unprefixed) at `pos`, looking along `forward`, image up `up`
  (both in the body frame)."""

  body: str
  pos: tuple[float, float, float]
  forward: tuple[float, float, float]
  up: tuple[float, float, float]
  fovy: float = 75.0


@dataclasses.dataclass(frozen=True)
class RobotConfig:
  name: str
  effectors: tuple[EffectorConfig, ...]
  description: str = "user robot (MJCF)"
  noun: str = "the robot"
  plural: bool = False
  base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
  base_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
  floating: bool = False
  home: tuple[tuple[str, float], ...] = ()  # unprefixed joint -> value; unset: grip joints open, others 0
  servo: tuple[float, float] = (300.0, 30.0)  # kp (N m / rad), kv of the servos added on the arm joints
  wrist_camera: WristCamera | None = None
  tasks: tuple[str, ...] = ("reach", "push", "pick_place")
  workspace: tuple[tuple[float, float], tuple[float, float]] = ((0.38, 0.56), (-0.18, 0.18))
  held_out: bool = False
  push_grip: float = 0.0
  deformables: bool = True  # rope / cloth episodes drawn for it (embodiments.Embodiment.deformables)

  @property
  def prefix(self) -> str:
    return f"{self.name}_"


def _fail(where: str, field: str, expected: str, got) -> ValueError:
  return ValueError(f"{where}: {field}: expected {expected}, got {got}")


def _is_position_servo(act) -> bool:
  return (act.trntype == _POS and act.gaintype == _FIXED and act.biastype == _AFFINE
          and abs(act.biasprm[1] + act.gainprm[0]) < 1e-9 * max(1.0, abs(act.gainprm[0])))


@dataclasses.dataclass
class _Prepared:
  spec: mujoco.MjSpec  # adapted robot, unprefixed
  roots: tuple[str, ...]
  arm_actuators: tuple[tuple[str, ...], ...]  # per effector
  grip: tuple[tuple[tuple[str, float, float], ...], ...]
  home: dict[str, float]
  root_pose: tuple[tuple[float, ...], tuple[float, ...]]  # floating: the root's pose in the base frame
  free_joint: str | None  # floating: the root's free joint, welded to a mocap target


def _compile(spec: mujoco.MjSpec, where: str) -> mujoco.MjModel:
  try:
    return spec.compile()
  except ValueError as err:
    raise _fail(where, "MJCF", "a model MuJoCo compiles", str(err)) from err


def _ancestors(model: mujoco.MjModel, body: int) -> list[int]:
  chain = []
  while body > 0:
    chain.append(body)
    body = int(model.body_parentid[body])
  return chain


def _lowest_common_ancestor(model, bodies: Sequence[int]) -> int:
  common = None
  for body in bodies:
    chain = _ancestors(model, body)
    common = chain if common is None else [b for b in common if b in chain]
  return common[0] if common else 0


def prepare(spec: mujoco.MjSpec, config: RobotConfig, where: str) -> _Prepared:
  """Adapts `spec` (a standalone robot MJCF, modified in place) to the controller's interface."""
  for element in list(spec.keys) + list(spec.sensors):
    spec.delete(element)
  for element in list(spec.worldbody.geoms) + list(spec.worldbody.lights):
    spec.delete(element)
  for k, body in enumerate(spec.bodies):
    if not body.name:
      body.name = f"body{k}"
  model = _compile(spec, where)
  name = functools.partial(mujoco.mj_id2name, model)
  roots = tuple(name(mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, model.nbody) if model.body_parentid[b] == 0)
  if not roots:
    raise _fail(where, "worldbody", "at least one robot body", "none")
  floating = config.floating or any(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(model.njnt))
  # (a root that has a free joint already floats; one without gets one)
  if floating and len(roots) != 1:
    raise _fail(where, "worldbody", "one root body for a floating robot", list(roots))
  actuators = {name(mujoco.mjtObj.mjOBJ_ACTUATOR, a): a for a in range(model.nu)}
  gripper_bodies, arm_joints, grips = set(), [], []
  for eff in config.effectors:
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, eff.site)
    if site < 0:
      sites = [name(mujoco.mjtObj.mjOBJ_SITE, s) for s in range(model.nsite)]
      raise _fail(where, "effector site", f"a site of the MJCF (one of {sites})", repr(eff.site))
    grip, grip_bodies = [], []
    for act, open_value, closed_value in eff.grip:
      if act not in actuators:
        known = sorted(a for a in actuators if a)
        raise _fail(where, "gripper actuator", f"an actuator of the MJCF (one of {known})", repr(act))
      a = actuators[act]
      low, high = model.actuator_ctrlrange[a] if model.actuator_ctrllimited[a] else (0.0, 1.0)
      grip.append((act, float(high if open_value is None else open_value),
                   float(low if closed_value is None else closed_value)))
      if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
        grip_bodies.append(int(model.jnt_bodyid[model.actuator_trnid[a, 0]]))
    grips.append(tuple(grip))
    site_body = int(model.site_bodyid[site])
    hand = _lowest_common_ancestor(model, [site_body] + grip_bodies)
    gripper_bodies |= {b for b in range(model.nbody) if hand in _ancestors(model, b)}
    chain = [] if floating else [j for b in reversed(_ancestors(model, site_body))
                                 for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])]
    for j in chain:
      if int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
        raise _fail(where, f"joint {name(mujoco.mjtObj.mjOBJ_JOINT, j)!r}",
                    "hinge or slide joints between base and site", "a ball / free joint")
    arm_joints.append([name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in chain])
  servo_of = _install_servos(spec, model, config, arm_joints)
  _collision_and_looks(spec, model, {name(mujoco.mjtObj.mjOBJ_BODY, b) for b in gripper_bodies})
  root_pose, free_joint = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), None
  if floating:
    root = spec.body(roots[0])
    if not _has_free(root):
      root.add_freejoint(name="free")
    free_joint = next(j.name for j in root.joints if j.type == mujoco.mjtJoint.mjJNT_FREE)
    root_pose = (tuple(float(v) for v in root.pos), tuple(float(v) for v in root.quat))
  opened = {}  # fingers start open, unless config.home says otherwise
  for eff_grip in grips:
    for act, open_value, _ in eff_grip:
      a = actuators[act]
      if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
        opened[name(mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])] = open_value
  home = _home(model, config, opened, where)
  return _Prepared(spec, roots, tuple(tuple(servo_of[j] for j in js) for js in arm_joints), tuple(grips), home,
                   root_pose, free_joint)


def _install_servos(spec: mujoco.MjSpec, model: mujoco.MjModel, config: RobotConfig,
                    arm_joints: list[list[str]]) -> dict[str, str]:
  """{arm joint: its position servo}. Keeps one position servo per joint and replaces anything else
  acting on it, a motor's torque limit (robosuite's motors carry the real ones) becoming the force range."""
  kp, kv = config.servo
  arm_set = {j for js in arm_joints for j in js}
  servo_of: dict[str, str] = {}
  limits: dict[str, float] = {}
  for act in list(spec.actuators):
    if act.trntype != _POS or act.target not in arm_set:
      continue
    if _is_position_servo(act) and act.target not in servo_of:
      act.name = act.name or f"{act.target}_servo"
      servo_of[act.target] = act.name
      continue
    if act.ctrllimited == mujoco.mjtLimited.mjLIMITED_TRUE or (
        act.ctrllimited == mujoco.mjtLimited.mjLIMITED_AUTO and act.ctrlrange[0] < act.ctrlrange[1]):
      limits[act.target] = max(limits.get(act.target, 0.0), float(np.abs(act.ctrlrange).max() * abs(act.gear[0])))
    spec.delete(act)
  for joint in (j for js in arm_joints for j in js):
    if joint in servo_of:
      continue
    act = spec.add_actuator(name=f"{joint}_servo", target=joint, trntype=_POS)
    act.set_to_position(kp=kp, kv=kv)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if model.jnt_limited[jid]:
      act.ctrlrange, act.ctrllimited = model.jnt_range[jid], mujoco.mjtLimited.mjLIMITED_TRUE
    if joint in limits:
      act.forcerange, act.forcelimited = [-limits[joint], limits[joint]], mujoco.mjtLimited.mjLIMITED_TRUE
    servo_of[joint] = act.name
  return servo_of


def _collision_and_looks(spec: mujoco.MjSpec, model: mujoco.MjModel, gripper: set[str]) -> None:
  visual_bodies = {g.parent.name for g in spec.geoms if not (g.contype or g.conaffinity) and g.group < HIDDEN_GROUP}
  colliders = set()
  materials: dict[tuple[float, ...], str] = {}
  for geom in spec.geoms:
    body = geom.parent.name
    if geom.contype or geom.conaffinity:
      if body in visual_bodies:
        geom.group = HIDDEN_GROUP
      if body in gripper:
        geom.contype, geom.conaffinity = 2, 2
        colliders.add(body)
      else:
        geom.contype, geom.conaffinity = 0, 0
    if not geom.material:
      key = tuple(round(float(v), 4) for v in geom.rgba)
      if key not in materials:
        materials[key] = f"hydra0_rgba{len(materials)}"
        spec.add_material(name=materials[key], rgba=list(key))
      geom.material = materials[key]
  for site in spec.sites:
    site.rgba = [site.rgba[0], site.rgba[1], site.rgba[2], 0.0]
  for body in spec.bodies:
    body.gravcomp = 1.0
  colliders = sorted(colliders)
  for i, first in enumerate(colliders):
    for second in colliders[i + 1:]:
      spec.add_exclude(bodyname1=first, bodyname2=second)


def _home(model, config: RobotConfig, opened: dict[str, float], where: str) -> dict[str, float]:
  """Home joint values: config.home, else open fingers, else 0 clipped into the joint's range."""
  joints = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j): j for j in range(model.njnt)
            if int(model.jnt_type[j]) in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))}
  home = {j: float(np.clip(0.0, *model.jnt_range[i])) if model.jnt_limited[i] else 0.0 for j, i in joints.items()}
  home.update(opened)
  for joint, value in config.home:
    if joint not in joints:
      raise _fail(where, "home", f"hinge / slide joints of the MJCF (one of {sorted(joints)[:12]})", repr(joint))
    home[joint] = float(value)
  return home


def _look_quat(forward, up) -> list[float]:
  """Camera orientation (w, x, y, z) looking along `forward` with image up `up` (the camera's -z, y)."""
  back = -np.asarray(forward, float) / np.linalg.norm(forward)
  x = np.cross(np.asarray(up, float), back)
  x /= np.linalg.norm(x)
  quat = np.zeros(4)
  mujoco.mju_mat2Quat(quat, np.stack([x, np.cross(back, x), back], 1).ravel())
  return quat.tolist()


def _match_options(child: mujoco.MjSpec, parent: mujoco.MjSpec) -> None:
  """Gives the robot the scene's physics options, so attaching reports no conflicts (the scene's win)."""
  for field in ("timestep", "gravity", "wind", "magnetic", "density", "viscosity", "impratio", "tolerance",
                "ls_tolerance", "noslip_tolerance", "ccd_tolerance", "integrator", "cone", "jacobian", "solver",
                "iterations", "ls_iterations", "noslip_iterations", "ccd_iterations", "disableflags", "enableflags",
                "o_margin", "o_solref", "o_solimp", "o_friction"):
    if hasattr(parent.option, field):
      try:
        setattr(child.option, field, getattr(parent.option, field))
      except (AttributeError, TypeError):  # read-only or differently typed in this MuJoCo build:
        pass  # the robot keeps its own value, and attaching reports that field alone


@dataclasses.dataclass(frozen=True, eq=False)
class Attachment:
  """The embodiment's `compile_scene` hook: the scene XML compiled with a copy of the adapted robot."""

  config: RobotConfig
  load: Callable[[], _Prepared]

  def __call__(self, xml: str) -> mujoco.MjModel:
    scene = mujoco.MjSpec.from_string(xml)
    self.attach(scene)
    return scene.compile()

  def attach(self, scene: mujoco.MjSpec) -> None:
    prepared, config = self.load(), self.config
    robot = prepared.spec.copy()
    _match_options(robot, scene)
    frame = scene.worldbody.add_frame(pos=list(config.base_pos), quat=list(config.base_quat))
    scene.attach(robot, prefix=config.prefix, frame=frame)
    if config.wrist_camera is not None:
      cam = config.wrist_camera
      scene.body(config.prefix + cam.body).add_camera(name=emb_lib.WRIST_CAMERA, pos=list(cam.pos),
                                                       quat=_look_quat(cam.forward, cam.up), fovy=cam.fovy)
    if prepared.free_joint is not None:
      pos, quat = _world_pose(config, prepared.root_pose)
      scene.worldbody.add_body(name=config.prefix + "target", mocap=True, pos=pos, quat=quat)
      scene.add_equality(type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY, name1=config.prefix + "target",
                         name2=config.prefix + prepared.roots[0], solref=[0.01, 1.0])


def _has_free(body) -> bool:
  return any(j.type == mujoco.mjtJoint.mjJNT_FREE for j in body.joints)


def _world_pose(config: RobotConfig, local) -> tuple[list[float], list[float]]:
  pos, quat = np.zeros(3), np.zeros(4)
  mujoco.mju_mulPose(pos, quat, np.asarray(config.base_pos, float), np.asarray(config.base_quat, float),
                     np.asarray(local[0], float), np.asarray(local[1], float))
  return pos.tolist(), quat.tolist()


def robot_embodiment(config: RobotConfig, load_spec: Callable[[], mujoco.MjSpec], *, where: str) -> emb_lib.Embodiment:
  """The generator's Embodiment for a robot MJCF. load_spec returns a fresh spec of it; it is read and
  adapted once, here (the names the controller needs come from that), and every scene attaches a copy."""

  @functools.lru_cache(maxsize=1)
  def load() -> _Prepared:
    return prepare(load_spec(), config, where)

  prepared = load()
  p = config.prefix
  floating = prepared.free_joint is not None
  effectors = tuple(emb_lib.Effector(
      site=p + eff.site, arm_actuators=tuple(p + a for a in acts), mocap_body=p + "target" if floating else None,
      grip=tuple((p + a, o, c) for a, o, c in grip), point_down=eff.point_down)
      for eff, acts, grip in zip(config.effectors, prepared.arm_actuators, prepared.grip))
  mocap_home = ()
  if floating:
    pos, quat = _world_pose(config, prepared.root_pose)
    mocap_home = ((p + "target", tuple(pos), tuple(quat), p + prepared.free_joint),)
  return emb_lib.Embodiment(
      name=config.name, description=config.description, noun=config.noun, plural=config.plural,
      roots=tuple(p + r for r in prepared.roots), effectors=effectors, assets="", defaults="", body="", actuators="",
      home_qpos=tuple((p + j, v) for j, v in prepared.home.items()), mocap_home=mocap_home, tasks=config.tasks,
      workspace=config.workspace, held_out=config.held_out, has_wrist_camera=config.wrist_camera is not None,
      push_grip=config.push_grip, deformables=config.deformables, compile_scene=Attachment(config, load))


def mjx_kinematics_model(model: mujoco.MjModel):
  """`mjx.put_model` of a copy of `model` without contact pairs, for the MJX track route
  (`kinematic.recorded_flow(..., backend="mjx", mjx_model=...)`: kinematics, cameras, rays).

  MJX 3.17 has no box-cylinder collision, so put_model refuses every corpus scene with a cylinder object
  on the box table, procedural or real; tracks need no contacts, and the generator itself simulates and
  tracks through the C API, so only this route needs the copy.
  """
  import copy

  from mujoco import mjx

  stripped = copy.copy(model)  # MjModel supports copy: the arrays below are the copy's own
  stripped.geom_contype[:] = 0
  stripped.geom_conaffinity[:] = 0
  return mjx.put_model(stripped)
