"""Link transforms and the kinematic projection of surface points (paper §2.1, Eq. kinematic_projection).

`x_{n,t} = pi(K [I|0] T_CW T_l(n)(q_t) X_n)`: body poses `T_l(q_t)` come from forward kinematics of
recorded or rolled-out states q_t, either batched through MJX (`body_poses_mjx`: jit-able, for the
accelerator and for the controller-and-physics rollout in flow/command.py) or through the C API on the
host (`body_poses_cpu`: MJX is slow on CPU). `points_world` applies them to `SurfacePoints`, and
`flow_arrays` projects and applies the visibility rule of appendix "Action Flow Construction Details"
(depth > 0, inside the image, depth-buffer agreement within 1.2 cm in a 3x3 window, optionally ray
visibility). `recorded_flow` is the recorded-data path end to end.

Batching over leading axes: `batching="vmap"` (the default on accelerators) or `"map"` (`lax.map`, the
default on CPU). On XLA:CPU (jax 0.10.2, mujoco 4.0.1) vmapping `mjx.kinematics` makes the compiler fuse
the kinematic chain into a few enormous loop kernels (one of 20 MB of LLVM IR): kinematics + camlight over
3 configurations of the arm scene took 520 s to compile, against ~4 s for the unbatched function that
`lax.map` compiles once. The vmap default on accelerators is the usual MJX practice, not measured here.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import visibility
from hydra0_jax.flow.surface import SurfacePoints
from hydra0_jax.flow.states import check_qpos, iter_states
from hydra0_jax.flow.tracks import ActionFlow, inside_image


def _resolve_batching(batching: str | None) -> str:
  if batching is None:
    return "map" if jax.default_backend() == "cpu" else "vmap"
  if batching not in ("vmap", "map"):
    raise ValueError(f"batching: expected 'vmap', 'map' or None, got {batching!r}")
  return batching


def _over_leading(fn, batching: str | None, qpos, *per_frame):
  """Applies fn(q[nq], *frame_args) over all leading axes of qpos[..., nq] (per_frame share them)."""
  lead = qpos.shape[:-1]

  def flatten(x, trailing: int):  # [*lead, *rest] -> [prod(lead), *rest]; per-frame args broadcast first
    if x is None:
      return None
    x = jnp.broadcast_to(x, lead + x.shape[-trailing:])
    return x.reshape((-1,) + x.shape[len(lead):])

  args = (flatten(qpos, 1),) + tuple(flatten(x, 2) for x in per_frame)  # mocap arrays are [..., nmocap, k]
  if _resolve_batching(batching) == "vmap":
    out = jax.vmap(fn)(*args)
  else:
    out = jax.lax.map(lambda a: fn(*a), args)
  return jax.tree.map(lambda x: x.reshape(lead + x.shape[1:]), out)


def _forward_mjx(mjx_model: mjx.Model, base: mjx.Data, q, mocap_pos, mocap_quat, *, cameras: bool) -> mjx.Data:
  data = base.replace(qpos=q.astype(base.qpos.dtype))
  if mocap_pos is not None:
    data = data.replace(mocap_pos=mocap_pos.astype(base.mocap_pos.dtype))
  if mocap_quat is not None:
    data = data.replace(mocap_quat=mocap_quat.astype(base.mocap_quat.dtype))
  data = mjx.kinematics(mjx_model, data)
  if cameras:
    # `kinematics` leaves cam_xpos/cam_xmat at zero; camlight needs the subtree centres of com_pos.
    data = mjx.camlight(mjx_model, mjx.com_pos(mjx_model, data))
  return data


def body_poses_mjx(mjx_model: mjx.Model, qpos, mocap_pos=None, mocap_quat=None, *, batching: str | None = None):
  """(xpos[..., nbody, 3], xmat[..., nbody, 3, 3]) of qpos[..., nq] by `mjx.kinematics`; jit-able.

  mocap_pos[..., nmocap, 3] / mocap_quat[..., nmocap, 4] broadcast against qpos's leading axes.
  """
  qpos = jnp.asarray(qpos)
  base = mjx.make_data(mjx_model)

  def one(q, mp, mq):
    data = _forward_mjx(mjx_model, base, q, mp, mq, cameras=False)
    return data.xpos, data.xmat

  return _over_leading(one, batching, qpos, mocap_pos, mocap_quat)


def _mjx_camera_index(mjx_model: mjx.Model, camera) -> int:
  if isinstance(camera, (int, np.integer)):
    if not 0 <= int(camera) < mjx_model.ncam:
      raise ValueError(f"camera_id: expected an id in [0, {mjx_model.ncam}), got {camera}")
    return int(camera)
  cid = mjx.name2id(mjx_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  if cid is None or cid < 0:
    raise ValueError(f"camera_id: expected a camera name of the model, got {camera!r}")
  return int(cid)


def camera_poses_mjx(mjx_model: mjx.Model, qpos, camera_id, mocap_pos=None, mocap_quat=None, *,
                     batching: str | None = None):
  """T_CW[..., 4, 4] (OpenCV) of a camera, body-mounted or fixed, for qpos[..., nq]; jit-able."""
  cid = _mjx_camera_index(mjx_model, camera_id)
  qpos = jnp.asarray(qpos)
  base = mjx.make_data(mjx_model)

  def one(q, mp, mq):
    data = _forward_mjx(mjx_model, base, q, mp, mq, cameras=True)
    return camera_lib.extrinsics_from_pose_jnp(data.cam_xpos[cid], data.cam_xmat[cid])

  return _over_leading(one, batching, qpos, mocap_pos, mocap_quat)


def body_poses_cpu(model: mujoco.MjModel, qpos, mocap_pos=None, mocap_quat=None):
  """(xpos[T, nbody, 3], xmat[T, nbody, 3, 3]) float64 by `mujoco.mj_kinematics`, frame by frame."""
  qpos = check_qpos(model, qpos)
  xpos = np.empty((qpos.shape[0], model.nbody, 3))
  xmat = np.empty((qpos.shape[0], model.nbody, 3, 3))
  for t, data in iter_states(model, qpos, mocap_pos, mocap_quat, cameras=False):
    xpos[t], xmat[t] = data.xpos, data.xmat.reshape(-1, 3, 3)
  return xpos, xmat


def camera_poses_cpu(model: mujoco.MjModel, qpos, camera, mocap_pos=None, mocap_quat=None) -> np.ndarray:
  """T_CW[T, 4, 4] through the C API (`camera.extrinsics_sequence`)."""
  qpos = check_qpos(model, qpos)
  return camera_lib.extrinsics_sequence(model, camera, qpos, mocap_pos, mocap_quat)


def points_world(xpos, xmat, points: SurfacePoints):
  """World positions [..., N, 3] = xpos[body] + xmat[body] @ local (padding slots land on the world origin)."""
  xpos, xmat = jnp.asarray(xpos), jnp.asarray(xmat)
  body = points.body_id
  position = jnp.take(xpos, body, axis=-2)
  rotation = jnp.take(xmat, body, axis=-3)
  return position + jnp.einsum("...nij,nj->...ni", rotation, points.local.astype(rotation.dtype),
                               precision=jax.lax.Precision.HIGHEST)


def flow_arrays(K, T_CW, world_points, valid, *, width: int, height: int, depth_buffer=None,
                tol: float = 0.012, window: int = 3, ray_visible=None):
  """Eq. (kinematic_projection) + visibility: (uv[T, N, 2], visible[T, N]); pure jnp, jit-able.

  K[3, 3] or [T, 3, 3]; T_CW[4, 4] (fixed camera) or [T, 4, 4]; world_points[T, N, 3]; valid[N]
  (False = padding); depth_buffer[T, H, W] and ray_visible[T, N] optional extra tests.
  """
  K, T_CW, world_points = jnp.asarray(K), jnp.asarray(T_CW), jnp.asarray(world_points)
  K = K[:, None] if K.ndim == 3 else K
  T_CW = T_CW[:, None] if T_CW.ndim == 3 else T_CW
  uv, depth = camera_lib.project(K, T_CW, world_points)
  visible = (depth > 0) & inside_image(uv, width, height) & jnp.asarray(valid, bool)
  if depth_buffer is not None:
    visible &= visibility.depth_test(uv, depth, depth_buffer, tol=tol, window=window)
  if ray_visible is not None:
    visible &= jnp.asarray(ray_visible, bool)
  return uv, visible


_flow_arrays_jit = jax.jit(flow_arrays, static_argnames=("width", "height", "window"))


def _check_shape(name: str, arr, expected: Sequence[int | None], text: str) -> np.ndarray:
  arr = np.asarray(arr)
  if arr.ndim != len(expected) or any(e is not None and s != e for s, e in zip(arr.shape, expected)):
    raise ValueError(f"{name}: expected shape {text}, got {arr.shape}")
  return arr


def kinematic_flow(K, T_CW, world_points, category, *, width: int, height: int, depth_buffer=None,
                   tol: float = 0.012, window: int = 3, ray_visible=None) -> ActionFlow:
  """ActionFlow of world_points[T, N, 3] (category[N]) in the camera; validates, then `flow_arrays`."""
  world_points = _check_shape("world_points", world_points, (None, None, 3), "[T, N, 3]")
  frames, count = world_points.shape[:2]
  bad = ~np.isfinite(world_points)
  if bad.any():
    t, n, _ = np.argwhere(bad)[0]
    raise ValueError(f"world_points: expected finite values, got {world_points[t, n]} at frame {t}, point {n}")
  category = _check_shape("category", category, (count,), f"[N] = ({count},)")
  camera_lib.check_camera(K, T_CW, frames=frames)
  if np.ndim(K) == 3 and np.shape(K)[0] != frames:
    raise ValueError(f"K: expected [3, 3] or [T={frames}, 3, 3], got {np.shape(K)}")
  if depth_buffer is not None:
    expected = (frames, height, width)
    depth_buffer = _check_shape("depth_buffer", depth_buffer, expected, f"[T, H, W] = {expected}")
  if ray_visible is not None:
    ray_visible = _check_shape("ray_visible", ray_visible, (frames, count), f"[T, N] = {(frames, count)}")
  uv, visible = _flow_arrays_jit(np.asarray(K, np.float32), np.asarray(T_CW, np.float32),
                                 world_points.astype(np.float32), category >= 0, width=int(width),
                                 height=int(height), depth_buffer=depth_buffer, tol=tol, window=int(window),
                                 ray_visible=ray_visible)
  return ActionFlow.create(np.asarray(uv), np.asarray(visible), category.astype(np.int8), width=width, height=height)


@functools.partial(jax.jit, static_argnames=("camera_index", "with_rays", "geomgroup", "batching"))
def _recorded_mjx(mjx_model, qpos, mocap_pos, mocap_quat, points: SurfacePoints, tol, *, camera_index: int,
                  with_rays: bool, geomgroup: tuple, batching: str | None):
  """Per frame: MJX forward kinematics, world points, T_CW and (optionally) ray visibility."""
  base = mjx.make_data(mjx_model)

  def one(q, mp, mq):
    data = _forward_mjx(mjx_model, base, q, mp, mq, cameras=True)
    world = points_world(data.xpos, data.xmat, points)
    cam_pos, cam_mat = data.cam_xpos[camera_index], data.cam_xmat[camera_index]
    if with_rays:
      seen = visibility.ray_visible(mjx_model, data, cam_pos, world, valid=points.valid, tol=tol, geomgroup=geomgroup)
    else:
      seen = points.valid
    return world, camera_lib.extrinsics_from_pose_jnp(cam_pos, cam_mat), seen

  return _over_leading(one, batching, qpos, mocap_pos, mocap_quat)


def recorded_flow(model: mujoco.MjModel, qpos, points: SurfacePoints, camera, width: int, height: int, *,
                  backend: str = "cpu", depth: str | None = "render", mocap_pos=None, mocap_quat=None,
                  tol: float = 0.012, window: int = 3, geomgroup: Sequence[int] = (),
                  mjx_model: mjx.Model | None = None, batching: str | None = None,
                  depth_buffer=None) -> ActionFlow:
  """The recorded-data path: states qpos[T, nq] -> body poses -> world points -> per-frame T_CW (cameras
  on bodies follow them) -> projection -> visibility, as an ActionFlow of `points`' N tracks.

  backend: "cpu" (C API) or "mjx" (jit-compiled MJX; pass `mjx_model` to reuse one). depth: "render"
  (a `mujoco.Renderer` depth buffer per frame, the paper's test), "ray" (ray casts camera -> point,
  `mj_multiRay` on "cpu", MJX on "mjx"), or None (depth > 0 and inside the image only).
  depth_buffer: for depth="render", the z-depth frames [T, H, W] (metres) when they are already rendered
  (the corpus generator renders them for its depth stream); rendered here when None.
  """
  if backend not in ("cpu", "mjx"):
    raise ValueError(f"backend: expected 'cpu' or 'mjx', got {backend!r}")
  if depth not in ("render", "ray", None):
    raise ValueError(f"depth: expected 'render', 'ray' or None, got {depth!r}")
  if not isinstance(points, SurfacePoints):
    raise ValueError(f"points: expected SurfacePoints, got {type(points).__name__}")
  cid = camera_lib.camera_id(model, camera)
  qpos = check_qpos(model, qpos)
  K = camera_lib.intrinsics_from_mujoco(model, cid, width, height)
  ray_seen = None
  if backend == "mjx":
    mjx_model = mjx.put_model(model) if mjx_model is None else mjx_model
    world, T_CW, seen = _recorded_mjx(mjx_model, qpos, mocap_pos, mocap_quat, points, tol, camera_index=cid,
                                      with_rays=depth == "ray", geomgroup=tuple(geomgroup), batching=batching)
    world, T_CW = np.asarray(world, np.float64), np.asarray(T_CW, np.float64)
    ray_seen = np.asarray(seen) if depth == "ray" else None
  else:
    xpos, xmat = body_poses_cpu(model, qpos, mocap_pos, mocap_quat)
    world = np.asarray(points_world(xpos, xmat, points), np.float64)
    T_CW = camera_poses_cpu(model, qpos, cid, mocap_pos, mocap_quat)
    if depth == "ray":
      ray_seen = _ray_visible_cpu_frames(model, qpos, mocap_pos, mocap_quat, T_CW, world, points, tol, geomgroup)
  if depth != "render":
    depth_buffer = None
  elif depth_buffer is None:
    depth_buffer = visibility.render_depth(model, qpos, cid, width, height, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
  elif np.shape(depth_buffer) != (qpos.shape[0], height, width):
    raise ValueError(f"depth_buffer: expected shape {(qpos.shape[0], height, width)} (frames, height, width), "
                     f"got {np.shape(depth_buffer)}")
  return kinematic_flow(K, T_CW, world, np.asarray(points.category), width=width, height=height,
                        depth_buffer=depth_buffer, tol=tol, window=window, ray_visible=ray_seen)


def _ray_visible_cpu_frames(model, qpos, mocap_pos, mocap_quat, T_CW, world, points, tol, geomgroup):
  valid = np.asarray(points.valid)
  seen = np.zeros(world.shape[:2], bool)
  for t, data in iter_states(model, qpos, mocap_pos, mocap_quat, cameras=False):
    cam_pos = -T_CW[t, :3, :3].T @ T_CW[t, :3, 3]  # camera centre from the extrinsics
    seen[t] = visibility.ray_visible_cpu(model, data, cam_pos, world[t], valid=valid, tol=tol, geomgroup=geomgroup)
  return seen
