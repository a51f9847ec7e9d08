"""Points attached to MuJoCo bodies: surface sampling and depth-grid queries (the geometry-aware route).

Paper §2.1 "Geometry-aware construction": "we sample points on the robot surface visible in o_0" and
attach each to its link; Eq. (kinematic_projection) then moves `X_n`, a point in the frame of link
`l(n)`, with the link transform `T_l(n)(q_t)`. `SurfacePoints` holds exactly that: `body_id[N]` = l(n)
and `local[N, 3]` = X_n, plus the geom it came from and its track category (architecture.md §3).

Two constructions, both host-side numpy (they run once per clip; the per-frame work is in kinematic.py):
  - `sample_surface`: area-weighted uniform samples on geom surfaces (sphere, capsule, ellipsoid,
    cylinder, box, mesh; planes, height fields and SDFs are skipped: they are scene geometry without a
    finite visible extent here, and the depth-grid route covers them). `sample_visible_points` keeps
    the samples that pass the frame-0 depth test (appendix "Action Flow Construction Details").
  - `points_from_depth`: the dense query-grid route for ground-truth tracks on every body: unproject
    query pixels with the rendered depth, attach each to the body whose geom segmentation shows there.
"""

from __future__ import annotations

import copy
import functools
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import visibility
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, PADDING, SCENE

GEOM = mujoco.mjtGeom
SKIPPED_TYPES = (int(GEOM.mjGEOM_PLANE), int(GEOM.mjGEOM_HFIELD), int(GEOM.mjGEOM_SDF))
# Fixed quadrature points for ellipsoid areas (the area only weights geoms against each other).
_SPHERE_QUADRATURE = 4096


@struct.dataclass
class SurfacePoints:
  """N points, each fixed in one body's frame. Padding slots: body 0, local 0, geom -1, category -1."""

  body_id: jax.Array  # [N] int32, the link l(n)
  local: jax.Array  # [N, 3] float32, X_n in the body frame
  geom_id: jax.Array  # [N] int32, the geom the point lies on
  category: jax.Array  # [N] int8: 0 scene, 1 embodiment, 2 object, -1 padding

  @classmethod
  def create(cls, body_id, local, geom_id, category) -> "SurfacePoints":
    body_id, local = np.asarray(body_id), np.asarray(local)
    geom_id, category = np.asarray(geom_id), np.asarray(category)
    n = body_id.shape[0] if body_id.ndim == 1 else -1
    for field, arr, shape in (("body_id", body_id, (n,)), ("local", local, (n, 3)),
                              ("geom_id", geom_id, (n,)), ("category", category, (n,))):
      if n < 0 or arr.shape != shape:
        raise ValueError(f"SurfacePoints.{field}: expected shape {shape if n >= 0 else '[N]'}, got {arr.shape}")
    if not np.isfinite(local).all():
      raise ValueError("SurfacePoints.local: expected finite coordinates, got NaN/inf")
    pad = category < 0
    return cls(body_id=jnp.asarray(np.where(pad, 0, body_id), jnp.int32),
               local=jnp.asarray(np.where(pad[:, None], 0.0, local), jnp.float32),
               geom_id=jnp.asarray(np.where(pad, -1, geom_id), jnp.int32),
               category=jnp.asarray(np.where(pad, PADDING, category), jnp.int8))

  @property
  def num_points(self) -> int:
    return self.body_id.shape[-1]

  @property
  def valid(self) -> jax.Array:
    """[N] bool: slots that hold a real point."""
    return self.category >= 0


def pad_points(points: SurfacePoints, num_points: int) -> SurfacePoints:
  """Pads (never truncates) to a fixed N with padding slots."""
  extra = num_points - points.num_points
  if extra < 0:
    raise ValueError(f"pad_points: num_points expected >= {points.num_points}, got {num_points}")
  return SurfacePoints(body_id=jnp.pad(points.body_id, (0, extra)),
                       local=jnp.pad(points.local, ((0, extra), (0, 0))),
                       geom_id=jnp.pad(points.geom_id, (0, extra), constant_values=-1),
                       category=jnp.pad(points.category, (0, extra), constant_values=PADDING))


def concat_points(*points: SurfacePoints) -> SurfacePoints:
  """Concatenates along N (e.g. robot samples + object samples)."""
  if not points:
    raise ValueError("concat_points: expected at least one SurfacePoints, got none")
  return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *points)


