"""Full-reference video metrics and track end-point error (paper §4 "Metrics" and Table
tab:checkpoint_eval; architecture.md §1.9): PSNR, SSIM, and the gripper / robot / object EPE.

Conventions (fixed here because papers differ, notes data_eval.md §3.4 and §2.4):
- Videos are `[..., T, H, W, C]`: float in [-1, 1] (architecture.md §3, `data_range=2`) or uint8
  (`data_range=255`). Every metric is computed per frame (`VideoScore.per_frame[..., T]`) and then
  averaged over frames (`VideoScore.mean[...]`, the mean of the per-frame values).
- PSNR = 10 log10(R^2 / MSE), MSE over H, W and C of one frame. Identical frames have MSE 0 and an
  infinite PSNR; it is capped at `max_db` (100 dB by default, so that frame and clip means stay finite;
  `max_db=None` keeps inf). 100 dB is far above anything a generated frame reaches (8-bit rounding alone
  costs ~59 dB), and below it nothing is changed.
- SSIM is Wang et al. (2004): an 11x11 Gaussian window of sigma 1.5 (normalised, the taps of
  `scipy.ndimage.gaussian_filter(sigma=1.5, truncate=3.5)`), K1 = 0.01, K2 = 0.03, population
  (co)variances, computed per RGB channel and averaged over the channels, and averaged over the "valid"
  region only (5-pixel border dropped), i.e. scikit-image's
  `structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, channel_axis=-1,
  data_range=R)`. SSIM's luminance term is not shift-invariant, so the value that means black is fixed:
  images are shifted by `-low` first, with `low` = 0 for uint8 and -1 for float videos in the [-1, 1]
  model range (R = 2), so SSIM of a [-1, 1] video equals SSIM of its uint8 frames (up to the rounding to
  8 bits); other float ranges must say their `low`. `low=0.0` reproduces scikit-image on raw inputs.
- EPE is the Euclidean distance between predicted and reference tracks in pixels, averaged over the
  point-frames visible in the reference, frames >= `from_frame` (1 by default: frame 0 is where the
  tracker was started on the reference, so it is exact by construction), per category pool. Each pool
  also reports its EPE at 480p: the distance times 480 / min(W, H), i.e. what the error would be after
  the aspect-preserving resize to the paper's 480-pixel short side (architecture.md §1.10, 480x832); for a
  non-uniform resize the short-side factor is an approximation.
- EPE pools (`DEFAULT_CATEGORIES`): "gripper" is the paper's gripper EPE (§4 "Metrics", Table
  tab:checkpoint_eval "Grip. EPE"): the embodiment tracks on an end effector, i.e. flagged in the
  per-track `end_effector` mask (docs/data_format.md, tracks.npz `end_effector`; the built-in corpus
  flags the gripper / hand / tool subtree of each effector). "robot" is every embodiment track (links,
  gripper or hand: what the paper's embodiment flow covers, §2.1), "object" every object track. Pools
  name category ids plus the pseudo-id `END_EFFECTOR` (3, "embodiment and flagged end_effector"); without
  a mask (data written before the flag existed) the default pools are robot and object only.

All three are jnp functions with static shapes (jit and vmap freely); validation looks only at shapes,
dtypes and Python arguments, so it also runs under tracing.
"""

from __future__ import annotations

import functools
import numbers
import types
from typing import Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int, is_real
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, SCENE

SSIM_SIGMA = 1.5
SSIM_TRUNCATE = 3.5  # scipy.ndimage's truncate that gives radius int(3.5 * 1.5 + 0.5) = 5: 11 taps
SSIM_K1, SSIM_K2 = 0.01, 0.03
DEFAULT_MAX_DB = 100.0
EVAL_SHORT_SIDE = 480  # the paper's 480p evaluation resolution (short side)
# A pool id beside the track categories (never a category itself): embodiment tracks flagged as lying on
# an end effector (the gripper of paper §4's gripper EPE).
END_EFFECTOR = 3
POOL_IDS = {SCENE: "scene", EMBODIMENT: "embodiment", OBJECT: "object", END_EFFECTOR: "end effector"}
DEFAULT_CATEGORIES: Mapping[str, tuple[int, ...]] = types.MappingProxyType(
    {"gripper": (END_EFFECTOR,), "robot": (EMBODIMENT,), "object": (OBJECT,)})
# The default pools when the data carry no end-effector flags: no gripper pool.
ROBOT_ONLY_CATEGORIES: Mapping[str, tuple[int, ...]] = types.MappingProxyType(
    {"robot": (EMBODIMENT,), "object": (OBJECT,)})


class VideoScore(NamedTuple):
  """A per-frame metric and its mean over frames."""

  per_frame: jax.Array  # [..., T]
  mean: jax.Array  # [...]


