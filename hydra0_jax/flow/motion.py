"""The motion condition C_motion = (M, g) (paper §2.2 and appendix "Motion-Feature Aggregation").

Tracks are pooled into the causal VAE's latent-frame windows (architecture.md §3 "Latent time"), each track's
source feature h_n is sampled bilinearly from the first latent frame at its frame-0 position, and it
is splatted to every latent frame k with the raw Gaussian weight of Eq. raw_gaussian_weight,

    w_{n,k}(p) = m_{n,0} m_{n,k} exp(-beta |p - x_{n,k}|^2),

keeping the top_k (= 2) largest weights per destination cell. The propagated feature (Eq.
implemented_motion_feature) is the un-normalised sum M_k(p) = sum_{kept n} w h_n, and the presence
gate (Eq. presence_gate) is g_k(p) = clip(sum_{kept n} w, 0, 1). Positions are in the isotropic
normalised coordinates of architecture.md §3, cell (i, j) of an h x w grid sitting at ((2j+1-w)/s, (2i+1-h)/s).

Two implementations of `propagate` agree to ~1e-6 |h|:
- "dense", the reference: the full [K, h, w, N] weight tensor and `jax.lax.top_k`;
- "scatter", the fast path built for every training sample: each track writes only into a static
  window of cells around it (where its weight can reach WEIGHT_FLOOR), and the per-cell top-k is
  a few rounds of `.at[].max` / `.at[].min` scatters, so memory grows with K*N*window, never K*N*h*w.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int, is_real
from hydra0_jax.flow.tracks import OBJECT, to_normalized

# The scatter path drops weights below this; it fixes the splat window (`splat_window_radius`).
WEIGHT_FLOOR = 1e-6
IMPLS = ("scatter", "dense")


def _shape(x) -> tuple[int, ...]:
  return tuple(np.shape(x))


def pool_to_latent(tracks, visible, temporal_stride: int = 4):
  """Pools video-frame tracks into latent frames (architecture.md §3 "Latent time", appendix pooling rule).

  tracks[T, N, 2] (pixels or normalised, it is a mean), visible[T, N] -> (tracks_lat[K, N, 2] float32,
  visible_lat[K, N] bool) with T = 1 + stride (K - 1): latent 0 <- frame 0, latent k >= 1 <- frames
  stride*k - (stride - 1) .. stride*k. A pooled track is visible if any frame of its window is; its
  position is the mean of its visible positions, 0 where none is (masked downstream).
  """
  if not is_int(temporal_stride) or temporal_stride < 1:
    raise ValueError(f"temporal_stride: expected an integer >= 1, got {temporal_stride!r}")
  stride = int(temporal_stride)
  tracks = jnp.asarray(tracks)
  visible = jnp.asarray(visible)
  if tracks.ndim != 3 or tracks.shape[-1] != 2:
    raise ValueError(f"tracks: expected shape [T, N, 2], got {_shape(tracks)}")
  if not jnp.issubdtype(tracks.dtype, jnp.floating):
    raise ValueError(f"tracks: expected a floating dtype, got {tracks.dtype}")
  t, n, _ = tracks.shape
  if visible.shape != (t, n):
    raise ValueError(f"visible: expected shape [T, N] = {(t, n)}, got {_shape(visible)}")
  if t < 1 or (t - 1) % stride:
    raise ValueError(
        f"tracks: expected T = 1 + {stride} (K - 1) frames for temporal_stride {stride} "
        f"(e.g. {1 + stride * max(1, (t - 1) // stride)}), got T = {t}")
  num_latent = 1 + (t - 1) // stride
  tracks = tracks.astype(jnp.float32)
  visible = visible.astype(bool)

  # Frame 0 forms a window of its own (the causal VAE encodes it alone), so prepend it as a window of
  # one frame padded with invisible copies; every window then has `stride` slots.
  first_tracks = jnp.pad(tracks[:1], ((0, stride - 1), (0, 0), (0, 0)))
  first_visible = jnp.pad(visible[:1], ((0, stride - 1), (0, 0)))
  window_tracks = jnp.concatenate([first_tracks, tracks[1:]], axis=0).reshape(num_latent, stride, n, 2)
  window_visible = jnp.concatenate([first_visible, visible[1:]], axis=0).reshape(num_latent, stride, n)

  count = jnp.sum(window_visible, axis=1, dtype=jnp.float32)  # [K, N]
  total = jnp.sum(jnp.where(window_visible[..., None], window_tracks, 0.0), axis=1)  # [K, N, 2]
  pooled_visible = count > 0
  pooled_tracks = jnp.where(pooled_visible[..., None], total / jnp.maximum(count, 1.0)[..., None], 0.0)
  return pooled_tracks, pooled_visible


def only_category(visible, category, keep: int = OBJECT):
  """`visible[..., T, N] & (category[..., N] == keep)`: the condition of one track category only. The
  world action model (paper §2.4) is conditioned on object flow alone (`keep = OBJECT`): embodiment and
  scene tracks become invisible, so they reach neither the splat nor the presence gate."""
  visible, category = jnp.asarray(visible, bool), jnp.asarray(category)
  if visible.ndim < 2 or category.shape != visible.shape[:-2] + visible.shape[-1:]:
    raise ValueError(f"category: expected [..., N] = {visible.shape[:-2] + visible.shape[-1:]} (visible is "
                     f"[..., T, N] = {_shape(visible)}), got {_shape(category)}")
  return visible & (category == keep)[..., None, :]


def _cell_centre(index, num_cells: int, short: int):
  """Normalised coordinate of cell centres along one axis: (2 index + 1 - num_cells) / s (architecture.md §3).

  Both implementations call this, so their weights are computed by the same float32 operations.
  """
  return (2.0 * index.astype(jnp.float32) + (1.0 - num_cells)) / float(short)


def sample_source_features(first_latent, points_norm):
  """Bilinear sample of first_latent[h, w, C] at points_norm[N, 2] -> [N, C] float32.

  Half-cell-centred (align_corners=False): the continuous latent index of x is (x s + w) / 2 - 0.5, and
  each of the four corners that falls outside the grid contributes zero (zero padding).
  """
  latent = jnp.asarray(first_latent).astype(jnp.float32)
  h, w, _ = latent.shape
  short = min(h, w)
  col = (points_norm[..., 0] * short + w) / 2.0 - 0.5
  row = (points_norm[..., 1] * short + h) / 2.0 - 0.5
  # Clipping before the integer cast keeps far-away points from overflowing int32; the clipped
  # corners are still outside the grid, so they still contribute zero.
  col0 = jnp.floor(jnp.clip(col, -2.0, w + 1.0))
  row0 = jnp.floor(jnp.clip(row, -2.0, h + 1.0))
  frac_col, frac_row = col - col0, row - row0
  col0, row0 = col0.astype(jnp.int32), row0.astype(jnp.int32)
  sampled = 0.0
  for d_row, w_row in ((0, 1.0 - frac_row), (1, frac_row)):
    for d_col, w_col in ((0, 1.0 - frac_col), (1, frac_col)):
      r, c = row0 + d_row, col0 + d_col
      inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
      corner = latent[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]  # [N, C]
      sampled = sampled + jnp.where(inside, w_row * w_col, 0.0)[..., None] * corner
  return sampled


def splat_window_radius(beta: float, short_cells: int) -> int:
  """Half-width in cells of the square window where a track's weight can reach WEIGHT_FLOOR.

  exp(-beta d^2) >= floor needs d^2 <= ln(1/floor) / beta = r^2 (normalised units); a cell is 2 / s
  wide, and a cell centre within r s / 2 cells of the point is at most ceil(r s / 2) cells away from
  the cell containing it, per axis. With beta = 220: 4 cells (9 x 9 window) for s = 30, 8 for s = 60.
  """
  radius_norm = math.sqrt(math.log(1.0 / WEIGHT_FLOOR) / float(beta))
  return int(math.ceil(radius_norm * short_cells / 2.0))


def _window_offsets(beta: float, short_cells: int) -> np.ndarray:
  """[D, 2] static (d_row, d_col) offsets from a point's cell that its weight can reach WEIGHT_FLOOR at.

  The square of `splat_window_radius` minus its corners: a point anywhere in its cell is at least
  max(|d| - 0.5, 0) cells from the centre of the cell d away on each axis, so offsets whose nearest
  possible distance exceeds r s / 2 cells can never pass the floor (61 of 81 cells are kept at s = 30, beta = 220).
  """
  radius = splat_window_radius(beta, short_cells)
  reach = math.sqrt(math.log(1.0 / WEIGHT_FLOOR) / float(beta)) * short_cells / 2.0
  reach = reach * (1.0 + 1e-4) + 1e-4  # float32 exp may round a weight just past the boundary up
  span = np.arange(-radius, radius + 1)
  d_row, d_col = (a.reshape(-1) for a in np.meshgrid(span, span, indexing="ij"))
  nearest = np.maximum(np.abs(d_row) - 0.5, 0.0) ** 2 + np.maximum(np.abs(d_col) - 0.5, 0.0) ** 2
  keep = nearest <= reach**2
  return np.stack([d_row[keep], d_col[keep]], axis=-1).astype(np.int32)


def _presence(visible):
  """m_{n,0} m_{n,k} of Eq. raw_gaussian_weight: a track splats only if it is seen at frame 0 and k."""
  return visible[:1] & visible  # [K, N]


@functools.partial(jax.jit, static_argnames=("grid", "beta", "top_k"))
def _splat_dense(values, tracks_norm, visible, grid: tuple[int, int], beta: float, top_k: int):
  h, w = grid
  short = min(h, w)
  centre_x = _cell_centre(jnp.arange(w), w, short)  # [w]
  centre_y = _cell_centre(jnp.arange(h), h, short)  # [h]
  dx2 = (centre_x[None, :, None] - tracks_norm[:, None, :, 0]) ** 2  # [K, w, N]
  dy2 = (centre_y[None, :, None] - tracks_norm[:, None, :, 1]) ** 2  # [K, h, N]
  dist2 = dy2[:, :, None, :] + dx2[:, None, :, :]  # [K, h, w, N]
  weight = jnp.where(_presence(visible)[:, None, None, :], jnp.exp(-beta * dist2), 0.0)
  kept_weight, kept_index = jax.lax.top_k(weight, top_k)  # [K, h, w, top_k]; ties -> lower index
  if values.ndim == 2:  # [N, V]: the same value at every frame
    kept_values = values[kept_index]  # [K, h, w, top_k, V]
  else:
    kept_values = jax.vmap(lambda v, i: v[i])(values, kept_index)
  return jnp.sum(kept_weight[..., None] * kept_values, axis=-2), jnp.sum(kept_weight, axis=-1)


@functools.partial(jax.jit, static_argnames=("grid", "beta", "top_k"))
def _splat_scatter(values, tracks_norm, visible, grid: tuple[int, int], beta: float, top_k: int):
  h, w = grid
  num_latent, num_tracks, _ = tracks_norm.shape
  channels = values.shape[-1]
  short = min(h, w)
  radius = splat_window_radius(beta, short)  # the window's offsets are `_window_offsets`
  num_cells = num_latent * h * w  # flat cell id (k, i, j) -> (k h + i) w + j; num_cells means "drop"

  # The cell containing each pooled point (cell j spans continuous index [j, j + 1)), clipped so that
  # far-away points keep a window that is still entirely off the grid and the int cast cannot overflow.
  col = (tracks_norm[..., 0] * short + w) / 2.0
  row = (tracks_norm[..., 1] * short + h) / 2.0
  home_col = jnp.floor(jnp.clip(col, -radius - 1.0, w + radius + 1.0)).astype(jnp.int32)  # [K, N]
  home_row = jnp.floor(jnp.clip(row, -radius - 1.0, h + radius + 1.0)).astype(jnp.int32)
  offsets = _window_offsets(beta, short)  # [D, 2] static
  rows = home_row[..., None] + offsets[:, 0]  # [K, N, D]
  cols = home_col[..., None] + offsets[:, 1]
  dy2 = (_cell_centre(rows, h, short) - tracks_norm[..., 1:2]) ** 2
  dx2 = (_cell_centre(cols, w, short) - tracks_norm[..., 0:1]) ** 2
  weight = jnp.where(_presence(visible)[..., None], jnp.exp(-beta * (dy2 + dx2)), 0.0)
  in_grid = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
  alive = (in_grid & (weight >= WEIGHT_FLOOR)).reshape(-1)  # [E], E = K N D
  frame = jnp.arange(num_latent, dtype=jnp.int32)[:, None, None]
  cell = ((frame * h + rows) * w + cols).reshape(-1)
  track = jnp.broadcast_to(jnp.arange(num_tracks, dtype=jnp.int32)[None, :, None], weight.shape).reshape(-1)
  # Non-negative float32 weights order like their int32 bit patterns, so the max scatter is an exact
  # integer max (native atomics on GPU) and equality with the winner is bit-exact.
  weight_bits = jax.lax.bitcast_convert_type(weight.reshape(-1), jnp.int32)

  # Running top-k per cell: each round finds the largest remaining weight, breaks ties towards the
  # lower track id (as jax.lax.top_k does), and retires that one entry (a track meets a cell at most
  # once) by zeroing its weight. Dropped entries go to the out-of-range cell id, which mode="drop"
  # discards, so the scatters touch only the ~K N pi r^2 live entries. A cell whose live entries are all
  # retired sees best = 0; its "winner" is then some weight-0 entry, which adds exactly nothing.
  target = jnp.where(alive, cell, num_cells)
  kept_bits, kept_track = [], []
  for round_index in range(top_k):
    best_bits = jnp.zeros(num_cells, jnp.int32).at[target].max(weight_bits, mode="drop")
    is_best = weight_bits == best_bits.at[target].get(mode="fill", fill_value=-1)
    best_track = jnp.full(num_cells, num_tracks, jnp.int32).at[jnp.where(is_best, target, num_cells)].min(
        track, mode="drop")
    kept_bits.append(best_bits)
    kept_track.append(best_track)
    if round_index + 1 < top_k:
      won = is_best & (track == best_track.at[target].get(mode="fill", fill_value=-1))
      weight_bits = jnp.where(won, 0, weight_bits)

  # Cells with fewer than top_k entries keep weight 0 and track id N, which reads a zero value row.
  if values.ndim == 2:  # [N, V]: the same value at every frame
    padded = jnp.concatenate([values, jnp.zeros((1, channels), jnp.float32)], axis=0)
    row = lambda track_id: track_id  # noqa: E731
  else:  # [K, N, V]: row k (N + 1) + n of the flattened, padded values
    padded = jnp.concatenate([values, jnp.zeros((num_latent, 1, channels), jnp.float32)], axis=1).reshape(-1, channels)
    cell_frame = jnp.arange(num_cells, dtype=jnp.int32) // (h * w)  # the frame k of each flat cell
    row = lambda track_id: cell_frame * (num_tracks + 1) + track_id  # noqa: E731
  propagated = jnp.zeros((num_cells, channels), jnp.float32)
  weight_sum = jnp.zeros(num_cells, jnp.float32)
  for bits, track_id in zip(kept_bits, kept_track):
    kept_weight = jax.lax.bitcast_convert_type(bits, jnp.float32)
    propagated = propagated + kept_weight[:, None] * padded[row(track_id)]
    weight_sum = weight_sum + kept_weight
  return propagated.reshape(num_latent, h, w, channels), weight_sum.reshape(num_latent, h, w)


def splat(values, tracks_norm, visible, grid: tuple[int, int], *, beta: float = 220.0, top_k: int = 2,
          impl: str = "scatter"):
  """The top-k Gaussian splat of per-frame track values onto an h x w grid of cells (the weights of Eq.
  raw_gaussian_weight): (sum_{kept n} w_{n,k}(p) values[k, n] `[K, h, w, V]`, sum_{kept n} w_{n,k}(p) `[K, h, w]`,
  unclipped), float32. values `[K, N, V]`, or `[N, V]` for one value per track at every frame; tracks_norm
  `[K, N, 2]` normalised, visible `[K, N]`; grid, beta, top_k static. `propagate` splats the first frame's
  features (`[N, C]`, the same for every k); `flow.warp` the tracks' displacements (`[K, N, 2]`). Single sample;
  batch with jax.vmap."""
  values, tracks_norm, visible = jnp.asarray(values), jnp.asarray(tracks_norm), jnp.asarray(visible)
  lead = tracks_norm.shape[:2] if values.ndim == 3 else tracks_norm.shape[1:2]
  if values.ndim not in (2, 3) or values.shape[:-1] != lead:
    raise ValueError(f"values: expected [K, N, V] or [N, V] with [K, N] = {_shape(tracks_norm)[:2]} (tracks_norm), "
                     f"got {_shape(values)}")
  h, w = (int(x) for x in grid)
  _check_propagate_inputs(jnp.zeros((h, w, 1), jnp.float32), tracks_norm, visible, beta, top_k, impl)
  num_latent, num_tracks, _ = tracks_norm.shape
  if num_tracks == 0:
    return jnp.zeros((num_latent, h, w, values.shape[-1]), jnp.float32), jnp.zeros((num_latent, h, w), jnp.float32)
  args = (values.astype(jnp.float32), tracks_norm.astype(jnp.float32), visible.astype(bool))
  if impl == "dense":
    # lax.top_k needs k <= N; the extra slots would hold nothing anyway.
    return _splat_dense(*args, grid=(h, w), beta=float(beta), top_k=min(int(top_k), num_tracks))
  return _splat_scatter(*args, grid=(h, w), beta=float(beta), top_k=int(top_k))


def _check_propagate_inputs(first_latent, tracks_norm, visible, beta, top_k, impl) -> None:
  """Static checks only (shapes, dtypes, options): they hold for tracers too, so they cost nothing in jit."""
  if first_latent.ndim != 3 or 0 in first_latent.shape[:2]:
    raise ValueError(f"first_latent: expected shape [h, w, C] with h, w >= 1, got {_shape(first_latent)}")
  if not jnp.issubdtype(first_latent.dtype, jnp.floating):
    raise ValueError(f"first_latent: expected a floating dtype (float32 or bfloat16), got {first_latent.dtype}")
  if tracks_norm.ndim != 3 or tracks_norm.shape[-1] != 2 or tracks_norm.shape[0] < 1:
    raise ValueError(f"tracks_norm: expected shape [K, N, 2] with K >= 1, got {_shape(tracks_norm)}")
  if not jnp.issubdtype(tracks_norm.dtype, jnp.floating):
    raise ValueError(f"tracks_norm: expected a floating dtype, got {tracks_norm.dtype}")
  if visible.shape != tracks_norm.shape[:2]:
    raise ValueError(f"visible: expected shape [K, N] = {tracks_norm.shape[:2]}, got {_shape(visible)}")
  if not is_real(beta) \
      or not math.isfinite(beta) or beta <= 0:
    raise ValueError(f"beta: expected a finite Python number > 0 (it fixes the splat window), got {beta!r}")
  if not is_int(top_k) or top_k < 1:
    raise ValueError(f"top_k: expected an integer >= 1, got {top_k!r}")
  if impl not in IMPLS:
    raise ValueError(f"impl: expected one of {IMPLS}, got {impl!r}")


def propagate(first_latent, tracks_norm, visible, *, beta: float = 220.0, top_k: int = 2, impl: str = "scatter"):
  """C_motion = (M[K, h, w, C], g[K, h, w]) from pooled tracks (Eqs. raw_gaussian_weight,
  implemented_motion_feature, presence_gate), for all K latent frames including k = 0.

  first_latent[h, w, C] (float32 or bf16, computed in float32), tracks_norm[K, N, 2] in architecture.md §3
  normalised coordinates, visible[K, N] (nonzero = visible). beta and top_k are static Python values.
  Single sample; batch with jax.vmap. impl="dense" is the reference, "scatter" the fast path.
  """
  first_latent, tracks_norm, visible = jnp.asarray(first_latent), jnp.asarray(tracks_norm), jnp.asarray(visible)
  _check_propagate_inputs(first_latent, tracks_norm, visible, beta, top_k, impl)
  h, w, channels = first_latent.shape
  num_latent, num_tracks, _ = tracks_norm.shape
  if num_tracks == 0:
    return (jnp.zeros((num_latent, h, w, channels), jnp.float32), jnp.zeros((num_latent, h, w), jnp.float32))
  features = sample_source_features(first_latent.astype(jnp.float32), tracks_norm[0].astype(jnp.float32))  # h_n [N, C]
  propagated, weight = splat(features, tracks_norm, visible, (h, w), beta=beta, top_k=top_k, impl=impl)
  return propagated, jnp.clip(weight, 0.0, 1.0)


def motion_condition(first_latent, flow_tracks_px, flow_visible, *, width: int, height: int,
                     temporal_stride: int = 4, beta: float = 220.0, top_k: int = 2, impl: str = "scatter"):
  """Pixel tracks[T, N, 2] of a width x height video -> C_motion = (M[K, h, w, C], g[K, h, w]).

  Normalises (architecture.md §3), pools into latent frames (`pool_to_latent`) and splats (`propagate`).
  """
  if int(width) <= 0 or int(height) <= 0:
    raise ValueError(f"motion_condition: expected positive width and height, got width={width} height={height}")
  flow_tracks_px = jnp.asarray(flow_tracks_px)
  if flow_tracks_px.ndim != 3 or flow_tracks_px.shape[-1] != 2:
    raise ValueError(f"flow_tracks_px: expected shape [T, N, 2], got {_shape(flow_tracks_px)}")
  tracks_norm = to_normalized(flow_tracks_px.astype(jnp.float32), int(width), int(height))
  pooled_tracks, pooled_visible = pool_to_latent(tracks_norm, flow_visible, temporal_stride)
  return propagate(first_latent, pooled_tracks, pooled_visible, beta=beta, top_k=top_k, impl=impl)


def warp_prior(motion_condition, first_latent) -> jax.Array:
  """The change `[B, K, h, w, C]` the action flow implies (models/world.py `WorldModel.prior = "warp"`), relative to the
  first frame's own splat: W_k = (M_k - g_k Z_0) - (M_0 - g_0 Z_0), so W_0 = 0.

  M_k - g_k Z_0 replaces Z_0 by the features carried to where the tracks are at frame k. Its frame-0
  value is not zero: the splat of features sampled at the tracks' own positions is a blurred, top-k copy
  of Z_0 on every cell it covers, so with dense tracks (flow mode "all": the scene's tracks cover most of
  the image) the uncorrected prior blurs a static scene (-2.5 dB PSNR against the first frame held still
  on the built-in `small` corpus, docs/results.md). Subtracting the frame-0 value makes a track that does
  not move imply exactly no change, and leaves the carried features' motion."""
  m, g = motion_condition
  first = jnp.asarray(first_latent, jnp.float32)[:, None]
  replaced = jnp.asarray(m, jnp.float32) - g[..., None] * first  # M_k + (1 - g_k) Z_0 - Z_0
  return replaced - replaced[:, :1]
