"""Deployment action flow from a candidate command (paper §2.1, "Constructing and Sampling Action Flow").

At deployment the paper obtains the flow "by executing the candidate command through the robot
controller and physics simulation" (Isaac Lab there, MJX here; architecture.md §1.1). A command is either
absolute joint position targets for the position actuators (`mode="joint"`, width nu) or per-frame
end-effector deltas executed by a damped-least-squares differential-IK controller (`mode="ee_delta"`,
translation [3] (+ axis-angle rotation [3]) + gripper target [1]). The rollout is a `lax.scan` over
video frames; command t is held in `ctrl` for the `substeps` physics steps of frames t -> t+1, so the
state (and the flow) at frame t depends only on commands[:t]. The resulting states go through the
geometry-aware route of Eq. (kinematic_projection): link transforms move surface points, the camera
projects them, and visibility is depth > 0, inside the image and an unoccluded camera ray.

`make_command_to_flow` compiles ONE `jax.jit` over a `vmap` over candidates: commands[B, T, width] ->
tracks[B, T+1, N, 2], visible[B, T+1, N], qpos[B, T+1, nq]. `rollout_cpu` is the MuJoCo C API twin of
`rollout` (same control law) for tests and CPU use.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import kinematic
from hydra0_jax.flow import visibility as visibility_lib
from hydra0_jax.flow.surface import SurfacePoints
from hydra0_jax.flow.tracks import ActionFlow

MODES = ("joint", "ee_delta")
_SLIDE_OR_HINGE = (int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE))
_JOINT_TRANSMISSIONS = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))


@dataclasses.dataclass(frozen=True)
class CommandSpec:
  """How a command row drives the actuators. Hashable (all fields static), so it can close over jit.

  Build it with `CommandSpec.create(model, ...)`, which resolves names to ids and checks the model.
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

  @classmethod
  def create(cls, model: mujoco.MjModel, mode: str = "joint", *, site: str = "ee", fps: float = 16.0,
             substeps: int | None = None, rotation: bool = False, damping: float = 0.05,
             gripper: str | None = "gripper", closed_loop: bool = True) -> "CommandSpec":
    """Resolves the controller for `model`.

    substeps defaults to round(1 / (fps * timestep)) (the arm scene: 1 / (16 * 0.0025) = 25); an fps
    that is not a whole number of steps is an error, since it would silently change the video's time
    base. ee_delta: the arm joints are those of joint-transmission actuators on the site body's chain
    (so the gripper's fingers, which do not move the site, drop out); `gripper` names the actuator that
    takes the last column (None: no gripper column). `closed_loop` integrates the commanded deltas into
    a reference pose and feeds back the tracking error (CLIK), so the servo lag does not accumulate.
    """
    if mode not in MODES:
      raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if model.nu < 1:
      raise ValueError(f"model.nu: expected >= 1 actuator for a command, got {model.nu}")
    steps = _substeps(model, fps, substeps)
    if mode == "joint":
      return cls(mode=mode, nu=int(model.nu), substeps=steps)
    if not damping > 0:
      raise ValueError(f"damping: expected > 0, got {damping}")
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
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
    chain = set(_ancestors(model, site_body))
    arm = []
    for a in range(model.nu):
      joint = int(model.actuator_trnid[a, 0])
      if a == grip or int(model.actuator_trntype[a]) not in _JOINT_TRANSMISSIONS:
        continue
      if int(model.jnt_type[joint]) in _SLIDE_OR_HINGE and int(model.jnt_bodyid[joint]) in chain:
        arm.append(a)
    if not arm:
      raise ValueError(f"site {site!r}: expected joint actuators on its kinematic chain, got none")
    for a in arm:  # targets are positions: the servo must be kp * (ctrl - length)
      if (int(model.actuator_biastype[a]) != int(mujoco.mjtBias.mjBIAS_AFFINE)
          or not model.actuator_biasprm[a, 1] < 0):
        raise ValueError(f"actuator {a}: expected a position servo (affine bias, -kp < 0) for ee_delta, "
                         f"got biastype {int(model.actuator_biastype[a])} biasprm {model.actuator_biasprm[a, :3]}")
    joints = [int(model.actuator_trnid[a, 0]) for a in arm]
    limited = np.asarray([bool(model.jnt_limited[j]) for j in joints])
    ranges = np.asarray([model.jnt_range[j] for j in joints], np.float64)
    return cls(
        mode=mode, nu=int(model.nu), substeps=steps, site=site, site_id=int(site_id), site_body=site_body,
        rotation=bool(rotation), damping=float(damping), closed_loop=bool(closed_loop),
        arm_actuators=tuple(arm), arm_qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        arm_dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        arm_gear=tuple(float(model.actuator_gear[a, 0]) for a in arm),
        arm_lower=tuple(np.where(limited, ranges[:, 0], -np.inf).tolist()),
        arm_upper=tuple(np.where(limited, ranges[:, 1], np.inf).tolist()),
        gripper_actuator=int(grip))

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


