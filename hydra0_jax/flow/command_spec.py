"""How a command row drives a MuJoCo model (paper §2.1 deployment): the controller spec and its checks.

`CommandSpec.create` resolves, once and on the host, what `flow/command.py`'s rollout needs: the mode
(`joint` position targets, width nu, or `ee_delta` end-effector deltas), the physics substeps of a video
frame, and for `ee_delta` the driver of the end effector: the joint actuators of the site's kinematic
chain (an arm, moved by differential IK) or a mocap body welded to that chain (a floating, handheld
gripper as UMI-style data records it, moved by setting its pose). `check_commands` validates command
arrays; `mjx_unsupported` names what MJX cannot simulate in a model (docs/architecture.md, "Deployment
flow"), so callers can say so before compiling anything.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

MODES = ("joint", "ee_delta")
_SLIDE_OR_HINGE = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
_JOINT_TRANSMISSIONS = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))


@dataclasses.dataclass(frozen=True)
class CommandSpec:
  """How a command row drives the actuators. Hashable (all fields static), so it can close over jit.

  Build it with `CommandSpec.create(model, ...)`, which resolves names to ids and checks the model.
  `driver` is "joint" (mode joint), "arm" (ee_delta through differential IK) or "mocap" (ee_delta
  moving the pose of `mocap_body`, welded to the site's body chain).
  """

  mode: str  # "joint" | "ee_delta"
  nu: int
  substeps: int  # physics steps per video frame
  site: str = ""
  site_id: int = -1
  site_body: int = -1
  rotation: bool = False  # ee_delta: the row carries an axis-angle rotation delta after the translation
  damping: float = 0.05  # lambda of the damped least squares, in the units of the task error (m, rad)
  closed_loop: bool = True
  arm_actuators: tuple[int, ...] = ()
  arm_qpos_adr: tuple[int, ...] = ()
  arm_dof_adr: tuple[int, ...] = ()
  arm_gear: tuple[float, ...] = ()
  arm_lower: tuple[float, ...] = ()  # joint range, -inf/inf where the joint is unlimited
  arm_upper: tuple[float, ...] = ()
  gripper_actuator: int = -1
  mocap_body: int = -1  # ee_delta on a floating effector: the mocap body (body id) welded to the site's chain
  mocap_id: int = -1  # its row of mocap_pos / mocap_quat

  @property
  def driver(self) -> str:
    return "joint" if self.mode == "joint" else ("mocap" if self.mocap_id >= 0 else "arm")

  @classmethod
  def create(cls, model: mujoco.MjModel, mode: str = "joint", *, site: str = "ee", fps: float = 16.0,
             substeps: int | None = None, rotation: bool = False, damping: float = 0.05,
             gripper: str | None = "gripper", closed_loop: bool = True) -> "CommandSpec":
    """Resolves the controller for `model`.

    substeps defaults to round(1 / (fps * timestep)) (the arm scene: 1 / (16 * 0.0025) = 25); an fps
    that is not a whole number of steps is an error, since it would silently change the video's time
    base. ee_delta: the arm joints are those of joint-transmission actuators on the site body's chain
    (so the gripper's fingers, which do not move the site, drop out); without any, a mocap body welded
    to the chain moves the site (damping and closed_loop then play no part: the pose is set exactly).
    `gripper` names the actuator that takes the last column (None: no gripper column). `closed_loop`
    integrates the commanded deltas into a reference pose and feeds back the tracking error (CLIK), so
    the servo lag does not accumulate. Joint targets on a mocap-driven site are an error: no actuator
    moves such a robot's body, only its pose does.
    """
    if mode not in MODES:
      raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if model.nu < 1:
      raise ValueError(f"model.nu: expected >= 1 actuator for a command, got {model.nu}")
    steps = _substeps(model, fps, substeps)
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if mode == "joint":
      mocap = _welded_mocap(model, int(model.site_bodyid[site_id])) if site_id >= 0 else -1
      if mocap >= 0:
        raise ValueError(f"mode: expected 'ee_delta' for site {site!r}, which the mocap body "
                         f"{_body_name(model, mocap)!r} moves (no joint actuator moves it, so joint targets leave "
                         f"it in place), got 'joint'; use mode 'ee_delta': the mocap pose follows the deltas, "
                         f"the gripper the last column")
      return cls(mode=mode, nu=int(model.nu), substeps=steps)
    if not damping > 0:
      raise ValueError(f"damping: expected > 0, got {damping}")
    if site_id < 0:
      names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
      raise ValueError(f"site: expected one of the model's sites {names}, got {site!r}")
    grip = -1
    if gripper is not None:
      grip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, gripper)
      if grip < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]
        raise ValueError(f"gripper: expected one of the model's actuators {names} or None, got {gripper!r}")
    site_body = int(model.site_bodyid[site_id])
    common = dict(mode=mode, nu=int(model.nu), substeps=steps, site=site, site_id=int(site_id), site_body=site_body,
                  rotation=bool(rotation), damping=float(damping), closed_loop=bool(closed_loop),
                  gripper_actuator=int(grip))
    chain = set(_ancestors(model, site_body))
    arm = []
    for a in range(model.nu):
      joint = int(model.actuator_trnid[a, 0])
      if a == grip or int(model.actuator_trntype[a]) not in _JOINT_TRANSMISSIONS:
        continue
      if int(model.jnt_type[joint]) in _SLIDE_OR_HINGE and int(model.jnt_bodyid[joint]) in chain:
        arm.append(a)
    if not arm:
      mocap = _welded_mocap(model, site_body)
      if mocap < 0:
        raise ValueError(f"site {site!r}: expected joint actuators on its kinematic chain or a mocap body welded "
                         f"to it, got neither")
      return cls(**common, mocap_body=mocap, mocap_id=int(model.body_mocapid[mocap]))
    for a in arm:  # targets are positions: the servo must be kp * (ctrl - length)
      if (int(model.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_AFFINE)
          or not model.actuator_biasprm[a, 1] < 0):
        raise ValueError(f"actuator {a}: expected a position servo (affine bias, -kp < 0) for ee_delta, "
                         f"got biastype {int(model.actuator_biastype[a])} biasprm {model.actuator_biasprm[a, :3]}")
    joints = [int(model.actuator_trnid[a, 0]) for a in arm]
    limited = np.asarray([bool(model.jnt_limited[j]) for j in joints])
    ranges = np.asarray([model.jnt_range[j] for j in joints], np.float64)
    return cls(
        **common, arm_actuators=tuple(arm), arm_qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        arm_dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        arm_gear=tuple(float(model.actuator_gear[a, 0]) for a in arm),
        arm_lower=tuple(np.where(limited, ranges[:, 0], -np.inf).tolist()),
        arm_upper=tuple(np.where(limited, ranges[:, 1], np.inf).tolist()))

  @property
  def width(self) -> int:
    if self.mode == "joint":
      return self.nu
    return (6 if self.rotation else 3) + (1 if self.gripper_actuator >= 0 else 0)

  def describe_width(self) -> str:
    if self.mode == "joint":
      return f"width {self.nu} for mode 'joint' (one position target per actuator, nu = {self.nu})"
    parts = ["translation [3]"] + (["rotation [3]"] if self.rotation else []) + (
        ["gripper [1]"] if self.gripper_actuator >= 0 else [])
    return f"width {self.width} for mode 'ee_delta' ({' + '.join(parts)})"


def _substeps(model: mujoco.MjModel, fps: float, substeps: int | None) -> int:
  if substeps is not None:
    if int(substeps) < 1:
      raise ValueError(f"substeps: expected >= 1, got {substeps}")
    return int(substeps)
  if not fps > 0:
    raise ValueError(f"fps: expected > 0, got {fps}")
  exact = 1.0 / (fps * model.opt.timestep)
  steps = max(1, int(round(exact)))
  if abs(steps - exact) > 0.01 * exact:
    raise ValueError(f"fps: expected a whole number of timesteps ({model.opt.timestep} s) per frame, "
                     f"got {exact:.3f} steps at {fps} fps; pass substeps")
  return steps


def _ancestors(model: mujoco.MjModel, body: int) -> list[int]:
  chain = [body]
  while body > 0:
    body = int(model.body_parentid[body])
    chain.append(body)
  return chain


def _body_name(model: mujoco.MjModel, body: int) -> str:
  return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body) or f"#{body}"


def _welded_mocap(model: mujoco.MjModel, site_body: int) -> int:
  """The mocap body (body id) an initially active weld ties to a body of the site's chain, -1 if none.

  Only through a weld: the flow is computed from qpos (flow/command.py), which carries the welded body's
  free joint but not a mocap body's own pose.
  """
  chain = set(_ancestors(model, site_body)) - {0}
  for e in range(model.neq):
    if int(model.eq_type[e]) != int(mujoco.mjtEq.mjEQ_WELD) or not model.eq_active0[e]:
      continue
    ends = [int(model.eq_obj1id[e]), int(model.eq_obj2id[e])]
    if int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE):
      ends = [int(model.site_bodyid[s]) for s in ends]
    for a, b in (ends, ends[::-1]):
      if int(model.body_mocapid[a]) >= 0 and b in chain:
        return a
  return -1


def check_commands(commands, spec: CommandSpec, *, batched: bool) -> np.ndarray:
  """Host-side validation: commands[T, width] (or [B, T, width]) of finite numbers."""
  commands = np.asarray(commands)
  layout = "[B, T, width]" if batched else "[T, width]"
  if commands.ndim != (3 if batched else 2):
    raise ValueError(f"commands: expected shape {layout}, got {commands.shape}")
  if commands.shape[-1] != spec.width:
    raise ValueError(f"commands: expected {spec.describe_width()}, got width {commands.shape[-1]}")
  if commands.shape[-2] < 1 or (batched and commands.shape[0] < 1):
    raise ValueError(f"commands: expected at least one candidate and T >= 1 frames, got shape {commands.shape}")
  if not np.issubdtype(commands.dtype, np.number) or np.issubdtype(commands.dtype, np.complexfloating):
    raise ValueError(f"commands: expected a real dtype, got {commands.dtype}")
  bad = ~np.isfinite(commands)
  if bad.any():
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(f"commands: expected finite values, got {commands[where]} at index {where}")
  return commands


def mjx_unsupported(model: mujoco.MjModel) -> str | None:
  """What of `model` MJX cannot simulate (None: it can), without compiling anything.

  Flex objects (the cloth of the built-in corpus' cloth tasks; its ropes are bodies and simulate) are named
  first, since `mjx.put_model` refuses them ("Flex not implemented"); any other limitation is whatever
  `mjx.put_model` raises (its checks are host-side: no tracing, no compilation).
  """
  if model.nflex:
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_FLEX, f) or f"#{f}" for f in range(model.nflex)]
    return f"{model.nflex} flex object(s) {names[:4]} (deformable bodies such as cloth; MJX simulates no flex)"
  from mujoco import mjx  # noqa: PLC0415

  try:
    mjx.put_model(model)
  except NotImplementedError as err:
    return str(err)
  return None