# ---------------------------------------------------------------------------------------------------
# Bodies and geoms.


def _names(model, obj, count) -> list[str]:
  return [mujoco.mj_id2name(model, obj, i) or f"#{i}" for i in range(count)]


def body_subtree(model: mujoco.MjModel, roots: str | int | Sequence[str | int]) -> np.ndarray:
  """Sorted ids of the named bodies and all their descendants."""
  roots = [roots] if isinstance(roots, (str, int, np.integer)) else list(roots)
  ids, missing = [], []
  for root in roots:
    if isinstance(root, (int, np.integer)):
      body = int(root) if 0 <= int(root) < model.nbody else -1
    else:
      body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root)
    if body < 0:
      missing.append(root)
    else:
      ids.append(body)
  if missing or not roots:
    names = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    shown = ", ".join(names[:16]) + (f", ... ({len(names)} bodies)" if len(names) > 16 else "")
    raise ValueError(f"roots: expected body names of the model, missing {missing or roots}; "
                     f"the model's bodies are {shown}")
  in_tree = np.zeros(model.nbody, bool)
  in_tree[ids] = True
  parent = np.asarray(model.body_parentid)
  for body in range(1, model.nbody):  # MuJoCo orders every parent before its children
    in_tree[body] |= in_tree[parent[body]]
  return np.flatnonzero(in_tree)


def _geom_alpha(model: mujoco.MjModel) -> np.ndarray:
  matid = np.asarray(model.geom_matid)
  return np.where(matid >= 0, model.mat_rgba[np.maximum(matid, 0), 3] if model.nmat else 1.0, model.geom_rgba[:, 3])


def geoms_of_bodies(model: mujoco.MjModel, body_ids, *, groups: Sequence[int] | None = None) -> np.ndarray:
  """Ids of the rendered geoms (rgba alpha > 0) on the given bodies; all groups, or only `groups`."""
  keep = np.isin(model.geom_bodyid, np.asarray(body_ids, int)) & (_geom_alpha(model) > 0)
  if groups is not None:
    keep &= np.isin(model.geom_group, np.asarray(groups, int))
  return np.flatnonzero(keep)


def body_categories(model: mujoco.MjModel, roots=None,
                    body_category: Mapping[str | int, int] | None = None) -> np.ndarray:
  """[nbody] int8: scene (0) by default, the `roots` subtrees embodiment (1), then each
  `body_category` entry (name or id -> category) applied to that body's subtree, in order."""
  categories = np.full(model.nbody, SCENE, np.int8)
  if roots is not None:
    categories[body_subtree(model, roots)] = EMBODIMENT
  for body, category in (body_category or {}).items():
    if category not in (SCENE, EMBODIMENT, OBJECT):
      raise ValueError(f"body_category[{body!r}]: expected 0 scene, 1 embodiment or 2 object, got {category}")
    categories[body_subtree(model, body)] = category
  return categories


# ---------------------------------------------------------------------------------------------------
# Area-weighted surface sampling, per geom type, in the geom frame.


def _unit_vectors(rng: np.random.Generator, count: int) -> np.ndarray:
  v = rng.normal(size=(count, 3))
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _fibonacci_sphere(count: int) -> np.ndarray:
  k = np.arange(count) + 0.5
  z = 1.0 - 2.0 * k / count
  phi = np.pi * (3.0 - np.sqrt(5.0)) * k
  r = np.sqrt(1.0 - z * z)
  return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _ellipsoid_stretch(size: np.ndarray, unit: np.ndarray) -> np.ndarray:
  """Area element of the map unit sphere -> ellipsoid, x -> size * x, at the unit vectors."""
  a, b, c = size
  return np.sqrt((b * c * unit[:, 0])**2 + (a * c * unit[:, 1])**2 + (a * b * unit[:, 2])**2)


def _box_faces(size):
  """(normal axis, sign, area) of the six faces of a box with half-sizes `size`."""
  return [(axis, sign, 4.0 * np.prod(np.delete(size, axis))) for axis in range(3) for sign in (-1.0, 1.0)]