# ----------------------------------------------------------------------------- rotations (jnp)

def _skew(w):
  zero = jnp.zeros_like(w[..., 0])
  return jnp.stack([jnp.stack([zero, -w[..., 2], w[..., 1]], -1),
                    jnp.stack([w[..., 2], zero, -w[..., 0]], -1),
                    jnp.stack([-w[..., 1], w[..., 0], zero], -1)], -2)


def _exp_so3(w):
  """Rodrigues' formula; the series form keeps it exact and NaN-free as |w| -> 0."""
  theta2 = jnp.sum(w * w, -1)[..., None, None]
  small = theta2 < 1e-12
  theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
  a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
  b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2))
  k = _skew(w)
  return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def _log_so3(R):
  """Axis-angle of a rotation with angle < pi (controller errors are small); atan2 keeps it stable."""
  vee = 0.5 * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin(theta) * axis
  sin = jnp.linalg.norm(vee)
  theta = jnp.arctan2(sin, 0.5 * (jnp.trace(R) - 1.0))
  return vee * jnp.where(sin > 1e-9, theta / jnp.where(sin > 1e-9, sin, 1.0), 1.0)


# ----------------------------------------------------------------------------- MJX rollout

def _dls(J, err, damping):
  """dq = J^T (J J^T + lambda^2 I)^-1 err: damped least squares, well-posed near singularities."""
  gram = J @ J.T + (damping ** 2) * jnp.eye(J.shape[0], dtype=J.dtype)
  return J.T @ jnp.linalg.solve(gram, err)


def _ee_control(mjx_model, data, command, ref_pos, ref_mat, spec: CommandSpec):
  """One frame of differential IK at the state `data` (q_t). Returns (ctrl, new reference pose)."""
  # Site pose and Jacobian at q_t: after mjx.step the kinematic fields are one substep stale.
  kin = mjx.com_pos(mjx_model, mjx.kinematics(mjx_model, data))
  site_pos, site_mat = kin.site_xpos[spec.site_id], kin.site_xmat[spec.site_id]
  jacp, jacr = mjx.jac(mjx_model, kin, site_pos, spec.site_body)  # each [nv, 3]
  dofs = np.asarray(spec.arm_dof_adr)
  ref_pos = ref_pos + command[:3]
  err = (ref_pos - site_pos) if spec.closed_loop else command[:3]
  J = jacp[dofs].T
  if spec.rotation:
    ref_mat = _exp_so3(command[3:6]) @ ref_mat  # world-frame delta, matching jacr's world-frame omega
    err_rot = _log_so3(ref_mat @ site_mat.T) if spec.closed_loop else command[3:6]
    err, J = jnp.concatenate([err, err_rot]), jnp.concatenate([J, jacr[dofs].T])
  q_arm = data.qpos[np.asarray(spec.arm_qpos_adr)]
  q_target = jnp.clip(q_arm + _dls(J, err, spec.damping), np.asarray(spec.arm_lower), np.asarray(spec.arm_upper))
  ctrl = data.ctrl.at[np.asarray(spec.arm_actuators)].set(np.asarray(spec.arm_gear) * q_target)
  if spec.gripper_actuator >= 0:
    ctrl = ctrl.at[spec.gripper_actuator].set(command[-1])
  return ctrl, ref_pos, ref_mat


