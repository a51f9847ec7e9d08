"""The video-only action-flow route (paper §2.1 "Video-only construction", appendix "Action Flow
Construction Details"): tracks + visibility from a point tracker, labelled by embodiment/object masks.

The paper tracks with AllTracker and grounds the tracks with SAM masks. Tracker outputs are imported
from `.npy` / `.npz` files (no pickle) in CoTracker's or AllTracker's layout; both trackers put pixel
centres on integers, so coordinates are shifted by +0.5 into architecture.md §3's corner-origin convention.
A weight-free pyramidal Lucas-Kanade tracker (OpenCV, forward-backward checked; flow/tracker.py) is the
fallback when no tracker weights are at hand. `resample_time` / `resize` bring tracks to the training rate and size
(480p, 16 fps, architecture.md §1.10); `label_by_masks` assigns categories from the frame-0 point.
File keys, thresholds and the choices made here are documented in docs/tracks_import.md.

Import and export run on the host (numpy); `resample_time`, `resize` and the
labelling arithmetic are jnp with static shapes.
"""

from __future__ import annotations

import os
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import NPY_LOCK, write_npz
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, PADDING, SCENE, ActionFlow, validate_flow

# CoTracker's online predictor and evaluation threshold vis * conf at 0.6; its offline predictor
# thresholds sigmoid(vis) alone at 0.9. AllTracker's TAP-Vid evaluation uses vis * conf at 0.6.
VIS_CONF_THRESHOLD = 0.6
VIS_ONLY_THRESHOLD = 0.9
NATIVE_LAYOUT = "hydra0_flow_v1"
# Key aliases: our short names first, then the variable names used in the trackers' own code.
_KEYS = {
    "tracks": ("tracks", "pred_tracks"),
    "visibility": ("visibility", "pred_visibility"),
    "confidence": ("confidence", "pred_confidence"),
    "flows": ("flows", "flows_e"),
    "visconf": ("visconf", "visconf_maps_e"),
}


# ----------------------------------------------------------------------------------------- import


def load_tracks(path, *, layout: str = "auto", width: int | None = None, height: int | None = None,
                threshold: float | None = None, visibility_path=None, grid: tuple[int, int] = (128, 128),
                sampling: str = "bilinear", points=None) -> ActionFlow:
  """Reads tracks from a file into an `ActionFlow` (category 0 scene until labelled).

  layout: "cotracker" (tracks [T, N, 2] or [1, T, N, 2] + visibility, optional confidence),
  "alltracker" (dense flows / visconf [T, 2, H, W], sampled on a `grid` = (rows, cols) of cell centres
  with `sampling` "bilinear" or "nearest"), "native" (what `save_tracks` writes) or "auto" (by key).
  width/height: the video size; required for CoTracker files that do not store it, checked otherwise.
  threshold: visibility threshold; None means 0.6 on vis * conf (0.9 on vis alone for CoTracker
  probabilities without confidence). visibility_path: a `.npy` of visibility for a `.npy` tracks file.
  points: AllTracker only: `[N, 2]` frame-0 positions (architecture.md §3 pixels) to sample the dense flows at instead
  of the `grid` (e.g. the query points of an evaluation, eval/tracking.py `ImportedTracks`).
  """
  source = os.fspath(path)
  arrays = _read_arrays(source)
  if visibility_path is not None:
    if "visibility" in arrays:
      raise ValueError(f"{source}: visibility given both in the file and as visibility_path={visibility_path}")
    if not os.fspath(visibility_path).endswith(".npy"):
      raise ValueError(f"visibility_path: expected a .npy file of one array, got {visibility_path}")
    arrays["visibility"] = _read_arrays(os.fspath(visibility_path))["tracks"]
  if layout == "auto":
    layout = ("native" if "layout" in arrays or "category" in arrays
              else "alltracker" if "flows" in arrays else "cotracker")
  if layout == "native":
    return _native_flow(arrays, source, width, height)
  if layout == "cotracker":
    return _cotracker_flow(arrays, source, width, height, threshold)
  if layout == "alltracker":
    return _alltracker_flow(arrays, source, width, height, threshold, grid, sampling, points)
  raise ValueError(f"layout: expected 'cotracker', 'alltracker', 'native' or 'auto', got {layout!r}")


