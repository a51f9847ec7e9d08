"""Visibility of projected points: the depth-buffer test, MuJoCo depth/segmentation renders, ray casts.

Paper §2.1 "Geometry-aware construction" and appendix "Action Flow Construction Details": a projected
point keeps `m_{n,t} = 1` only with positive camera depth, inside the image, and within 1.2 cm of the
rendered depth buffer somewhere in its 3x3 pixel neighbourhood (the neighbourhood avoids false rejection
at silhouettes). `depth_test` is that rule (architecture.md §3 signature), pure jnp.

For deployment without a renderer, `ray_visible` casts a ray from the camera centre to every point with
MJX (`mjx.ray`) and calls the point visible iff nothing is hit closer than `|point - camera| - tol`.
Three MJX caveats are handled here:
  1. `mjx.ray` indexes `mat_rgba[geom_matid]` and crashes on models without materials:
     `prepare_ray_model` appends a dummy material row (matid -1 still means "use geom_rgba").
  2. Zero-area mesh triangles (all three vertices at one point) make MJX's brute-force triangle test
     report a hit at distance 0 for every ray: `degenerate_mesh_faces` finds them and
     `prepare_ray_model` drops them from the ray model's face table. Alternatively cast only against
     clean collision geoms with `geomgroup`. The arm scene needs neither (materials everywhere, one
     clean 8-face mesh, all geoms in group 0), so the default `geomgroup=()` (all groups) is right there.
  3. Cost: every ray is tested against every geom, and meshes triangle by triangle, so one frame costs
     O(N_points x (N_primitives + N_triangles)). Fine for a few hundred tracks on small robots; for
     dense query grids or visual meshes with 10^5 triangles, render depth instead.
A fourth gap found here: `mjx.ray` (mujoco 4.0.1) has no cylinder routine and silently misses cylinders,
which `mujoco.mj_ray` hits; `cast_ray` adds our own ray-cylinder intersection (the arm has three).

`render_depth` / `render_segmentation` go through `mujoco.Renderer` (metric z-depth in metres; geom ids),
and `ray_visible_cpu` is the C-API (`mj_multiRay`) twin of `ray_visible` for the host pipeline.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow.states import iter_states
from hydra0_jax.flow.tracks import inside_image

# Twice the triangle area relative to its longest squared edge below which a face counts as degenerate.
DEGENERATE_REL_AREA = 1e-9


def depth_test(uv, depth, depth_buffer, *, tol: float = 0.012, window: int = 3):
  """visible[..., N]: depth > 0, (u, v) in [0, W) x [0, H), and |depth - buffer| <= tol in the window.

  uv[T, N, 2] pixels, depth[T, N] camera z (metres), depth_buffer[T, H, W]; or uv[N, 2], depth[N] with
  depth_buffer[H, W]. The pixel of (u, v) is (i, j) = (floor(v), floor(u)); neighbours (i + di, j + dj)
  with |di|, |dj| <= window // 2 that fall outside the image are ignored. `window` must be odd (static).
  """
  if not isinstance(window, (int, np.integer)) or window < 1 or window % 2 == 0:
    raise ValueError(f"depth_test: window expected an odd integer >= 1, got {window!r}")
  uv, depth, depth_buffer = jnp.asarray(uv), jnp.asarray(depth), jnp.asarray(depth_buffer)
  single = depth_buffer.ndim == 2
  if single:
    uv, depth, depth_buffer = uv[None], depth[None], depth_buffer[None]
  height, width = depth_buffer.shape[-2:]
  frames = depth_buffer.shape[0]
  inside = (depth > 0) & inside_image(uv, width, height)
  # Clip before the integer cast so that far-off (or NaN) points cannot overflow; `inside` masks them.
  col = jnp.floor(jnp.clip(uv[..., 0], -1.0, float(width))).astype(jnp.int32)
  row = jnp.floor(jnp.clip(uv[..., 1], -1.0, float(height))).astype(jnp.int32)
  offsets = jnp.arange(-(window // 2), window // 2 + 1, dtype=jnp.int32)
  rows = row[..., None, None] + offsets[:, None]  # [T, N, w, 1]
  cols = col[..., None, None] + offsets[None, :]  # [T, N, 1, w]
  in_bounds = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)  # [T, N, w, w]
  flat_index = jnp.clip(rows, 0, height - 1) * width + jnp.clip(cols, 0, width - 1)
  neighbours = jnp.take_along_axis(
      depth_buffer.reshape(frames, height * width), flat_index.reshape(frames, -1), axis=1
  ).reshape(flat_index.shape)
  agrees = in_bounds & (jnp.abs(depth[..., None, None] - neighbours) <= tol)
  visible = inside & agrees.any(axis=(-1, -2))
  return visible[0] if single else visible


# ---------------------------------------------------------------------------------------------------
# Rendering through mujoco.Renderer (host side).


def _states(model: mujoco.MjModel, states, mocap_pos=None, mocap_quat=None):
  """Yields an up-to-date MjData per frame; `single` tells whether one MjData was given."""
  if isinstance(states, mujoco.MjData):
    return [states], True
  # Geoms, cameras and lights are all the renderer reads.
  return (data for _, data in iter_states(model, states, mocap_pos, mocap_quat)), False


def _render(model, states, camera, width, height, *, segmentation: bool, mocap_pos=None, mocap_quat=None):
  cid = camera_lib.camera_id(model, camera)
  frames, single = _states(model, states, mocap_pos, mocap_quat)
  renderer = mujoco.Renderer(model, int(height), int(width))
  try:
    if segmentation:
      renderer.enable_segmentation_rendering()
    else:
      renderer.enable_depth_rendering()
    out = []
    for data in frames:
      renderer.update_scene(data, camera=cid)
      image = renderer.render()
      if segmentation:
        # Channel 0 is the object id, channel 1 its mjtObj type; only geoms give ids (others -1).
        is_geom = image[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        image = np.where(is_geom, image[..., 0], -1).astype(np.int32)
      out.append(np.array(image, copy=True))
  finally:
    renderer.close()
  return out[0] if single else np.stack(out)


def render_depth(model: mujoco.MjModel, states, camera, width: int, height: int, *, mocap_pos=None,
                 mocap_quat=None) -> np.ndarray:
  """Metric z-depth buffers (metres): [T, H, W] for qpos[T, nq], or [H, W] for one forward-evaluated MjData."""
  return _render(model, states, camera, width, height, segmentation=False, mocap_pos=mocap_pos,
                 mocap_quat=mocap_quat).astype(np.float32)


def render_segmentation(model: mujoco.MjModel, states, camera, width: int, height: int, *, mocap_pos=None,
                        mocap_quat=None) -> np.ndarray:
  """Geom-id images int32 (-1 where no geom): [T, H, W] for qpos[T, nq], or [H, W] for one MjData."""
  return _render(model, states, camera, width, height, segmentation=True, mocap_pos=mocap_pos,
                 mocap_quat=mocap_quat)


# ---------------------------------------------------------------------------------------------------
# Mesh hygiene and the ray model.


def mesh_triangles(model, mesh_id: int) -> np.ndarray:
  """[F, 3, 3] float64 triangle vertices of one mesh, in the mesh (= geom) frame. MjModel or mjx Model."""
  start, stop = _face_range(model, mesh_id)
  faces = np.asarray(model.mesh_face)[start:stop]
  return np.asarray(model.mesh_vert, np.float64)[int(model.mesh_vertadr[mesh_id]) + faces]


def _face_range(model, mesh_id: int) -> tuple[int, int]:
  # The mjx Model has no mesh_facenum: faces of mesh k end where mesh k + 1's begin (as in mjx.ray).
  adr = np.append(np.asarray(model.mesh_faceadr), int(model.nmeshface))
  return int(adr[mesh_id]), int(adr[mesh_id + 1])


def triangle_areas(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(areas[F], degenerate[F] bool) of triangles[F, 3, 3]; degenerate = area ~ 0 relative to its edges."""
  edge1, edge2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
  twice_area = np.linalg.norm(np.cross(edge1, edge2), axis=-1)
  edges = np.stack([edge1, edge2, triangles[:, 2] - triangles[:, 1]], axis=1)
  longest_sq = np.max(np.sum(edges**2, axis=-1), axis=1)
  degenerate = twice_area <= DEGENERATE_REL_AREA * longest_sq
  return 0.5 * twice_area, degenerate