def rollout(mjx_model, mjx_data0, commands, spec: CommandSpec):
  """qpos[T+1, nq]: frame 0 is the initial state; command t is held during frames t -> t+1.

  A `lax.scan` over frames with a `fori_loop` of `spec.substeps` `mjx.step` calls inside, so qpos[t]
  depends on commands[:t] only. Pure and jit-able; validation lives in the public wrappers. Float32
  dots run at full precision: GPUs default them to TF32 (~1e-3 relative), too coarse for the IK solve
  and the contact solver.
  """
  with jax.default_matmul_precision("highest"):
    return _rollout(mjx_model, mjx_data0, jnp.asarray(commands), spec)


def _rollout(mjx_model, mjx_data0, commands, spec: CommandSpec):
  dtype = mjx_data0.qpos.dtype
  kin0 = mjx.kinematics(mjx_model, mjx_data0)
  ref0 = ((kin0.site_xpos[spec.site_id], kin0.site_xmat[spec.site_id]) if spec.mode == "ee_delta"
          else (jnp.zeros(3, dtype), jnp.eye(3, dtype=dtype)))

  def frame(carry, command):
    data, ref_pos, ref_mat = carry
    if spec.mode == "joint":
      ctrl = command.astype(data.ctrl.dtype)
    else:
      ctrl, ref_pos, ref_mat = _ee_control(mjx_model, data, command.astype(dtype), ref_pos, ref_mat, spec)
    stepped = jax.lax.fori_loop(0, spec.substeps, lambda _, d: mjx.step(mjx_model, d), data.replace(ctrl=ctrl))
    return (stepped, ref_pos, ref_mat), data.qpos

  (last, _, _), qpos = jax.lax.scan(frame, (mjx_data0, *ref0), commands)
  return jnp.concatenate([qpos, last.qpos[None]], axis=0)


# ----------------------------------------------------------------------------- C API reference

def rollout_cpu(model: mujoco.MjModel, data0: mujoco.MjData, commands, spec: CommandSpec) -> np.ndarray:
  """The MuJoCo C API twin of `rollout` (same control law; `mj_jacSite`, `mj_step`): qpos[T+1, nq]."""
  commands = check_commands(commands, spec, batched=False)
  data = mujoco.MjData(model)
  mujoco.mj_copyData(data, model, data0)
  out = np.empty((commands.shape[0] + 1, model.nq))
  ref_pos = ref_mat = None
  if spec.mode == "ee_delta":
    mujoco.mj_kinematics(model, data)
    ref_pos, ref_mat = data.site_xpos[spec.site_id].copy(), data.site_xmat[spec.site_id].reshape(3, 3).copy()
  for t, command in enumerate(commands.astype(np.float64)):
    out[t] = data.qpos
    if spec.mode == "joint":
      data.ctrl[:] = command
    else:
      ref_pos, ref_mat = _ee_control_cpu(model, data, command, ref_pos, ref_mat, spec)
    for _ in range(spec.substeps):
      mujoco.mj_step(model, data)
  out[-1] = data.qpos
  return out


def _ee_control_cpu(model, data, command, ref_pos, ref_mat, spec: CommandSpec):
  """Writes data.ctrl from one frame of differential IK at the state in `data`; returns the reference."""
  from scipy.spatial.transform import Rotation

  mujoco.mj_kinematics(model, data)
  mujoco.mj_comPos(model, data)
  jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
  mujoco.mj_jacSite(model, data, jacp, jacr, spec.site_id)
  dofs = list(spec.arm_dof_adr)
  site_pos, site_mat = data.site_xpos[spec.site_id], data.site_xmat[spec.site_id].reshape(3, 3)
  ref_pos = ref_pos + command[:3]
  err, J = (ref_pos - site_pos) if spec.closed_loop else command[:3], jacp[:, dofs]
  if spec.rotation:
    ref_mat = Rotation.from_rotvec(command[3:6]).as_matrix() @ ref_mat
    err_rot = Rotation.from_matrix(ref_mat @ site_mat.T).as_rotvec() if spec.closed_loop else command[3:6]
    err, J = np.concatenate([err, err_rot]), np.concatenate([J, jacr[:, dofs]])
  dq = J.T @ np.linalg.solve(J @ J.T + spec.damping ** 2 * np.eye(J.shape[0]), err)
  q_target = np.clip(data.qpos[list(spec.arm_qpos_adr)] + dq, spec.arm_lower, spec.arm_upper)
  data.ctrl[list(spec.arm_actuators)] = np.asarray(spec.arm_gear) * q_target
  if spec.gripper_actuator >= 0:
    data.ctrl[spec.gripper_actuator] = command[-1]
  return ref_pos, ref_mat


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