def save_tracks(path, flow: ActionFlow) -> None:
  """Writes our native `.npz` (tracks, visible, category, width, height, layout) atomically: a temporary
  file in the same folder, then `os.replace` (files.write_npz), so readers never see a half-written file."""
  target = os.fspath(path)
  arrays = dict(tracks=np.asarray(flow.tracks, np.float32), visible=np.asarray(flow.visible, bool),
                category=np.asarray(flow.category, np.int8), width=np.int64(flow.width),
                height=np.int64(flow.height), layout=np.str_(NATIVE_LAYOUT))
  validate_flow(arrays["tracks"], arrays["visible"], arrays["category"], width=flow.width,
                height=flow.height, name=target)
  write_npz(target, **arrays)


def _read_arrays(source: str) -> dict[str, np.ndarray]:
  """`.npy` -> {"tracks": array}; `.npz` -> its arrays under canonical names. Never unpickles."""
  with NPY_LOCK:  # numpy's header parse is not thread-safe on Python 3.11 (files.py)
    try:
      loaded = np.load(source, allow_pickle=False)
    except ValueError as err:  # object arrays need pickle, which we refuse
      raise ValueError(f"{source}: expected plain numeric arrays (no pickle), got: {err}") from None
    if isinstance(loaded, np.ndarray):
      return {"tracks": loaded}
    with loaded:
      raw = {key: loaded[key] for key in loaded.files}
  arrays = {}
  for key, value in raw.items():
    canonical = next((name for name, aliases in _KEYS.items() if key in aliases), key)
    if canonical in arrays:
      raise ValueError(f"{source}: field {canonical!r} given twice (keys {_KEYS[canonical]})")
    arrays[canonical] = value
  return arrays


def _field(arrays, source: str, key: str, description: str) -> np.ndarray:
  if key not in arrays:
    raise ValueError(f"{source}: missing field {key!r} ({description}); found keys {sorted(arrays)}")
  return np.asarray(arrays[key])


def require_finite(value: np.ndarray, source: str, key: str) -> np.ndarray:
  if not np.issubdtype(value.dtype, np.number):
    raise ValueError(f"{source}:{key}: expected a numeric array, got dtype {value.dtype}")
  bad = ~np.isfinite(value)
  if bad.any():
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(f"{source}:{key}: expected finite values, got {value[index]} at index {index}")
  return value


def _probabilities(value: np.ndarray, source: str, key: str) -> np.ndarray:
  value = require_finite(value, source, key)  # no dtype copy: dense AllTracker maps are large
  if value.min() < 0 or value.max() > 1:
    raise ValueError(f"{source}:{key}: expected probabilities in [0, 1] (sigmoid applied), "
                     f"got range [{value.min()}, {value.max()}]")
  return value


def _image_size(arrays, source: str, width, height, found: tuple[int, int] | None) -> tuple[int, int]:
  """Reconciles the size stored in (or implied by) the file with the caller's width/height."""
  if found is None and "width" in arrays and "height" in arrays:
    found = (int(arrays["width"]), int(arrays["height"]))
  if found is None:
    if width is None or height is None:
      raise ValueError(f"{source}: width/height: the file does not record the video size; expected "
                       f"width= and height= arguments, got width={width} height={height}")
    return int(width), int(height)
  for name, given, stored in (("width", width, found[0]), ("height", height, found[1])):
    if given is not None and int(given) != stored:
      raise ValueError(f"{source}: {name}: expected {stored} (from the file), got {given}")
  return found


