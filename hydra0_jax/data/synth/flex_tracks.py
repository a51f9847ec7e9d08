"""Exact tracks of points on a 2D flex (the corpus' cloth, data/synth/deformables.py).

The renderer draws a flex surface itself (segmentation type mjOBJ_FLEX, no geom), so a query pixel on it
attaches to the triangle under it: barycentric weights of the closest mid-surface point plus the residual
in the triangle's frame (`flex_points_from_depth`), moved with the vertex bodies' recorded poses
(`flex_points_world`), then projected and depth-tested like every other track of paper §2.1
(`add_flex_tracks`).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import kinematic
from hydra0_jax.flow.tracks import OBJECT, ActionFlow


@dataclasses.dataclass(frozen=True)
class FlexPoints:
  """M points on 2D flex surfaces, each filling one query slot (track index) of a camera's flow."""

  slot: np.ndarray  # [M] int: the track the point becomes
  body: np.ndarray  # [M, 3] int: the bodies of its triangle's vertices
  local: np.ndarray  # [M, 3, 3]: those vertices in their bodies' frames
  weights: np.ndarray  # [M, 3]: barycentric weights of the closest point of the triangle (the mid-surface)
  residual: np.ndarray  # [M, 3]: the point minus that closest point, in the triangle's frame (`_frames`)

  @property
  def num_points(self) -> int:
    return int(self.slot.shape[0])


def render_flex_map(renderer: mujoco.Renderer, model: mujoco.MjModel, data: mujoco.MjData, camera) -> np.ndarray:
  """[H, W] int32: the flex id the renderer's segmentation shows at each pixel of `data` (-1: none)."""
  renderer.update_scene(data, camera=camera)
  renderer.enable_segmentation_rendering()
  try:
    raw = renderer.render()
  finally:
    renderer.disable_segmentation_rendering()
  return np.where(raw[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX), raw[..., 0], -1).astype(np.int32)


def _frames(triangles: np.ndarray) -> np.ndarray:
  """[..., 3, 3] orthonormal frames (columns: first edge, in-plane normal, face normal) of [..., 3, 3] vertices."""
  edge = triangles[..., 1, :] - triangles[..., 0, :]
  normal = np.cross(edge, triangles[..., 2, :] - triangles[..., 0, :])
  edge = edge / np.linalg.norm(edge, axis=-1, keepdims=True)
  normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
  return np.stack([edge, np.cross(normal, edge), normal], axis=-1)