def degenerate_mesh_faces(model) -> dict[int, np.ndarray]:
  """{mesh id: indices of its zero-area faces (local to the mesh)}, only for meshes that have any."""
  found = {}
  for mesh_id in range(int(model.nmesh)):
    _, degenerate = triangle_areas(mesh_triangles(model, mesh_id))
    if degenerate.any():
      found[mesh_id] = np.flatnonzero(degenerate)
  return found


def prepare_ray_model(mjx_model: mjx.Model, *, drop_degenerate: bool = True) -> mjx.Model:
  """An MJX model safe for `mjx.ray`: a dummy material when there is none, degenerate faces dropped.

  Idempotent and cheap (host-side numpy on the model's static fields), so `cast_ray` applies it on
  every trace. The face table change is for ray casting only; keep the original model for physics.
  """
  model = mjx_model
  if model.mat_rgba.shape[0] == 0:
    # geom_matid is -1 for every geom then, which `mjx.ray` maps to this row; -1 still means geom_rgba.
    model = model.replace(mat_rgba=jnp.ones((1, 4), jnp.asarray(model.geom_rgba).dtype))
  if drop_degenerate and int(model.nmesh) > 0:
    bad = degenerate_mesh_faces(model)
    if bad:
      faces, face_adr = [], []
      for mesh_id in range(int(model.nmesh)):
        start, stop = _face_range(model, mesh_id)
        keep = np.setdiff1d(np.arange(stop - start), bad.get(mesh_id, np.zeros(0, int)))
        if keep.size == 0:
          raise ValueError(f"prepare_ray_model: mesh {mesh_id} expected some non-degenerate faces, got none")
        face_adr.append(sum(len(f) for f in faces))
        faces.append(np.asarray(model.mesh_face)[start + keep])
      model = model.replace(
          mesh_face=np.concatenate(faces).astype(np.asarray(model.mesh_face).dtype),
          mesh_faceadr=np.asarray(face_adr, np.asarray(model.mesh_faceadr).dtype),
          nmeshface=int(sum(len(f) for f in faces)))
  return model