def _native_flow(arrays, source, width, height) -> ActionFlow:
  if "layout" in arrays and str(arrays["layout"]) != NATIVE_LAYOUT:
    raise ValueError(f"{source}:layout: expected {NATIVE_LAYOUT!r}, got {str(arrays['layout'])!r}")
  tracks = require_finite(_field(arrays, source, "tracks", "[T, N, 2] float pixels"), source, "tracks")
  visible = _field(arrays, source, "visible", "[T, N] bool")
  category = _field(arrays, source, "category", "[N] int8")
  for key in ("width", "height"):
    _field(arrays, source, key, "image size in pixels")
  size = _image_size(arrays, source, width, height, None)
  return ActionFlow.create(tracks, visible, category, width=size[0], height=size[1], name=source)


def _per_point(value: np.ndarray, source: str, key: str, t: int, n: int) -> np.ndarray:
  """Accepts [T, N], [1, T, N], [T, N, 1] and [1, T, N, 1] (CoTracker's README documents B T N 1)."""
  if value.shape not in {(t, n), (1, t, n), (t, n, 1), (1, t, n, 1)}:
    raise ValueError(f"{source}:{key}: expected shape [T, N] = {(t, n)} (optionally with batch 1 or a "
                     f"trailing 1), got {value.shape}")
  return value.reshape(t, n)


def _cotracker_flow(arrays, source, width, height, threshold) -> ActionFlow:
  tracks = _field(arrays, source, "tracks", "[T, N, 2] or [1, T, N, 2] (x, y) pixels")
  if tracks.ndim == 4 and tracks.shape[0] == 1:
    tracks = tracks[0]
  if tracks.ndim != 3 or tracks.shape[-1] != 2:
    raise ValueError(f"{source}:tracks: expected shape [T, N, 2] or [1, T, N, 2], got {tracks.shape}")
  tracks = require_finite(tracks, source, "tracks").astype(np.float64)
  t, n, _ = tracks.shape
  vis = _per_point(_field(arrays, source, "visibility", "[T, N] bool or probabilities"), source,
                   "visibility", t, n)
  if np.issubdtype(vis.dtype, np.integer) and np.isin(vis, (0, 1)).all():
    vis = vis.astype(bool)
  if vis.dtype == np.bool_:
    if "confidence" in arrays:
      raise ValueError(f"{source}:confidence: expected visibility probabilities to combine it with, "
                       f"got boolean visibility")
    visible = vis
  else:
    vis = _probabilities(vis, source, "visibility")
    if "confidence" in arrays:
      conf = _probabilities(_per_point(np.asarray(arrays["confidence"]), source, "confidence", t, n),
                            source, "confidence")
      visible = vis * conf > (VIS_CONF_THRESHOLD if threshold is None else threshold)
    else:
      visible = vis > (VIS_ONLY_THRESHOLD if threshold is None else threshold)
  size = _image_size(arrays, source, width, height, None)
  # CoTracker's (x, y) put the centre of pixel (i, j) at (j, i); ours at (j + 0.5, i + 0.5).
  return ActionFlow.create((tracks + 0.5).astype(np.float32), visible, np.zeros(n, np.int8),
                           width=size[0], height=size[1], name=source)


def _dense_maps(arrays, source: str, key: str) -> np.ndarray:
  maps = _field(arrays, source, key, "[T, 2, H, W]")
  if maps.ndim == 5 and maps.shape[0] == 1:
    maps = maps[0]
  if maps.ndim != 4 or maps.shape[1] != 2:
    raise ValueError(f"{source}:{key}: expected shape [T, 2, H, W] or [1, T, 2, H, W], got {maps.shape}")
  return maps


