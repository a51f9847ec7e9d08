"""Deployment action flow from a candidate command (paper §2.1, "Constructing and Sampling Action Flow").

At deployment the paper obtains the flow "by executing the candidate command through the robot
controller and physics simulation" (Isaac Lab there, MJX here; docs/architecture.md §1.1). A command is either
absolute joint position targets for the position actuators (`mode="joint"`, width nu) or per-frame
end-effector deltas (`mode="ee_delta"`, translation [3] (+ axis-angle rotation [3]) + gripper target [1]),
executed by a damped-least-squares differential-IK controller on an arm, or, on a floating effector welded
to a mocap body (a handheld gripper), by moving the mocap pose (flow/command_spec.py resolves which). The
rollout is a `lax.scan` over video frames; command t acts for the `substeps` physics steps of frames
t -> t+1, so the state (and the flow) at frame t depends only on commands[:t]. The resulting states go
through the geometry-aware route of Eq. (kinematic_projection): link transforms move surface points, the
camera projects them, and visibility is depth > 0, inside the image and an unoccluded camera ray.

`make_command_to_flow` compiles ONE `jax.jit` over a `vmap` over candidates: commands[B, T, width] ->
tracks[B, T+1, N, 2], visible[B, T+1, N], qpos[B, T+1, nq]. `rollout_cpu` (flow/command_cpu.py) is the
MuJoCo C API twin of `rollout` (same control laws) for tests and CPU use.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import kinematic
from hydra0_jax.flow import visibility as visibility_lib
from hydra0_jax.flow.command_cpu import rollout_cpu  # noqa: F401 (re-exported: the C API twin of `rollout`)
from hydra0_jax.flow.command_spec import MODES, CommandSpec, check_commands, mjx_unsupported  # noqa: F401 (re-exported)
from hydra0_jax.flow.surface import SurfacePoints
from hydra0_jax.flow.tracks import ActionFlow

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
  step = lambda _, d: mjx.step(mjx_model, d)  # noqa: E731
  if spec.driver == "mocap":
    offset = _site_in_mocap(kin0, mjx_data0, spec)

  def frame(carry, command):
    data, ref_pos, ref_mat = carry
    if spec.driver == "mocap":
      ref_pos, substep = _mocap_control(data, command.astype(dtype), ref_pos, offset, spec)
      stepped = jax.lax.fori_loop(0, spec.substeps, lambda k, d: mjx.step(mjx_model, substep(k, d)), data)
      return (stepped, ref_pos, ref_mat), data.qpos
    if spec.mode == "joint":
      ctrl = command.astype(data.ctrl.dtype)
    else:
      ctrl, ref_pos, ref_mat = _ee_control(mjx_model, data, command.astype(dtype), ref_pos, ref_mat, spec)
    stepped = jax.lax.fori_loop(0, spec.substeps, step, data.replace(ctrl=ctrl))
    return (stepped, ref_pos, ref_mat), data.qpos

  (last, _, _), qpos = jax.lax.scan(frame, (mjx_data0, *ref0), commands)
  return jnp.concatenate([qpos, last.qpos[None]], axis=0)


# ----------------------------------------------------------------------------- mocap effectors (jnp)
# A floating effector (a free body welded to a mocap target, as the built-in corpus' handheld gripper)
# has no actuator to servo: an ee_delta moves the mocap pose that puts the site at the commanded pose,
# the weld drags the body after it, and the gripper column is the finger actuator's target. The pose
# moves linearly over the frame's substeps, as the corpus was recorded (data/synth/tasks.py `simulate`).

def _quat_mul(a, b):
  w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
  return jnp.concatenate([(w1 * w2 - v1 @ v2)[None], w1 * v2 + w2 * v1 + jnp.cross(v1, v2)])


def _quat_exp(w):
  """The unit quaternion of the axis-angle vector w (rotation |w| about w / |w|), exact as |w| -> 0."""
  theta2 = w @ w
  small = theta2 < 1e-12
  theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
  half_sinc = jnp.where(small, 0.5 - theta2 / 48.0, jnp.sin(0.5 * theta) / theta)
  return jnp.concatenate([jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(0.5 * theta))[None], half_sinc * w])


def _quat_rotate(q, v):
  q = q / jnp.linalg.norm(q)
  u, w = q[1:], q[0]
  return v + 2.0 * jnp.cross(u, jnp.cross(u, v) + w * v)


def _site_in_mocap(kin0, data0, spec: CommandSpec):
  """The site's position in the mocap frame at the first state: the deltas then start where the robot is
  (a zero command keeps the recorded mocap pose), whatever the weld's residual offset."""
  q0 = data0.mocap_quat[spec.mocap_id]
  inverse = q0 * jnp.asarray([1.0, -1.0, -1.0, -1.0], q0.dtype)
  return _quat_rotate(inverse, kin0.site_xpos[spec.site_id] - data0.mocap_pos[spec.mocap_id])


def _mocap_control(data, command, ref_pos, offset, spec: CommandSpec):
  """(new reference site position, substep(k, data) -> data with the k-th substep's mocap pose and ctrl)."""
  i = spec.mocap_id
  p_from, q_from = data.mocap_pos[i], data.mocap_quat[i]
  ref_pos = ref_pos + command[:3]
  w = command[3:6] if spec.rotation else jnp.zeros(3, command.dtype)  # world-frame rotation about the site
  p_to = ref_pos - _quat_rotate(_quat_mul(_quat_exp(w), q_from), offset)
  ctrl = data.ctrl if spec.gripper_actuator < 0 else data.ctrl.at[spec.gripper_actuator].set(command[-1])

  def substep(k, d):
    s = (k + 1.0) / spec.substeps
    pos = d.mocap_pos.at[i].set(p_from + s * (p_to - p_from))
    quat = d.mocap_quat.at[i].set(_quat_mul(_quat_exp(s * w), q_from))
    return d.replace(mocap_pos=pos, mocap_quat=quat, ctrl=ctrl)

  return ref_pos, substep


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