# ----------------------------------------------------------------------------- command -> flow

class CommandToFlow:
  """`fn(state0, commands[B, T, width]) -> (tracks[B, T+1, N, 2], visible[B, T+1, N], qpos[B, T+1, nq])`.

  `state0` (an `mujoco.MjData`, an `mjx.Data` or qpos0[nq]) is shared by the B candidates. `__call__`
  validates on the host, then runs `jitted`: one `jax.jit` of a `vmap` over candidates of rollout ->
  link poses -> `points_world` -> `camera.project` -> visibility. `traces` counts its traces.
  """

  def __init__(self, model, points, camera, width, height, spec, *, visibility_mode, tol, geomgroup, ray_geoms):
    self.model, self.spec, self.points = model, spec, points
    self.width, self.height = int(width), int(height)
    self.traces = 0
    mjx_model = mjx.put_model(model)
    self._template = mjx.put_data(model, mujoco.MjData(model))
    states_to_flow = make_states_to_flow(model, points, camera, width, height, visibility=visibility_mode,
                                         tol=tol, geomgroup=geomgroup, ray_geoms=ray_geoms, jit=False)

    def one(data0, commands):
      qpos = rollout(mjx_model, data0, commands, spec)
      tracks, visible = states_to_flow(qpos)
      return tracks, visible, qpos

    def batched(data0, commands):
      self.traces += 1  # runs only while tracing: a retrace for new values would show up here
      return jax.vmap(one, in_axes=(None, 0))(data0, commands)

    self.jitted = jax.jit(batched)

  def initial_data(self, state0):
    """An `mjx.Data` for a MjData, an mjx.Data or qpos0[nq] (then qvel = 0 and ctrl = 0)."""
    if isinstance(state0, mujoco.MjData):
      return mjx.put_data(self.model, state0)
    if isinstance(state0, mjx.Data):
      if state0.qpos.shape != (self.model.nq,):
        raise ValueError(f"state0.qpos: expected shape [nq={self.model.nq}] (one state shared by the "
                         f"candidates), got {state0.qpos.shape}")
      return state0
    qpos0 = np.asarray(state0)
    if qpos0.shape != (self.model.nq,) or not np.isfinite(qpos0).all():
      raise ValueError(f"qpos0: expected finite values of shape [nq={self.model.nq}], got {qpos0.shape}")
    return self._template.replace(qpos=jnp.asarray(qpos0, self._template.qpos.dtype))

  def __call__(self, state0, commands):
    commands = check_commands(commands, self.spec, batched=True)
    return self.jitted(self.initial_data(state0), jnp.asarray(commands, jnp.float32))


def make_command_to_flow(model: mujoco.MjModel, points: SurfacePoints, camera: int | str, width: int, height: int,
                         spec: CommandSpec, *, visibility: str = "ray", tol: float = 0.012,
                         geomgroup: Sequence[int] | None = None, ray_geoms: Sequence[int | str] | None = None
                         ) -> CommandToFlow:
  """The deployment route of §2.1 as one jit: a batch of commands -> a batch of flows (see `CommandToFlow`).

  Visibility = depth > 0 & inside the image & (visibility="ray") no collision geom on the camera ray
  closer than the point minus `tol` metres; `geomgroup` (6 flags) and `ray_geoms` (geom names or ids)
  restrict the geoms the rays are cast against.
  """
  return CommandToFlow(model, points, camera, width, height, spec, visibility_mode=visibility, tol=tol,
                       geomgroup=geomgroup, ray_geoms=ray_geoms)


def command_flow(command_to_flow: CommandToFlow, state0, commands) -> ActionFlow:
  """The validated `ActionFlow` (T+1 frames) of one candidate commands[T, width]."""
  commands = check_commands(commands, command_to_flow.spec, batched=False)
  tracks, visible, _ = command_to_flow(state0, commands[None])
  return ActionFlow.create(np.asarray(tracks[0]), np.asarray(visible[0]), np.asarray(command_to_flow.points.category),
                           width=command_to_flow.width, height=command_to_flow.height, name="command_flow")