def _alltracker_flow(arrays, source, width, height, threshold, grid, sampling, points=None) -> ActionFlow:
  flows = require_finite(_dense_maps(arrays, source, "flows"), source, "flows")
  visconf = _dense_maps(arrays, source, "visconf")
  if visconf.shape != flows.shape:
    raise ValueError(f"{source}:visconf: expected the shape of flows {flows.shape}, got {visconf.shape}")
  visconf = _probabilities(visconf, source, "visconf")
  h, w = flows.shape[2:]
  size = _image_size(arrays, source, width, height, (w, h))
  if points is None:
    rows, cols = grid_shape(grid)
    query = grid_points(h, w, rows, cols)
  else:
    query = np.asarray(points, np.float64)
    if query.ndim != 2 or query.shape[-1] != 2 or not np.isfinite(query).all():
      raise ValueError(f"points: expected finite [N, 2] (x, y) pixels to sample {source} at, got shape "
                       f"{query.shape}")
  corners = _corner_weights(query, w, h, sampling)
  flow_at = sum(weight[None, None] * flows[:, :, yi, xi] for yi, xi, weight in corners)  # [T, 2, N]
  # The product is sampled (not vis and conf separately), matching the per-pixel vis * conf rule.
  vis_conf = sum(weight[None] * visconf[:, 0, yi, xi] * visconf[:, 1, yi, xi] for yi, xi, weight in corners)
  tracks = query[None] + np.transpose(flow_at, (0, 2, 1))
  visible = vis_conf > (VIS_CONF_THRESHOLD if threshold is None else threshold)
  return ActionFlow.create(tracks.astype(np.float32), visible, np.zeros(len(query), np.int8),
                           width=size[0], height=size[1], name=source)


def grid_shape(grid) -> tuple[int, int]:
  rows, cols = (int(g) for g in grid)
  if rows < 1 or cols < 1:
    raise ValueError(f"grid: expected (rows, cols) >= 1, got {tuple(grid)}")
  return rows, cols


def grid_points(height: int, width: int, rows: int, cols: int) -> np.ndarray:
  """[rows * cols, 2] row-major cell centres `((j + 0.5) W / cols, (i + 0.5) H / rows)` in our pixels."""
  v, u = np.meshgrid((np.arange(rows) + 0.5) * height / rows, (np.arange(cols) + 0.5) * width / cols,
                     indexing="ij")
  return np.stack([u.ravel(), v.ravel()], -1)


def _corner_weights(uv: np.ndarray, width: int, height: int, sampling: str):
  """[(row index, column index, weight)] to sample an integer-centred map at our continuous points."""
  if sampling == "nearest":  # the pixel that contains the point
    xi = np.clip(np.floor(uv[:, 0]), 0, width - 1).astype(np.int64)
    yi = np.clip(np.floor(uv[:, 1]), 0, height - 1).astype(np.int64)
    return [(yi, xi, np.ones(len(uv)))]
  if sampling != "bilinear":
    raise ValueError(f"sampling: expected 'bilinear' or 'nearest', got {sampling!r}")
  # Map samples sit on pixel centres, i.e. at integer coordinates after the -0.5 shift; edges clamp.
  x = np.clip(uv[:, 0] - 0.5, 0, width - 1)
  y = np.clip(uv[:, 1] - 0.5, 0, height - 1)
  x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
  x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
  ax, ay = x - x0, y - y0
  return [(y0, x0, (1 - ax) * (1 - ay)), (y0, x1, ax * (1 - ay)), (y1, x0, (1 - ax) * ay), (y1, x1, ax * ay)]


# -------------------------------------------------------------------------------- resample / resize