class EPE(NamedTuple):
  """End-point error of one category pool (NaN means when `count` is 0)."""

  epe: jax.Array  # [...] mean distance in pixels of the evaluated resolution
  epe_480p: jax.Array  # [...] the same, rescaled to a 480-pixel short side
  count: jax.Array  # [...] int32 point-frames averaged over
  points: jax.Array  # [...] int32 tracks with at least one counted point-frame


# ------------------------------------------------------------------------------------ validation


def _check_range(name: str, value, *, dtype) -> float:
  if not is_real(value) or not np.isfinite(value) or value <= 0:
    raise ValueError(f"{name}: expected a positive finite Python number, got {value!r}")
  if dtype == np.uint8 and float(value) != 255.0:
    raise ValueError(f"{name}: expected 255 for uint8 videos, got {value!r}")
  return float(value)


def _check_videos(a, b, *, min_size: int = 1):
  """The pair must be [..., T, H, W, C] of one shape and one dtype, uint8 or floating."""
  a, b = jnp.asarray(a), jnp.asarray(b)
  if a.shape != b.shape:
    raise ValueError(f"b: expected the shape of a {a.shape}, got {b.shape}")
  if a.dtype != b.dtype:
    raise ValueError(f"b: expected the dtype of a {a.dtype}, got {b.dtype}")
  if a.ndim < 4:
    raise ValueError(f"a: expected videos [..., T, H, W, C], got shape {a.shape}")
  if a.dtype != jnp.uint8 and not jnp.issubdtype(a.dtype, jnp.floating):
    raise ValueError(f"a: expected dtype uint8 or floating, got {a.dtype}")
  h, w = a.shape[-3:-1]
  if h < min_size or w < min_size:
    raise ValueError(f"a: expected frames of at least {min_size}x{min_size} pixels (the SSIM window), "
                     f"got {h}x{w} (H x W)")
  return a, b


def _as_float(x) -> jax.Array:
  # float32 is exact for uint8 values; float64 inputs (x64 enabled) keep their precision.
  return x.astype(jnp.float32) if x.dtype == jnp.uint8 or x.dtype.itemsize < 4 else x


def _frame_mean(x) -> jax.Array:
  """Mean over [H, W, C] in two stages (rows, then the frame) so float32 sums stay short."""
  return jnp.mean(jnp.mean(x, axis=(-2, -1)), axis=-1)


def _score(per_frame) -> VideoScore:
  return VideoScore(per_frame=per_frame, mean=jnp.mean(per_frame, axis=-1))


# ------------------------------------------------------------------------------------------ PSNR


def psnr(a, b, *, data_range: float = 2.0, max_db: float | None = DEFAULT_MAX_DB) -> VideoScore:
  """PSNR in dB of videos `[..., T, H, W, C]`, per frame and its mean over frames.

  data_range: R, 2.0 for [-1, 1] videos, 255 for uint8 (required then). max_db: the cap for identical
  frames (MSE 0 gives inf); None keeps inf.
  """
  a, b = _check_videos(a, b)
  r = _check_range("data_range", data_range, dtype=a.dtype)
  if max_db is not None:
    max_db = _check_range("max_db", max_db, dtype=None)
  diff = _as_float(a) - _as_float(b)
  mse = _frame_mean(diff * diff)
  # log10(0) = -inf gives +inf here, and the cap turns it into max_db without any NaN.
  db = 20.0 * np.log10(r) - 10.0 * jnp.log10(mse)
  if max_db is not None:
    db = jnp.minimum(db, max_db)
  return _score(db)


# ------------------------------------------------------------------------------------------ SSIM


def gaussian_taps(sigma: float = SSIM_SIGMA, truncate: float = SSIM_TRUNCATE) -> np.ndarray:
  """The normalised 1D Gaussian of scipy.ndimage (radius int(truncate sigma + 0.5)), float64."""
  radius = int(truncate * sigma + 0.5)
  x = np.arange(-radius, radius + 1, dtype=np.float64)
  taps = np.exp(-0.5 * (x / sigma) ** 2)
  return taps / taps.sum()


def _filter_valid(x, taps: np.ndarray) -> jax.Array:
  """Separable "valid" correlation of x[..., H, W, C] with taps along H and W: [..., H-k+1, W-k+1, C].

  A sum of k shifted slices per axis: exact in structure (no padding mode to match), and the symmetric
  Gaussian makes correlation and convolution the same thing.
  """
  k = len(taps)
  h = x.shape[-3] - k + 1
  x = sum(float(t) * x[..., i:i + h, :, :] for i, t in enumerate(taps))
  w = x.shape[-2] - k + 1
  return sum(float(t) * x[..., :, i:i + w, :] for i, t in enumerate(taps))