# ---------------------------------------------------------------------------------------------------
# Ray casting (jit-able).


def _static_geom_filter(model, geomgroup, flg_static, bodyexclude) -> np.ndarray:
  """The host-side part of MuJoCo's ray geom elimination (static flag, excluded bodies, groups)."""
  keep = np.ones(int(model.ngeom), bool)
  if not flg_static:
    keep &= np.asarray(model.body_weldid)[np.asarray(model.geom_bodyid)] != 0
  for body in np.atleast_1d(bodyexclude):
    keep &= np.asarray(model.geom_bodyid) != int(body)
  if geomgroup:
    groups = np.asarray(geomgroup, bool)
    keep &= groups[np.clip(np.asarray(model.geom_group), 0, len(groups) - 1)]
  return keep


def _ray_cylinders(model, data, pnt, vec, geom_ids: np.ndarray):
  """Nearest hit (distance in units of |vec|, or inf) of the ray pnt + x vec on each given cylinder."""
  size = jnp.asarray(model.geom_size)[geom_ids]
  rot = data.geom_xmat[geom_ids]  # [G, 3, 3], geom frame -> world
  local_pnt = jnp.einsum("gji,gj->gi", rot, pnt - data.geom_xpos[geom_ids], precision=jax.lax.Precision.HIGHEST)
  local_vec = jnp.einsum("gji,j->gi", rot, vec, precision=jax.lax.Precision.HIGHEST)
  radius, half = size[:, 0], size[:, 1]
  # Round side: |xy(pnt + x vec)|^2 = r^2, accepted between the flat sides.
  a = jnp.sum(local_vec[:, :2]**2, axis=-1)
  b = jnp.sum(local_vec[:, :2] * local_pnt[:, :2], axis=-1)
  c = jnp.sum(local_pnt[:, :2]**2, axis=-1) - radius**2
  disc = b * b - a * c
  safe_a = jnp.where(a > mujoco.mjMINVAL, a, 1.0)
  roots = (-b[:, None] + jnp.array([-1.0, 1.0]) * jnp.sqrt(jnp.maximum(disc, 0.0))[:, None]) / safe_a[:, None]
  z_at = local_pnt[:, 2:3] + roots * local_vec[:, 2:3]
  side_ok = (a[:, None] > mujoco.mjMINVAL) & (disc[:, None] >= 0) & (roots >= 0) & (jnp.abs(z_at) <= half[:, None])
  # Flat caps z = +-half, accepted inside the disc.
  vz = local_vec[:, 2:3]
  safe_vz = jnp.where(jnp.abs(vz) > mujoco.mjMINVAL, vz, 1.0)
  caps = (jnp.array([-1.0, 1.0]) * half[:, None] - local_pnt[:, 2:3]) / safe_vz
  xy_at = local_pnt[:, None, :2] + caps[..., None] * local_vec[:, None, :2]
  cap_ok = (jnp.abs(vz) > mujoco.mjMINVAL) & (caps >= 0) & (jnp.sum(xy_at**2, -1) <= radius[:, None]**2)
  hits = jnp.concatenate([jnp.where(side_ok, roots, jnp.inf), jnp.where(cap_ok, caps, jnp.inf)], axis=-1)
  return hits.min(axis=-1)


