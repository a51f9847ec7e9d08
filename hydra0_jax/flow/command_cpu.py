"""The MuJoCo C API twin of `flow/command.py`'s MJX rollout (paper §2.1 deployment), for tests and CPU use.

The same control laws written against the C API instead of MJX: differential IK with `mj_jacSite` and
scipy's rotations for arms, `mju_*` quaternions for mocap effectors, `mj_step` for the physics; the
command layout and the frame timing are those of `flow/command_spec.CommandSpec`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hydra0_jax.flow.command_spec import CommandSpec, check_commands


def rollout_cpu(model: mujoco.MjModel, data0: mujoco.MjData, commands, spec: CommandSpec, *,
                mocap_out: list | None = None) -> np.ndarray:
  """The MuJoCo C API twin of `rollout` (same control law; `mj_jacSite`, `mju_mulQuat`, `mj_step`): qpos[T+1, nq].

  `mocap_out`, a list, receives the (mocap_pos, mocap_quat) of every physics step (mocap effectors)."""
  commands = check_commands(commands, spec, batched=False)
  data = mujoco.MjData(model)
  mujoco.mj_copyData(data, model, data0)
  out = np.empty((commands.shape[0] + 1, model.nq))
  ref_pos = ref_mat = offset = None
  if spec.mode == "ee_delta":
    mujoco.mj_kinematics(model, data)
    ref_pos, ref_mat = data.site_xpos[spec.site_id].copy(), data.site_xmat[spec.site_id].reshape(3, 3).copy()
  if spec.driver == "mocap":
    inverse, offset = np.zeros(4), np.zeros(3)
    mujoco.mju_negQuat(inverse, data.mocap_quat[spec.mocap_id])
    mujoco.mju_rotVecQuat(offset, ref_pos - data.mocap_pos[spec.mocap_id], inverse)
  for t, command in enumerate(commands.astype(np.float64)):
    out[t] = data.qpos
    if spec.driver == "mocap":
      ref_pos = _mocap_frame_cpu(model, data, command, ref_pos, offset, spec, mocap_out)
      continue
    if spec.mode == "joint":
      data.ctrl[:] = command
    else:
      ref_pos, ref_mat = _ee_control_cpu(model, data, command, ref_pos, ref_mat, spec)
    for _ in range(spec.substeps):
      mujoco.mj_step(model, data)
  out[-1] = data.qpos
  return out


def _mocap_frame_cpu(model, data, command, ref_pos, offset, spec: CommandSpec, mocap_out):
  """One frame of a mocap effector through the C API (mju_* quaternions): returns the reference position."""
  i = spec.mocap_id
  p_from, q_from = data.mocap_pos[i].copy(), data.mocap_quat[i].copy()
  ref_pos = ref_pos + command[:3]
  w = command[3:6] if spec.rotation else np.zeros(3)
  angle = float(np.linalg.norm(w))
  axis = w / angle if angle > 0 else np.array([1.0, 0.0, 0.0])

  def turned(s):
    dq, q = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(dq, axis, s * angle)
    mujoco.mju_mulQuat(q, dq, q_from)
    return q

  p_site = np.zeros(3)
  mujoco.mju_rotVecQuat(p_site, offset, turned(1.0))
  p_to = ref_pos - p_site
  if spec.gripper_actuator >= 0:
    data.ctrl[spec.gripper_actuator] = command[-1]
  for k in range(spec.substeps):
    s = (k + 1.0) / spec.substeps
    data.mocap_pos[i], data.mocap_quat[i] = p_from + s * (p_to - p_from), turned(s)
    if mocap_out is not None:
      mocap_out.append((data.mocap_pos.copy(), data.mocap_quat.copy()))
    mujoco.mj_step(model, data)
  return ref_pos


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