def ssim(a, b, *, data_range: float = 2.0, low: float | None = None) -> VideoScore:
  """SSIM (Wang et al. 2004, scikit-image's Gaussian variant; module docstring) of videos
  `[..., T, H, W, C]` with H, W >= 11, channel-averaged, per frame and its mean over frames.

  data_range: R, 2.0 for [-1, 1] videos, 255 for uint8. low: the value that means black (subtracted
  before SSIM); None means 0 for uint8 and -1 for floats with R = 2 (any other float range must pass it).
  """
  taps = gaussian_taps()
  a, b = _check_videos(a, b, min_size=len(taps))
  r = _check_range("data_range", data_range, dtype=a.dtype)
  if low is None and a.dtype != jnp.uint8 and r != 2.0:
    raise ValueError(f"low: expected the value of black for float videos of data_range {r} (None means "
                     f"-1 only for the [-1, 1] range, data_range 2), got None")
  if low is None:
    low = 0.0 if a.dtype == jnp.uint8 else -1.0
  elif not is_real(low) or not np.isfinite(low):
    raise ValueError(f"low: expected a finite Python number or None, got {low!r}")
  return _score(_ssim_frames(a, b, low=float(low), data_range=r))


@functools.partial(jax.jit, static_argnames=("low", "data_range"))
def _ssim_frames(a, b, *, low: float, data_range: float) -> jax.Array:
  """Per-frame SSIM [...] of validated [..., H, W, C] pairs (jitted: one compile per shape, inlined
  when the caller jits)."""
  taps = gaussian_taps()
  x, y = _as_float(a), _as_float(b)
  # Work in units of R (SSIM is invariant to scaling the images and R together), and subtract one
  # constant per frame before the second moments: (co)variances do not change, but E[x^2] - E[x]^2
  # then cancels far less in float32. The means get the constant back, relative to black = 0.
  x, y = (x - low) / data_range, (y - low) / data_range
  centre = jax.lax.stop_gradient(_frame_mean(x))[..., None, None, None]
  xc, yc = x - centre, y - centre
  mu_xc, mu_yc = _filter_valid(xc, taps), _filter_valid(yc, taps)
  var_x = _filter_valid(xc * xc, taps) - mu_xc * mu_xc
  var_y = _filter_valid(yc * yc, taps) - mu_yc * mu_yc
  cov = _filter_valid(xc * yc, taps) - mu_xc * mu_yc
  mu_x, mu_y = mu_xc + centre, mu_yc + centre
  c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
  ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)
              / ((mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)))
  return _frame_mean(ssim_map)


# ------------------------------------------------------------------------------------------- EPE


def default_categories(end_effector) -> Mapping[str, tuple[int, ...]]:
  """The default pools: gripper, robot and object with end-effector flags, robot and object without."""
  return ROBOT_ONLY_CATEGORIES if end_effector is None else DEFAULT_CATEGORIES


def _check_categories(categories) -> dict[str, tuple[int, ...]]:
  if not isinstance(categories, Mapping) or not categories:
    raise ValueError(f"categories: expected a non-empty mapping name -> category ids, got {categories!r}")
  pools = {}
  for name, ids in categories.items():
    ids = (ids,) if isinstance(ids, numbers.Integral) else tuple(ids)
    if not ids or any(not is_int(i) or int(i) not in POOL_IDS
                      for i in ids):
      raise ValueError(f"categories[{name!r}]: expected category ids in {{0 scene, 1 embodiment, 2 object, "
                       f"3 end effector}}, got {ids!r}")
    pools[str(name)] = tuple(int(i) for i in ids)
  return pools


def pool_mask(category, end_effector, ids: Sequence[int]):
  """[..., N] bool: the tracks of one pool. category [..., N]; end_effector [..., N] bool (or None when no
  pool uses END_EFFECTOR); ids: category ids and / or END_EFFECTOR (embodiment tracks flagged end_effector).
  jnp, so it also traces; numpy inputs give a jax array (np.asarray it on the host)."""
  category = jnp.asarray(category)
  categories = [i for i in ids if i != END_EFFECTOR]
  member = jnp.isin(category, jnp.asarray(categories, category.dtype)) if categories else jnp.zeros_like(category, bool)
  if END_EFFECTOR in ids:
    member = member | ((category == EMBODIMENT) & jnp.asarray(end_effector, bool))
  return member


