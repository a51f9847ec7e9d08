"""Pinhole cameras: intrinsics, world -> pixel projection (paper Eq. kinematic_projection), MuJoCo import.

Conventions (architecture.md §3): intrinsics `K` with f = (H/2) / tan(fovy/2) and principal point (W/2, H/2)
unless calibrated; extrinsics `T_CW` map world to camera in the OpenCV frame (x right, y down, z
forward). MuJoCo cameras look along -z with y up, so `R_WC(opencv) = cam_xmat @ diag(1, -1, -1)`.
Pixels are continuous `(u, v)` with the origin at the image's top-left corner.

`project` is pure jnp and jits; the MuJoCo helpers run on the host (numpy) or, for MJX data, in jnp.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hydra0_jax.flow.states import iter_states

# Geometry runs its float32 contractions at full precision: GPUs default to TF32 for float32 dots, whose
# 10-bit mantissa puts points metres away ~0.2 px off at 480p.
HIGHEST = jax.lax.Precision.HIGHEST

# MuJoCo camera frame (x right, y up, looking along -z) -> OpenCV camera frame (x right, y down, z forward).
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
  """K for a vertical field of view in degrees (MuJoCo's `fovy`), principal point at the image centre."""
  if not 0.0 < fovy_deg < 180.0:
    raise ValueError(f"intrinsics_from_fovy: fovy expected in (0, 180) degrees, got {fovy_deg}")
  f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
  return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def intrinsics_from_calibration(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
  """K from calibrated focal lengths and principal point, all in pixels of the target resolution."""
  for name, value in (("fx", fx), ("fy", fy)):
    if not np.isfinite(value) or value <= 0:
      raise ValueError(f"intrinsics_from_calibration: {name} expected > 0 pixels, got {value}")
  return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def scale_intrinsics(K, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
  """Rescales K from a (W, H) image to another (W', H') of the same field of view (corner origin)."""
  sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
  return np.diag([sx, sy, 1.0]) @ np.asarray(K, np.float64)


def camera_id(model: mujoco.MjModel, camera: int | str) -> int:
  """Resolves a camera name or id; the error lists the cameras the model has."""
  names = camera_names(model)
  if isinstance(camera, (int, np.integer)):
    if not 0 <= int(camera) < model.ncam:
      raise ValueError(f"camera: expected an id in [0, {model.ncam}) or one of {names}, got {camera}")
    return int(camera)
  cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  if cid < 0:
    raise ValueError(f"camera: expected one of the model's cameras {names}, got {camera!r}")
  return cid


def intrinsics_from_mujoco(model: mujoco.MjModel, camera: int | str, width: int, height: int) -> np.ndarray:
  """K of a MuJoCo camera rendered at width x height.

  With `sensorsize` set (the focal/sensorsize/principal attributes), MuJoCo's renderer builds the
  frustum from them (`getFrustum`): the horizontal extent at unit depth is [(p_x - s_x/2)/f_x,
  (p_x + s_x/2)/f_x] and the vertical (y up) one [-(s_y/2 + p_y)/f_y, (s_y/2 - p_y)/f_y], whatever the
  render resolution: a positive p_x or p_y moves the principal point left or up the image (checked
  against rendered segmentation centroids in tests/flow/test_camera.py). Otherwise f = (H/2)/tan(fovy/2).
  """
  cid = camera_id(model, camera)
  if int(model.cam_projection[cid]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
    raise ValueError(f"camera {camera!r}: expected a perspective projection, got orthographic")
  sensor = np.asarray(model.cam_sensorsize[cid], np.float64)
  if sensor[0] > 0 and sensor[1] > 0:
    f_x, f_y, p_x, p_y = np.asarray(model.cam_intrinsic[cid], np.float64)
    fx, fy = f_x / sensor[0] * width, f_y / sensor[1] * height
    cx = width / 2.0 - p_x / sensor[0] * width
    cy = height / 2.0 - p_y / sensor[1] * height
    return intrinsics_from_calibration(fx, fy, cx, cy)
  return intrinsics_from_fovy(float(model.cam_fovy[cid]), width, height)


def extrinsics_from_pose(cam_xpos, cam_xmat) -> np.ndarray:
  """T_CW (OpenCV) from a MuJoCo camera's world position [3] and orientation [3,3] or [9]."""
  R_wc = np.asarray(cam_xmat, np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
  c = np.asarray(cam_xpos, np.float64).reshape(3)
  T = np.eye(4)
  T[:3, :3] = R_wc.T
  T[:3, 3] = -R_wc.T @ c
  return T


def extrinsics_from_pose_jnp(cam_xpos, cam_xmat):
  """jnp twin of `extrinsics_from_pose` for MJX data: cam_xpos[..., 3], cam_xmat[..., 3, 3]."""
  # diag(1, -1, -1) as an exact column sign flip (a matmul could run at TF32 on a GPU).
  R_wc = cam_xmat * jnp.asarray([1.0, -1.0, -1.0], cam_xmat.dtype)  # cam_xmat [..., 3, 3]
  R_cw = jnp.swapaxes(R_wc, -1, -2)
  t = -jnp.einsum("...ij,...j->...i", R_cw, cam_xpos, precision=HIGHEST)
  top = jnp.concatenate([R_cw, t[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def from_mujoco(model: mujoco.MjModel, data: mujoco.MjData, camera: int | str, width: int, height: int):
  """(K[3,3], T_CW[4,4]) of a MuJoCo camera in the state `data` (body-mounted cameras follow `data`).

  `data.cam_xpos/cam_xmat` must be current (after `mj_forward`, or `mj_kinematics` + `mj_camlight`).
  """
  cid = camera_id(model, camera)
  return intrinsics_from_mujoco(model, cid, width, height), extrinsics_from_pose(data.cam_xpos[cid], data.cam_xmat[cid])


def extrinsics_sequence(model: mujoco.MjModel, camera: int | str, qpos, mocap_pos=None, mocap_quat=None) -> np.ndarray:
  """Per-frame T_CW[T,4,4] for recorded states qpos[T, nq] (and mocap poses), through the C API."""
  cid = camera_id(model, camera)
  return np.stack([extrinsics_from_pose(data.cam_xpos[cid], data.cam_xmat[cid])
                   for _, data in iter_states(model, qpos, mocap_pos, mocap_quat)])


def project(K, T_CW, points_world):
  """Eq. (kinematic_projection): `x = pi(K [I|0] T_CW X)`. Returns (uv[..., 2], depth[...]).

  K [3,3] and T_CW [4,4] may carry leading batch axes that broadcast against points_world[..., 3]
  (e.g. T_CW[T,1,4,4] against points[T,N,3] after `[..., None, :, :]`). Depth is camera z in metres;
  points with depth <= 0 get uv from a clamped depth, and callers must mask them with `depth > 0`.
  """
  K = jnp.asarray(K)
  T_CW = jnp.asarray(T_CW)
  points_world = jnp.asarray(points_world)
  dtype = jnp.result_type(points_world.dtype, jnp.float32)
  R, t = T_CW[..., :3, :3].astype(dtype), T_CW[..., :3, 3].astype(dtype)
  p_cam = jnp.einsum("...ij,...j->...i", R, points_world.astype(dtype), precision=HIGHEST) + t
  depth = p_cam[..., 2]
  safe = jnp.where(jnp.abs(depth) > 1e-9, depth, 1e-9)
  K = K.astype(dtype)
  u = K[..., 0, 0] * p_cam[..., 0] / safe + K[..., 0, 1] * p_cam[..., 1] / safe + K[..., 0, 2]
  v = K[..., 1, 1] * p_cam[..., 1] / safe + K[..., 1, 2]
  return jnp.stack([u, v], axis=-1), depth


def unproject(K, T_CW, uv, depth):
  """Inverse of `project`: pixels uv[..., 2] with camera z-depth [...] -> world points [..., 3]."""
  K = jnp.asarray(K)
  T_CW = jnp.asarray(T_CW)
  uv, depth = jnp.asarray(uv), jnp.asarray(depth)
  fx, fy, cx, cy, skew = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
  y = (uv[..., 1] - cy) / fy
  x = (uv[..., 0] - cx - skew * y) / fx
  p_cam = jnp.stack([x * depth, y * depth, depth], axis=-1)
  R, t = T_CW[..., :3, :3], T_CW[..., :3, 3]
  return jnp.einsum("...ji,...j->...i", R, p_cam - t, precision=HIGHEST)


def check_camera(K, T_CW, *, name: str = "camera", frames: int | None = None) -> None:
  """Host-side validation of K[3,3] and T_CW[4,4] or [T,4,4]."""
  K, T_CW = np.asarray(K), np.asarray(T_CW)
  if K.shape[-2:] != (3, 3):
    raise ValueError(f"{name}.K: expected shape [3, 3] (or [T, 3, 3]), got {K.shape}")
  if T_CW.shape[-2:] != (4, 4) or T_CW.ndim not in (2, 3):
    raise ValueError(f"{name}.T_CW: expected shape [4, 4] or [T, 4, 4], got {T_CW.shape}")
  if frames is not None and T_CW.ndim == 3 and T_CW.shape[0] != frames:
    raise ValueError(f"{name}.T_CW: expected {frames} per-frame poses, got {T_CW.shape[0]}")
  for field, arr in (("K", K), ("T_CW", T_CW)):
    if not np.isfinite(arr).all():
      raise ValueError(f"{name}.{field}: expected finite values, got {arr[~np.isfinite(arr)][:3]}")
  R = T_CW[..., :3, :3]
  err = np.abs(np.einsum("...ji,...jk->...ik", R, R) - np.eye(3)).max()
  if err > 1e-4:
    raise ValueError(f"{name}.T_CW: expected a rotation block with R^T R = I, got max deviation {err:.2e}")


def camera_names(model: mujoco.MjModel) -> Sequence[str]:
  return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"#{i}" for i in range(model.ncam)]