def cast_ray(mjx_model: mjx.Model, mjx_data: mjx.Data, pnt, vec, *, geomgroup: Sequence[int] = (),
             flg_static: bool = True, bodyexclude: int | Sequence[int] = -1):
  """`mjx.ray` plus cylinders: (dist in units of |vec|, geom id), (-1, -1) for no hit. Same semantics as
  `mujoco.mj_ray` (visible geoms only: rgba alpha 0 is skipped; groups, static flag, excluded bodies)."""
  model = prepare_ray_model(mjx_model)
  pnt, vec = jnp.asarray(pnt), jnp.asarray(vec)
  dist, geom = mjx.ray(model, mjx_data, pnt, vec, geomgroup=tuple(geomgroup), flg_static=flg_static,
                       bodyexclude=bodyexclude)
  cylinders = np.flatnonzero(_static_geom_filter(model, geomgroup, flg_static, bodyexclude)
                             & (np.asarray(model.geom_type) == int(mujoco.mjtGeom.mjGEOM_CYLINDER)))
  if cylinders.size == 0:
    return dist, geom
  matid = jnp.asarray(model.geom_matid)[cylinders]
  alpha = jnp.where(matid >= 0, jnp.asarray(model.mat_rgba)[jnp.maximum(matid, 0), 3],
                    jnp.asarray(model.geom_rgba)[cylinders, 3])
  cyl_dist = jnp.where(alpha != 0, _ray_cylinders(model, mjx_data, pnt, vec, cylinders), jnp.inf)
  best = jnp.argmin(cyl_dist)
  nearer = jnp.isfinite(cyl_dist[best]) & ((dist < 0) | (cyl_dist[best] < dist))
  return (jnp.where(nearer, cyl_dist[best].astype(dist.dtype), dist),
          jnp.where(nearer, jnp.asarray(cylinders, geom.dtype)[best], geom))