def _geom_area(model: mujoco.MjModel, geom: int) -> float:
  kind, size = int(model.geom_type[geom]), np.asarray(model.geom_size[geom], np.float64)
  if kind == GEOM.mjGEOM_SPHERE:
    return 4.0 * np.pi * size[0]**2
  if kind == GEOM.mjGEOM_CAPSULE:
    return 4.0 * np.pi * size[0]**2 + 4.0 * np.pi * size[0] * size[1]
  if kind == GEOM.mjGEOM_CYLINDER:
    return 2.0 * np.pi * size[0]**2 + 4.0 * np.pi * size[0] * size[1]
  if kind == GEOM.mjGEOM_ELLIPSOID:
    return 4.0 * np.pi * float(_ellipsoid_stretch(size, _fibonacci_sphere(_SPHERE_QUADRATURE)).mean())
  if kind == GEOM.mjGEOM_BOX:
    return float(sum(area for _, _, area in _box_faces(size)))
  if kind == GEOM.mjGEOM_MESH:
    return float(visibility.triangle_areas(visibility.mesh_triangles(model, model.geom_dataid[geom]))[0].sum())
  raise ValueError(f"geom {geom}: type {kind} has no sampler")


def _sample_geom(model: mujoco.MjModel, geom: int, count: int, rng: np.random.Generator) -> np.ndarray:
  """[count, 3] points uniform (per unit area) on the geom's surface, in the geom frame."""
  kind, size = int(model.geom_type[geom]), np.asarray(model.geom_size[geom], np.float64)
  if kind == GEOM.mjGEOM_SPHERE:
    return size[0] * _unit_vectors(rng, count)
  if kind in (GEOM.mjGEOM_CAPSULE, GEOM.mjGEOM_CYLINDER):
    radius, half = size[0], size[1]
    side_area = 4.0 * np.pi * radius * half
    ends_area = (4.0 if kind == GEOM.mjGEOM_CAPSULE else 2.0) * np.pi * radius**2
    on_side = rng.random(count) < side_area / (side_area + ends_area)
    angle = rng.uniform(0.0, 2.0 * np.pi, count)
    side = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-half, half, count)], -1)
    if kind == GEOM.mjGEOM_CAPSULE:
      # Half-spheres: a uniform sphere point, shifted to the end its hemisphere faces.
      unit = _unit_vectors(rng, count)
      ends = radius * unit + np.outer(np.where(unit[:, 2] >= 0, half, -half), [0.0, 0.0, 1.0])
    else:
      # Flat discs: radius ~ sqrt(U) is uniform per unit area.
      rho = radius * np.sqrt(rng.random(count))
      ends = np.stack([rho * np.cos(angle), rho * np.sin(angle), np.where(rng.random(count) < 0.5, -half, half)], -1)
    return np.where(on_side[:, None], side, ends)
  if kind == GEOM.mjGEOM_ELLIPSOID:
    # Stretched sphere samples, accepted with probability proportional to the area element: exactly
    # uniform on the ellipsoid (plain stretching would crowd the long axes' ends).
    bound = np.prod(size) / np.min(size)
    out = np.zeros((0, 3))
    while len(out) < count:
      unit = _unit_vectors(rng, 2 * (count - len(out)) + 8)
      accept = rng.random(len(unit)) * bound < _ellipsoid_stretch(size, unit)
      out = np.concatenate([out, size * unit[accept]])
    return out[:count]
  if kind == GEOM.mjGEOM_BOX:
    faces = _box_faces(size)
    areas = np.array([area for _, _, area in faces])
    which = rng.choice(len(faces), size=count, p=areas / areas.sum())
    points = rng.uniform(-1.0, 1.0, (count, 3)) * size
    for index, (axis, sign, _) in enumerate(faces):
      points[which == index, axis] = sign * size[axis]
    return points
  if kind == GEOM.mjGEOM_MESH:
    triangles = visibility.mesh_triangles(model, model.geom_dataid[geom])
    areas, degenerate = visibility.triangle_areas(triangles)
    areas = np.where(degenerate, 0.0, areas)  # zero-area faces carry no surface
    which = triangles[rng.choice(len(triangles), size=count, p=areas / areas.sum())]
    root, second = np.sqrt(rng.random((count, 1))), rng.random((count, 1))
    return (1 - root) * which[:, 0] + root * (1 - second) * which[:, 1] + root * second * which[:, 2]
  raise ValueError(f"geom {geom}: type {kind} has no sampler")