def resample_time(flow: ActionFlow, src_fps: float, dst_fps: float, *, num_frames: int | None = None
                  ) -> ActionFlow:
  """Re-times tracks: target frame j sits at time j / dst_fps, between source frames i and i + 1.

  Positions interpolate linearly between the two neighbouring source frames; a target frame is visible
  only if both neighbours are (or, exactly on a source frame, if that frame is). The source covers
  [0, (T - 1) / src_fps]: by default the output is truncated to the target frames inside it; asking for
  more `num_frames` than fit is a ValueError (no extrapolation).
  """
  for name, fps in (("src_fps", src_fps), ("dst_fps", dst_fps)):
    if not np.isfinite(fps) or fps <= 0:
      raise ValueError(f"resample_time: {name} expected a positive frame rate, got {fps}")
  ratio = float(src_fps) / float(dst_fps)
  last = flow.num_frames - 1
  # A tiny tolerance so that e.g. 81 frames at 30 fps give exactly 43 frames at 16 fps despite rounding.
  available = int(np.floor(last / ratio + 1e-9)) + 1
  if num_frames is None:
    num_frames = available
  if not 1 <= num_frames <= available:
    raise ValueError(f"resample_time: num_frames expected 1..{available} (source {flow.num_frames} frames "
                     f"at {src_fps} fps -> {dst_fps} fps), got {num_frames}")
  position = np.arange(num_frames) * ratio  # in source frames
  nearest = np.round(position)
  position = np.where(np.abs(position - nearest) < 1e-9, nearest, position)
  before = np.minimum(np.floor(position).astype(np.int64), last)
  after = np.minimum(before + 1, last)
  alpha = position - before
  on_frame = alpha == 0
  after = np.where(on_frame, before, after)  # exactly on a source frame: only that frame counts
  alpha_j = jnp.asarray(alpha, jnp.float32)[:, None, None]
  tracks = (1 - alpha_j) * flow.tracks[before] + alpha_j * flow.tracks[after]
  visible = flow.visible[before] & flow.visible[after]
  return flow.replace(tracks=tracks, visible=visible)


def resize(flow: ActionFlow, width: int, height: int) -> ActionFlow:
  """Rescales to a new image size: u * W'/W, v * H'/H (exact for corner-origin continuous pixels)."""
  if int(width) <= 0 or int(height) <= 0:
    raise ValueError(f"resize: expected positive width and height, got width={width} height={height}")
  scale = jnp.asarray([width / flow.width, height / flow.height], jnp.float32)
  return flow.replace(tracks=flow.tracks * scale, width=int(width), height=int(height))


# ------------------------------------------------------------------------------------------ labels


def label_by_masks(flow: ActionFlow, embodiment_mask=None, object_mask=None) -> ActionFlow:
  """Categories from frame-0 masks (paper §2.1: tracks segmented by grounded embodiment/object masks).

  A track takes the label of the mask containing its frame-0 point, pixel (floor(v0), floor(u0)):
  embodiment wins over object; otherwise scene. Tracks invisible (or outside the image) at frame 0 are
  scene; padding stays padding. Masks are [H, W] bool; `object_mask` may also be an integer instance
  map (labels > 0 are objects). Either mask may be None (that pool is empty).
  """
  masks = []
  for name, mask in (("embodiment_mask", embodiment_mask), ("object_mask", object_mask)):
    if mask is None:
      masks.append(jnp.zeros((flow.height, flow.width), bool))
      continue
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.shape != (flow.height, flow.width):
      raise ValueError(f"label_by_masks: {name} expected the flow's size {flow.height}x{flow.width} "
                       f"(height x width), got shape {mask.shape}")
    if mask.dtype != np.bool_ and not (name == "object_mask" and np.issubdtype(mask.dtype, np.integer)):
      raise ValueError(f"label_by_masks: {name} expected dtype bool"
                       f"{' or an integer label map' if name == 'object_mask' else ''}, got {mask.dtype}")
    masks.append(jnp.asarray(mask > 0))
  return flow.replace(category=_categories(flow, *masks))


def _categories(flow: ActionFlow, embodiment, objects):
  """jnp core of `label_by_masks`: gathers both masks at each track's frame-0 pixel."""
  start = flow.tracks[0]
  col = jnp.floor(start[:, 0]).astype(jnp.int32)
  row = jnp.floor(start[:, 1]).astype(jnp.int32)
  inside = (col >= 0) & (col < flow.width) & (row >= 0) & (row < flow.height)
  col, row = jnp.clip(col, 0, flow.width - 1), jnp.clip(row, 0, flow.height - 1)
  seen = inside & flow.visible[0]
  category = jnp.where(seen & objects[row, col], OBJECT, SCENE)
  category = jnp.where(seen & embodiment[row, col], EMBODIMENT, category)
  return jnp.where(flow.valid, category, PADDING).astype(jnp.int8)