def check_epe_inputs(pred, gt, visible, category, *, width, height, from_frame, categories, end_effector=None,
                     name: str = "track_epe"):
  """Shape/dtype/argument checks of `track_epe` (shared with eval.tracking); returns the pools (None
  categories: `default_categories(end_effector)`)."""
  pred, gt = jnp.asarray(pred), jnp.asarray(gt)
  visible, category = jnp.asarray(visible), jnp.asarray(category)
  if gt.ndim < 3 or gt.shape[-1] != 2:
    raise ValueError(f"{name}: gt: expected tracks [..., T, N, 2], got shape {gt.shape}")
  if pred.shape != gt.shape:
    raise ValueError(f"{name}: pred: expected the shape of gt {gt.shape}, got {pred.shape}")
  for field, value in (("pred", pred), ("gt", gt)):
    if not jnp.issubdtype(value.dtype, jnp.floating):
      raise ValueError(f"{name}: {field}: expected a floating dtype, got {value.dtype}")
  if visible.shape != gt.shape[:-1] or visible.dtype != jnp.bool_:
    raise ValueError(f"{name}: visible: expected bool of shape {gt.shape[:-1]}, got {visible.dtype} "
                     f"{visible.shape}")
  expected = gt.shape[:-3] + gt.shape[-2:-1]
  if category.shape != expected or not jnp.issubdtype(category.dtype, jnp.integer):
    raise ValueError(f"{name}: category: expected integers of shape {expected}, got {category.dtype} "
                     f"{category.shape}")
  for field, value in (("width", width), ("height", height)):
    if not is_int(value) or value <= 0:
      raise ValueError(f"{name}: {field}: expected a positive int (pixels), got {value!r}")
  t = gt.shape[-3]
  if not is_int(from_frame) or not 0 <= from_frame < t:
    raise ValueError(f"{name}: from_frame: expected an int in [0, {t - 1}] (T = {t}), got {from_frame!r}")
  if end_effector is not None:
    end_effector = jnp.asarray(end_effector)
    if end_effector.shape != expected or end_effector.dtype != jnp.bool_:
      raise ValueError(f"{name}: end_effector: expected bool of shape {expected} (one flag per track), got "
                       f"{end_effector.dtype} {end_effector.shape}")
  pools = _check_categories(default_categories(end_effector) if categories is None else categories)
  users = [pool for pool, ids in pools.items() if END_EFFECTOR in ids]
  if users and end_effector is None:
    raise ValueError(f"{name}: end_effector: expected per-track end-effector flags [..., N] bool for the pools "
                     f"{users} (id {END_EFFECTOR}, end effector), got None")
  return pools


def track_epe(pred, gt, visible, category, *, width: int, height: int,
              categories: Mapping[str, int | Sequence[int]] | None = None, end_effector=None,
              from_frame: int = 1) -> dict[str, EPE]:
  """Mean end-point error per category pool: {pool name: EPE}.

  pred, gt: tracks `[..., T, N, 2]` in pixels of a `width x height` image; visible `[..., T, N]` bool,
  the reference's visibility (the predicted occlusion is ignored, as TAP-Vid's position accuracy does);
  category `[..., N]` (architecture.md §3; padding -1 never counts); end_effector `[..., N]` bool or None: the
  tracks on an end effector (module docstring). categories: pool name -> ids (categories, or END_EFFECTOR
  for the flagged embodiment tracks); None: gripper (paper §4's gripper EPE), robot (every embodiment
  track) and object, or robot and object when end_effector is None.
  Point-frames of frames >= from_frame are pooled: EPE = sum of distances / count (NaN when empty).
  """
  pools = check_epe_inputs(pred, gt, visible, category, width=width, height=height, from_frame=from_frame,
                           categories=categories, end_effector=end_effector)
  category = jnp.asarray(category)
  flags = jnp.zeros(category.shape, bool) if end_effector is None else jnp.asarray(end_effector)
  scores = _epe(jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(visible), category, flags,
                pools=tuple(pools.items()), from_frame=int(from_frame),
                scale=EVAL_SHORT_SIDE / min(int(width), int(height)))
  return dict(zip(pools, scores))


@functools.partial(jax.jit, static_argnames=("pools", "from_frame", "scale"))
def _epe(pred, gt, visible, category, end_effector, *, pools, from_frame: int, scale: float) -> list[EPE]:
  distance = jnp.linalg.norm(pred - gt, axis=-1)  # [..., T, N]
  frames = jnp.arange(gt.shape[-3]) >= from_frame
  counted = visible & frames[:, None]
  out = []
  for _, ids in pools:
    mask = counted & pool_mask(category, end_effector, ids)[..., None, :]  # [..., T, N]
    count = jnp.sum(mask, axis=(-2, -1), dtype=jnp.int32)
    total = jnp.sum(jnp.where(mask, distance, 0.0), axis=(-2, -1))
    mean = jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)
    out.append(EPE(epe=mean, epe_480p=mean * scale, count=count,
                   points=jnp.sum(jnp.any(mask, axis=-2), axis=-1, dtype=jnp.int32)))
  return out