def make_states_to_flow(model: mujoco.MjModel, points: SurfacePoints, camera: int | str, width: int, height: int,
                        *, visibility: str = "ray", tol: float = 0.012, geomgroup: Sequence[int] | None = None,
                        ray_geoms: Sequence[int | str] | None = None, jit: bool = True) -> Callable:
  """The geometry-aware route on MJX for states: qpos[T, nq] -> (tracks[T, N, 2], visible[T, N]).

  Per frame `mjx.kinematics` (+ `camlight`, so body-mounted cameras follow), `kinematic.points_world`,
  and `visibility.ray_visible`; then `kinematic.flow_arrays` projects all T frames and applies depth > 0
  & inside the image & the ray test. With jit=True: `jax.jit(jax.vmap(...))` over a leading candidate
  axis, qpos[B, T, nq]: B*T frames and N points are vmapped (no Python loops), one batch of rays.
  """
  if visibility not in ("ray", "none"):
    raise ValueError(f"visibility: expected 'ray' or 'none', got {visibility!r}")
  if not isinstance(points, SurfacePoints):
    raise ValueError(f"points: expected SurfacePoints, got {type(points).__name__}")
  cam = camera_lib.camera_id(model, camera)
  K = jnp.asarray(camera_lib.intrinsics_from_mujoco(model, cam, width, height), jnp.float32)
  mjx_model = mjx.put_model(model)
  template = mjx.make_data(mjx_model)
  ray_model, group = _ray_model(model, mjx_model, geomgroup, ray_geoms) if visibility == "ray" else (None, ())

  def frame(qpos):
    data = mjx.kinematics(mjx_model, template.replace(qpos=qpos.astype(template.qpos.dtype)))
    data = mjx.camlight(mjx_model, mjx.com_pos(mjx_model, data))  # camlight reads the subtree centres
    world = kinematic.points_world(data.xpos, data.xmat, points)
    cam_pos = data.cam_xpos[cam]
    T_CW = camera_lib.extrinsics_from_pose_jnp(cam_pos, data.cam_xmat[cam])
    seen = (visibility_lib.ray_visible(ray_model, data, cam_pos, world, valid=points.valid, tol=tol, geomgroup=group)
            if visibility == "ray" else points.valid)
    return world, T_CW, seen

  def states_to_flow(qpos):
    with jax.default_matmul_precision("highest"):  # TF32 dots on GPU cost ~0.2 px at 480p and 2 m
      world, T_CW, seen = jax.vmap(frame)(qpos)
      uv, visible = kinematic.flow_arrays(K, T_CW, world, points.valid, width=width, height=height, ray_visible=seen)
    return uv.astype(jnp.float32), visible

  return jax.jit(jax.vmap(states_to_flow)) if jit else states_to_flow


def _ray_model(model, mjx_model, geomgroup, ray_geoms):
  """A copy of the MJX model whose group 0 holds exactly the geoms rays are cast against, and its mask.

  The ray cast selects geoms with a static group mask, so moving the rest to group 1 drops them from
  the traced computation altogether (every geom costs every ray) instead of masking them afterwards.
  """
  keep = np.ones(model.ngeom, bool)
  if geomgroup is not None and len(geomgroup):
    flags = np.asarray(geomgroup, bool)
    if flags.shape != (6,):
      raise ValueError(f"geomgroup: expected 6 flags (mjNGROUP), got shape {flags.shape}")
    keep &= flags[np.clip(model.geom_group, 0, 5)]
  if ray_geoms is not None:
    ids = []
    for g in ray_geoms:
      gid = int(g) if isinstance(g, (int, np.integer)) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
      if not 0 <= gid < model.ngeom:
        raise ValueError(f"ray_geoms: expected geom names or ids of the model (ngeom {model.ngeom}), got {g!r}")
      ids.append(gid)
    keep &= np.isin(np.arange(model.ngeom), ids)
  ray_model = mjx_model.replace(geom_group=np.where(keep, 0, 1).astype(np.asarray(mjx_model.geom_group).dtype))
  return ray_model, (1, 0, 0, 0, 0, 0)