def _closest_on_triangles(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Squared distances [M, E] from points[M, 3] to triangles[E, 3, 3] and barycentric weights [M, E, 3] of
  the closest points: the plane projection when it falls inside, else the closest point of an edge."""
  a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
  ab, ac, ap = b - a, c - a, points[:, None] - a[None]
  d00, d01, d11 = (ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)
  d20, d21 = (ap * ab).sum(-1), (ap * ac).sum(-1)
  det = d00 * d11 - d01 ** 2
  v, w = (d11 * d20 - d01 * d21) / det, (d00 * d21 - d01 * d20) / det
  weights = [np.stack([1.0 - v - w, v, w], -1)]
  distances = [np.where((weights[0] >= 0).all(-1), 0.0, np.inf)]
  for i, j in ((0, 1), (1, 2), (2, 0)):
    p, q = triangles[:, i], triangles[:, j]
    t = np.clip(((points[:, None] - p) * (q - p)).sum(-1) / ((q - p) ** 2).sum(-1), 0.0, 1.0)
    edge_weights = np.zeros(t.shape + (3,))
    edge_weights[..., i], edge_weights[..., j] = 1.0 - t, t
    weights.append(edge_weights)
    distances.append(0.0)
  weights = np.stack(weights)  # [4, M, E, 3]
  closest = np.einsum("kmev,evd->kmed", weights, triangles)
  d2 = ((points[None, :, None] - closest) ** 2).sum(-1) + np.stack(np.broadcast_arrays(*distances))
  best = np.argmin(d2, axis=0)[None]
  return np.take_along_axis(d2, best, 0)[0], np.take_along_axis(weights, best[..., None], 0)[0]


def flex_points_from_depth(model: mujoco.MjModel, data: mujoco.MjData, camera, width: int, height: int,
                           query_uv, depth, flex_map) -> FlexPoints:
  """Attaches the query pixels that show a 2D flex to its triangles (the flex analogue of
  `surface.points_from_depth`): unproject with the rendered depth, find the closest triangle of the flex
  at `data` (forward-evaluated), keep its vertices' bodies, barycentric weights and the residual."""
  query_uv = np.asarray(query_uv, np.float64)
  depth, flex_map = np.asarray(depth, np.float64), np.asarray(flex_map)
  for name, arr in (("depth", depth), ("flex_map", flex_map)):
    if arr.shape != (height, width):
      raise ValueError(f"{name}: expected shape {(height, width)} (H, W), got {arr.shape}")
  if query_uv.ndim != 2 or query_uv.shape[1] != 2:
    raise ValueError(f"query_uv: expected shape [N, 2], got {query_uv.shape}")
  K, T_CW = camera_lib.from_mujoco(model, data, camera, width, height)
  inside = (query_uv >= 0).all(1) & (query_uv[:, 0] < width) & (query_uv[:, 1] < height)
  row = np.clip(np.floor(query_uv[:, 1]).astype(int), 0, height - 1)
  col = np.clip(np.floor(query_uv[:, 0]).astype(int), 0, width - 1)
  flex, z = np.where(inside, flex_map[row, col], -1), depth[row, col]
  flex = np.where(np.isfinite(z) & (z > 0), flex, -1)
  # Unprojection in float64 (camera.unproject is float32 jnp): x_cam = K^-1 [u, v, 1] z.
  cam = np.linalg.solve(K, np.stack([query_uv[:, 0], query_uv[:, 1], np.ones(len(query_uv))])).T * z[:, None]
  world = (cam - T_CW[:3, 3]) @ T_CW[:3, :3]
  body = model.flex_vertbodyid  # every flex's vertices, in world coordinates at `data`
  vertices = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat.reshape(-1, 3, 3)[body], model.flex_vert)
  parts = []
  for f in np.unique(flex[flex >= 0]):
    if int(model.flex_dim[f]) != 2:
      continue  # 1D / 3D flexes are not in the corpus; their pixels stay padding
    slot = np.flatnonzero(flex == f)
    first, count = int(model.flex_elemdataadr[f]), int(model.flex_elemnum[f])
    element = model.flex_elem[first:first + 3 * count].reshape(count, 3) + int(model.flex_vertadr[f])
    triangles = vertices[element]
    d2, weights = _closest_on_triangles(world[slot], triangles)
    best = np.argmin(d2, axis=1)
    weights = weights[np.arange(len(slot)), best]
    corners = element[best]
    closest = np.einsum("mv,mvd->md", weights, triangles[best])
    residual = np.einsum("mji,mj->mi", _frames(triangles[best]), world[slot] - closest)
    parts.append((slot, model.flex_vertbodyid[corners], model.flex_vert[corners], weights, residual))
  if not parts:
    return FlexPoints(np.zeros(0, int), np.zeros((0, 3), int), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
  return FlexPoints(*(np.concatenate(p) for p in zip(*parts)))


def flex_points_world(xpos, xmat, points: FlexPoints) -> np.ndarray:
  """[T, M, 3] world positions from body poses xpos[T, nbody, 3], xmat[T, nbody, 3, 3]: the weighted
  triangle point plus the residual in the triangle's current frame (exact while a triangle moves rigidly)."""
  xpos, xmat = np.asarray(xpos, np.float64), np.asarray(xmat, np.float64)
  vertices = xpos[:, points.body] + np.einsum("tmvij,mvj->tmvi", xmat[:, points.body], points.local)
  closest = np.einsum("mv,tmvd->tmd", points.weights, vertices)
  return closest + np.einsum("tmij,mj->tmi", _frames(vertices), points.residual)


def add_flex_tracks(flow, points: FlexPoints, xpos, xmat, K, T_CW, depth_buffer):
  """The flow with `points`' slots (padding so far: no geom there) filled by their projected, depth-tested
  tracks, category object (2). T_CW[4, 4] or [T, 4, 4]; depth_buffer[T, H, W] the rendered depth."""
  if points.num_points == 0:
    return flow
  category = np.array(flow.category)
  if (category[points.slot] >= 0).any():
    raise ValueError(f"points.slot: expected padding slots of the flow, got categories "
                     f"{sorted(set(category[points.slot].tolist()))}")
  # Padded to the flow's N (padding slots project the origin, never visible) so that the jit-compiled
  # projection has the shapes of the flow's own: a new point count per camera would recompile (~0.4 s).
  count = points.num_points
  world = np.zeros((flow.num_frames, flow.num_points, 3))
  world[:, :count] = flex_points_world(xpos, xmat, points)
  sub_category = np.where(np.arange(flow.num_points) < count, OBJECT, -1).astype(np.int8)
  sub = kinematic.kinematic_flow(K, T_CW, world, sub_category, width=flow.width, height=flow.height,
                                 depth_buffer=depth_buffer)
  tracks, visible = np.array(flow.tracks), np.array(flow.visible)
  tracks[:, points.slot] = np.asarray(sub.tracks)[:, :count]
  visible[:, points.slot] = np.asarray(sub.visible)[:, :count]
  category[points.slot] = OBJECT
  return ActionFlow.create(tracks, visible, category, width=flow.width, height=flow.height)
