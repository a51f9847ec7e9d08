"""Egomotion flow: image-plane tracks induced by a moving (wrist) camera over a static scene.

architecture.md §1.1 "Egomotion"; paper §4 (wrist-camera proof of concept): "Given depth and relative camera
pose, camera egomotion can be projected into image-space flow and combined with interaction motion".
Each query pixel x_n of frame 0 is lifted with its frame-0 depth z_n, taken to the world with the
frame-0 pose and projected into every frame with Eq. (kinematic_projection):

    X_n = T_CW[0]^-1 (z_n K_0^-1 [x_n; 1]),    x_{n,t} = pi(K_t [I|0] T_CW[t] X_n).

A track is visible where its frame-0 depth is valid (> 0, finite), its depth in frame t is > 0, it
lies inside the image, and (when depth buffers are given) it agrees with the frame-t depth buffer
within `tol` somewhere in its `window` x `window` pixel neighbourhood (the kinematic route's test).
Query points with invalid depth or outside `static_mask` become padding (category -1), so N is fixed.

`egomotion_tracks` is the jit-able core; `egomotion_flow` validates on the host and builds the
`ActionFlow` (category 0, scene). Pixels follow architecture.md §3 (continuous (u, v), corner origin).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int
from hydra0_jax.flow import camera
from hydra0_jax.flow.visibility import depth_test
from hydra0_jax.flow.tracks import PADDING, SCENE, ActionFlow, concat_flows, inside_image

DEFAULT_GRID_STEP = 16  # pixels between default query points: 30 x 52 = 1560 tracks at 480 x 832


def query_grid(height: int, width: int, rows: int, cols: int) -> np.ndarray:
  """uv[rows*cols, 2] float32, row-major: for cell (r, c) of a rows x cols partition of the image, the
  centre of the pixel that contains the cell's centre ((c + 1/2) W / cols, (r + 1/2) H / rows).

  Snapping to a pixel centre means a query reads exactly the depth the renderer (or sensor) measured
  at that pixel; the snap moves a point by at most half a pixel from the exact cell centre.
  """
  for name, value in (("height", height), ("width", width), ("rows", rows), ("cols", cols)):
    if not is_int(value) or value < 1:
      raise ValueError(f"query_grid: {name} expected a positive integer, got {value!r}")
  if rows > height or cols > width:
    raise ValueError(f"query_grid: expected rows <= height and cols <= width, got rows={rows} cols={cols} "
                     f"for a {height} x {width} image")
  u = np.floor((np.arange(cols) + 0.5) * width / cols) + 0.5
  v = np.floor((np.arange(rows) + 0.5) * height / rows) + 0.5
  vv, uu = np.meshgrid(v, u, indexing="ij")
  return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=-1).astype(np.float32)


def relative_pose(T_CW_a, T_CW_b):
  """T_ba = T_CW_b T_CW_a^-1 [..., 4, 4]: maps points in camera a's frame to camera b's frame."""
  T_CW_a, T_CW_b = jnp.asarray(T_CW_a), jnp.asarray(T_CW_b)
  R, t = T_CW_a[..., :3, :3], T_CW_a[..., :3, 3]
  # Rigid inverse [R^T, -R^T t] instead of a general matrix inverse: exact for a rotation block.
  R_inv = jnp.swapaxes(R, -1, -2)
  t_inv = -jnp.einsum("...ij,...j->...i", R_inv, t, precision=jax.lax.Precision.HIGHEST)
  top = jnp.concatenate([R_inv, t_inv[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
  T_AC = jnp.concatenate([top, bottom], axis=-2)
  return jnp.matmul(T_CW_b, T_AC, precision=jax.lax.Precision.HIGHEST)


def sample_at_pixel(image, uv):
  """image[..., floor(v), floor(u)] for image[H, W] and uv[N, 2], with an `inside[N]` flag.

  The value of the pixel that contains each point (clamped indices where the point lies outside).
  """
  h, w = image.shape[-2:]
  col = jnp.floor(uv[..., 0]).astype(jnp.int32)
  row = jnp.floor(uv[..., 1]).astype(jnp.int32)
  inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
  return image[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)], inside


def _valid_depth(depth0, query_uv):
  z0, inside = sample_at_pixel(depth0, query_uv)
  return z0, inside & jnp.isfinite(z0) & (z0 > 0)


@jax.jit
def egomotion_tracks(depth0, K, T_CW, query_uv):
  """Core: frame-0 query pixels moved by the camera motion. Returns (uv[T, N, 2], depth[T, N]).

  depth0[H, W] z-depth in metres of frame 0 (its pixels are those of `query_uv`), K[3, 3] or
  [T, 3, 3], T_CW[T, 4, 4] world -> camera (OpenCV), query_uv[N, 2] pixels. Queries whose frame-0
  depth is invalid (<= 0, non-finite, or outside depth0) stay at their query pixel with depth 0 in
  every frame, so the outputs are finite and `depth > 0` masks them out.
  """
  num_frames = T_CW.shape[0]
  dtype = jnp.result_type(depth0.dtype, K.dtype, T_CW.dtype, query_uv.dtype, jnp.float32)
  K_t = jnp.broadcast_to(K.astype(dtype), (num_frames, 3, 3))
  T_CW, query_uv = T_CW.astype(dtype), query_uv.astype(dtype)
  z0, ok = _valid_depth(depth0.astype(dtype), query_uv)
  points_world = camera.unproject(K_t[0], T_CW[0], query_uv, jnp.where(ok, z0, 1.0))  # [N, 3]
  uv, depth = camera.project(K_t[:, None], T_CW[:, None], points_world[None])  # [T, N, 2], [T, N]
  uv = jnp.where(ok[None, :, None], uv, query_uv[None])
  depth = jnp.where(ok[None], depth, 0.0)
  return uv, depth


def _check_array(x, name: str, shape_text: str, ndim: int) -> np.ndarray:
  x = np.asarray(x)
  if x.ndim != ndim:
    raise ValueError(f"egomotion_flow: {name} expected shape {shape_text}, got {x.shape}")
  return x


def _check_inputs(depth0, K, T_CW, query_uv, static_mask, depth_buffers, width, height):
  depth0 = _check_array(depth0, "depth0", "[H, W]", 2)
  if not np.issubdtype(depth0.dtype, np.floating):
    raise ValueError(f"egomotion_flow: depth0 expected a floating dtype (metres), got {depth0.dtype}")
  T_CW = _check_array(T_CW, "T_CW", "[T, 4, 4]", 3)
  K = np.asarray(K)
  if K.shape != (3, 3) and K.shape != (T_CW.shape[0], 3, 3):
    raise ValueError(f"egomotion_flow: K expected shape [3, 3] or [T={T_CW.shape[0]}, 3, 3], got {K.shape}")
  camera.check_camera(K, T_CW, name="egomotion_flow")
  if T_CW.shape[0] < 1:
    raise ValueError(f"egomotion_flow: T_CW expected T >= 1 poses, got {T_CW.shape[0]}")
  height = depth0.shape[0] if height is None else height
  width = depth0.shape[1] if width is None else width
  if (height, width) != depth0.shape:
    # Depth, mask and buffers are per pixel of the image the flow is expressed in.
    raise ValueError(f"egomotion_flow: width x height expected to match depth0's {depth0.shape[1]} x "
                     f"{depth0.shape[0]}, got {width} x {height}")
  if query_uv is None:
    query_uv = query_grid(height, width, max(1, round(height / DEFAULT_GRID_STEP)),
                          max(1, round(width / DEFAULT_GRID_STEP)))
  query_uv = _check_array(query_uv, "query_uv", "[N, 2]", 2)
  if query_uv.shape[1] != 2 or not np.issubdtype(query_uv.dtype, np.floating):
    raise ValueError(f"egomotion_flow: query_uv expected shape [N, 2] floating pixels, got {query_uv.shape} "
                     f"{query_uv.dtype}")
  if not np.isfinite(query_uv).all():
    raise ValueError("egomotion_flow: query_uv expected finite pixels, got non-finite entries")
  if static_mask is not None:
    static_mask = np.asarray(static_mask)
    if static_mask.shape != depth0.shape or static_mask.dtype != np.bool_:
      raise ValueError(f"egomotion_flow: static_mask expected bool shape {depth0.shape} (as depth0), got "
                       f"{static_mask.dtype} {static_mask.shape}")
  if depth_buffers is not None:
    depth_buffers = np.asarray(depth_buffers)
    expected = (T_CW.shape[0],) + depth0.shape
    if depth_buffers.shape != expected or not np.issubdtype(depth_buffers.dtype, np.floating):
      raise ValueError(f"egomotion_flow: depth_buffers expected floating shape [T, H, W] = {expected}, got "
                       f"{depth_buffers.dtype} {depth_buffers.shape}")
  return depth0, K, T_CW, query_uv, static_mask, depth_buffers, int(width), int(height)


def egomotion_flow(depth0, K, T_CW, *, query_uv=None, static_mask=None, depth_buffers=None,
                   width: int | None = None, height: int | None = None, tol: float = 0.012,
                   window: int = 3) -> ActionFlow:
  """The camera-induced flow of frame 0's static scene as an `ActionFlow` of scene tracks (category 0).

  depth0[H, W] metres; K[3, 3] or [T, 3, 3]; T_CW[T, 4, 4]; query_uv[N, 2] pixels (default: a
  `query_grid` every ~16 px); static_mask[H, W] bool (pixels of the static scene, others excluded);
  depth_buffers[T, H, W] metres for the occlusion test; width/height default to depth0's size and must
  match it. Slots whose query has invalid frame-0 depth or lies outside static_mask are padding.
  """
  depth0, K, T_CW, query_uv, static_mask, depth_buffers, width, height = _check_inputs(
      depth0, K, T_CW, query_uv, static_mask, depth_buffers, width, height)
  if not (np.isfinite(tol) and tol >= 0):
    raise ValueError(f"egomotion_flow: tol expected a finite depth tolerance >= 0 metres, got {tol}")
  if not is_int(window) or window < 1 or window % 2 == 0:
    raise ValueError(f"egomotion_flow: window expected an odd positive integer, got {window!r}")
  uv, visible, category = _flow_arrays(depth0, K, T_CW, query_uv, static_mask, depth_buffers, width=width,
                                       height=height, tol=float(tol), window=int(window))
  return ActionFlow.create(np.asarray(uv, np.float32), np.asarray(visible), np.asarray(category),
                           width=width, height=height, name="egomotion_flow")


@functools.partial(jax.jit, static_argnames=("width", "height", "tol", "window"))
def _flow_arrays(depth0, K, T_CW, query_uv, static_mask, depth_buffers, *, width, height, tol, window):
  """(uv[T, N, 2], visible[T, N], category[N]) of `egomotion_flow`; None mask / buffers are skipped."""
  uv, depth = egomotion_tracks(depth0, K, T_CW, query_uv)
  _, keep = _valid_depth(depth0, query_uv)
  if static_mask is not None:
    on_static, _ = sample_at_pixel(static_mask, query_uv)
    keep = keep & on_static
  visible = keep[None] & (depth > 0) & inside_image(uv, width, height)
  if depth_buffers is not None:
    visible = visible & depth_test(uv, depth, depth_buffers.astype(depth.dtype), tol=tol, window=window)
  category = jnp.where(keep, SCENE, PADDING).astype(jnp.int8)
  # Padding slots keep their query pixel; points behind a camera keep their mirrored projection, masked
  # by `visible`; one that overflowed on a near-zero depth falls back to its query pixel to stay finite.
  uv = jnp.where(jnp.isfinite(uv), uv, query_uv[None].astype(uv.dtype))
  return uv, visible, category


def combine_with_interaction(ego: ActionFlow, interaction: ActionFlow) -> ActionFlow:
  """Egomotion (scene) tracks followed by interaction (embodiment / object) tracks of the same camera."""
  if (ego.width, ego.height) != (interaction.width, interaction.height):
    raise ValueError(f"combine_with_interaction: interaction image size expected {ego.width} x {ego.height} "
                     f"(as ego), got {interaction.width} x {interaction.height}")
  if ego.num_frames != interaction.num_frames:
    raise ValueError(f"combine_with_interaction: interaction T expected {ego.num_frames} (as ego), got "
                     f"{interaction.num_frames}")
  return concat_flows(ego, interaction)