def sample_surface(model: mujoco.MjModel, geom_ids, num_points: int, *, seed: int | None = 0,
                   rng: np.random.Generator | None = None, category: int = EMBODIMENT) -> SurfacePoints:
  """num_points area-weighted uniform samples over the union of the geoms' surfaces, in body frames.

  Planes, height fields and SDF geoms are skipped. The order is shuffled, so any prefix is itself a
  uniform sample (`sample_visible_points` relies on that). `rng` wins over `seed` when given.
  """
  rng = rng if rng is not None else np.random.default_rng(seed)
  geom_ids = np.atleast_1d(np.asarray(geom_ids, int))
  if ((geom_ids < 0) | (geom_ids >= model.ngeom)).any():
    raise ValueError(f"geom_ids: expected ids in [0, {model.ngeom}), got {geom_ids.tolist()}")
  if category not in (SCENE, EMBODIMENT, OBJECT):
    raise ValueError(f"category: expected 0 scene, 1 embodiment or 2 object, got {category}")
  geom_ids = np.array([g for g in geom_ids if int(model.geom_type[g]) not in SKIPPED_TYPES], int)
  areas = np.array([_geom_area(model, g) for g in geom_ids])
  if geom_ids.size == 0 or not areas.sum() > 0:
    raise ValueError(f"geom_ids: expected geoms with a sampleable surface (not plane/hfield/sdf), got "
                     f"{geom_ids.size} with total area {areas.sum() if areas.size else 0.0}")
  counts = rng.multinomial(int(num_points), areas / areas.sum())
  local, geom_of_point = [], []
  for geom, count in zip(geom_ids, counts):
    if count == 0:
      continue
    in_geom = _sample_geom(model, geom, int(count), rng)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
    local.append(model.geom_pos[geom] + in_geom @ rot.reshape(3, 3).T)
    geom_of_point.append(np.full(count, geom))
  order = rng.permutation(int(num_points))
  geom_of_point = np.concatenate(geom_of_point)[order] if local else np.zeros(0, int)
  local = np.concatenate(local)[order] if local else np.zeros((0, 3))
  return SurfacePoints.create(model.geom_bodyid[geom_of_point], local, geom_of_point,
                              np.full(len(geom_of_point), category, np.int8))


# ---------------------------------------------------------------------------------------------------
# Frame-0 constructions.


def _current(model: mujoco.MjModel, data: mujoco.MjData) -> mujoco.MjData:
  """A copy of `data` with geoms, bodies and cameras recomputed from its qpos (never stale)."""
  state = copy.copy(data)
  mujoco.mj_kinematics(model, state)
  mujoco.mj_comPos(model, state)
  mujoco.mj_camlight(model, state)
  return state


def _check_image(name: str, arr, height: int, width: int, trailing=()) -> np.ndarray:
  arr = np.asarray(arr)
  if arr.shape != (height, width) + tuple(trailing):
    raise ValueError(f"{name}: expected shape {(height, width) + tuple(trailing)} (H, W), got {arr.shape}")
  return arr


@functools.partial(jax.jit, static_argnames="window")
def _frame0_visible(K, T_CW, world, depth_buffer, tol, *, window):
  # One compiled call: op-by-op dispatch would compile every jnp op anew for each candidate count.
  uv, depth = camera_lib.project(K, T_CW, world)
  return visibility.depth_test(uv, depth, depth_buffer, tol=tol, window=window)