def ray_visible(mjx_model: mjx.Model, mjx_data: mjx.Data, cam_pos, points, *, point_body=None, valid=None,
                tol: float = 0.012, geomgroup: Sequence[int] = (), flg_static: bool = True,
                bodyexclude: int | Sequence[int] = -1):
  """visible[N]: no geom is hit on the segment camera -> point closer than |point - camera| - tol.

  cam_pos[3] is the camera centre (`cam_xpos`), points[N, 3] world points (the same MJX state as
  `mjx_data`, whose geom_xpos/geom_xmat must be current). `point_body[N]` (optional): hits on the
  point's own body do not occlude; use it when casting against proxy geoms that enclose the sampled
  surface (e.g. collision meshes via `geomgroup`); it lets back-facing points through, so leave it None
  for the exact test. `valid[N]` masks padding. Vmapped over points; jit-able.
  """
  cam_pos, points = jnp.asarray(cam_pos), jnp.asarray(points)
  offset = points - cam_pos
  dist = jnp.linalg.norm(offset, axis=-1)
  unit = offset / jnp.maximum(dist, 1e-12)[..., None]
  hit, geom = jax.vmap(lambda v: cast_ray(mjx_model, mjx_data, cam_pos, v, geomgroup=geomgroup,
                                          flg_static=flg_static, bodyexclude=bodyexclude))(unit)
  clear = (hit < 0) | (hit >= dist - tol)
  if point_body is not None:
    hit_body = jnp.asarray(mjx_model.geom_bodyid)[jnp.maximum(geom, 0)]
    clear |= (geom >= 0) & (hit_body == jnp.asarray(point_body))
  visible = clear & (dist > 0)
  return visible if valid is None else visible & jnp.asarray(valid, bool)


def ray_visible_frames(mjx_model: mjx.Model, mjx_data: mjx.Data, cam_pos, points, **kwargs):
  """visible[T, N] over frames: `mjx_data` with a leading T axis on every leaf (e.g. a scanned rollout),
  cam_pos[T, 3] or [3], points[T, N, 3]; keyword arguments as `ray_visible` (point_body/valid are [N])."""
  cam_pos, points = jnp.asarray(cam_pos), jnp.asarray(points)
  cam_pos = jnp.broadcast_to(cam_pos, points.shape[:1] + (3,))
  return jax.vmap(lambda d, c, p: ray_visible(mjx_model, d, c, p, **kwargs))(mjx_data, cam_pos, points)


def ray_visible_cpu(model: mujoco.MjModel, data: mujoco.MjData, cam_pos, points, *, point_body=None,
                    valid=None, tol: float = 0.012, geomgroup: Sequence[int] | None = None,
                    flg_static: bool = True, bodyexclude: int = -1) -> np.ndarray:
  """Host twin of `ray_visible` through `mujoco.mj_multiRay` (all rays leave the camera centre)."""
  cam_pos = np.asarray(cam_pos, np.float64).reshape(3)
  points = np.asarray(points, np.float64)
  offset = points - cam_pos
  dist = np.linalg.norm(offset, axis=-1)
  unit = offset / np.maximum(dist, 1e-12)[:, None]
  count = points.shape[0]
  hit, geom = np.zeros(count), np.zeros(count, np.int32)
  group = None if geomgroup is None or len(geomgroup) == 0 else np.asarray(geomgroup, np.uint8)
  if count:
    mujoco.mj_multiRay(model, data, cam_pos, unit.ravel(), group, int(flg_static), int(bodyexclude), geom,
                       hit, None, count, mujoco.mjMAXVAL)
  clear = (hit < 0) | (hit >= dist - tol)
  if point_body is not None:
    clear |= (geom >= 0) & (model.geom_bodyid[np.maximum(geom, 0)] == np.asarray(point_body))
  visible = clear & (dist > 0)
  return visible if valid is None else visible & np.asarray(valid, bool)