def sample_visible_points(model: mujoco.MjModel, data: mujoco.MjData, camera, width: int, height: int,
                          roots, num_points: int, *, seed: int = 0, depth_buffer=None, oversample: int = 8,
                          tol: float = 0.012, window: int = 3, groups: Sequence[int] | None = None,
                          category: int = EMBODIMENT) -> SurfacePoints:
  """Points on the `roots` subtrees' surfaces that are visible in the camera at the state `data` (o_0).

  Draws num_points * oversample area-weighted candidates, keeps those passing the frame-0 depth test
  (depth > 0, inside the image, within `tol` of the depth buffer in the window; the buffer is rendered
  with `mujoco.Renderer` when not given), and returns the first num_points survivors, a uniform sample
  of the visible surface. When fewer survive, the remaining slots are padding (category -1); a robot
  entirely out of view gives all padding, never an error (an empty embodiment flow is a valid input).
  """
  if oversample < 1 or num_points < 0:
    raise ValueError(f"sample_visible_points: expected oversample >= 1 and num_points >= 0, "
                     f"got {oversample} and {num_points}")
  geoms = geoms_of_bodies(model, body_subtree(model, roots), groups=groups)
  candidates = sample_surface(model, geoms, num_points * oversample, seed=seed, category=category)
  state = _current(model, data)
  K, T_CW = camera_lib.from_mujoco(model, state, camera, width, height)
  if depth_buffer is None:
    depth_buffer = visibility.render_depth(model, state, camera, width, height)
  depth_buffer = _check_image("depth_buffer", depth_buffer, height, width)
  body, local = np.asarray(candidates.body_id), np.asarray(candidates.local, np.float64)
  world = state.xpos[body] + np.einsum("nij,nj->ni", state.xmat.reshape(-1, 3, 3)[body], local)
  visible = np.asarray(_frame0_visible(K, T_CW, world, depth_buffer, tol, window=window))
  keep = np.flatnonzero(visible)[:num_points]
  category_out = np.full(num_points, PADDING, np.int8)
  category_out[:keep.size] = category

  def fill(arr, pad):
    return np.concatenate([arr[keep], np.full((num_points - keep.size,) + arr.shape[1:], pad, arr.dtype)])
  return SurfacePoints.create(fill(body, 0), fill(local, 0.0), fill(np.asarray(candidates.geom_id), -1), category_out)


_unproject = jax.jit(camera_lib.unproject)


def points_from_depth(model: mujoco.MjModel, data: mujoco.MjData, camera, width: int, height: int, query_uv,
                      depth, segmentation_geom, *, roots=None,
                      body_category: Mapping[str | int, int] | None = None) -> SurfacePoints:
  """Attaches query pixels to the bodies they see: unproject with the depth, express in the body frame.

  query_uv[N, 2] pixels; depth[H, W] the rendered z-depth at the state `data`; segmentation_geom the
  renderer's raw segmentation [H, W, 2] (channel 0 id, channel 1 mjtObj type, only mjOBJ_GEOM counts)
  or a geom-id map [H, W] (-1 = none, as `visibility.render_segmentation`). Pixel (floor(v), floor(u))
  supplies depth and geom. Category per body from `body_categories(model, roots, body_category)`
  (default: the `roots` subtrees 1, everything else 0). Queries off the image, on background, or with
  no positive depth become padding.
  """
  query_uv = np.asarray(query_uv, np.float64)
  if query_uv.ndim != 2 or query_uv.shape[1] != 2 or not np.isfinite(query_uv).all():
    raise ValueError(f"query_uv: expected finite pixels of shape [N, 2], got {query_uv.shape}")
  depth = _check_image("depth", depth, height, width).astype(np.float64)
  segmentation_geom = np.asarray(segmentation_geom)
  if segmentation_geom.ndim == 3:
    segmentation_geom = _check_image("segmentation_geom", segmentation_geom, height, width, (2,))
    is_geom = segmentation_geom[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
    segmentation_geom = np.where(is_geom, segmentation_geom[..., 0], -1)
  geom_map = _check_image("segmentation_geom", segmentation_geom, height, width)
  categories = body_categories(model, roots, body_category)
  state = _current(model, data)
  K, T_CW = camera_lib.from_mujoco(model, state, camera, width, height)
  inside = (query_uv[:, 0] >= 0) & (query_uv[:, 0] < width) & (query_uv[:, 1] >= 0) & (query_uv[:, 1] < height)
  row = np.clip(np.floor(query_uv[:, 1]).astype(int), 0, height - 1)
  col = np.clip(np.floor(query_uv[:, 0]).astype(int), 0, width - 1)
  geom, z = geom_map[row, col].astype(int), depth[row, col]
  valid = inside & (geom >= 0) & (geom < model.ngeom) & np.isfinite(z) & (z > 0)
  geom = np.where(valid, geom, 0)
  world = np.asarray(_unproject(K, T_CW, query_uv, np.where(valid, z, 1.0)), np.float64)
  body = model.geom_bodyid[geom]
  local = np.einsum("nji,nj->ni", state.xmat.reshape(-1, 3, 3)[body], world - state.xpos[body])
  return SurfacePoints.create(np.where(valid, body, 0), np.where(valid[:, None], local, 0.0),
                              np.where(valid, geom, -1), np.where(valid, categories[body], PADDING))
