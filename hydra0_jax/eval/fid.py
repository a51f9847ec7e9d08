"""Fréchet Inception Distance (Heusel et al. 2017, "GANs Trained by a Two Time-Scale Update Rule Converge to
a Local Nash Equilibrium"; paper §4 "Metrics", architecture.md §1.9): the Fréchet distance (`frechet.py`, shared with
FVD) between the Inception-v3 (Szegedy et al. 2016, "Rethinking the Inception Architecture for Computer
Vision") pool3 features of real and generated frames. The network is written here as pure-functional JAX,
NHWC, in its FID variant: pytorch-fid's port of the TF graph `2015-12-05` that the original FID code uses.

No package installable here ships these weights, so they come from a file the user supplies: `weights=` or
the env var HYDRA0_INCEPTION_WEIGHTS. Without one, `fid(...)` returns None and a report says
"FID: not computed" (`report_line`).

Weight file: safetensors keyed by the PyTorch state_dict names of pytorch-fid's `FIDInceptionA/C/E`
network (`pt_inception-2015-12-05-6726825d.pth`; the same names as torchvision's `Inception3`):
`<block>.conv.weight` [out, in, kh, kw] and `<block>.bn.{weight,bias,running_mean,running_var}` for every
conv unit (`Conv2d_1a_3x3`, ..., `Mixed_7c.branch_pool`); other tensors (`fc.*`, `AuxLogits.*`,
`*.num_batches_tracked`) are ignored. Convert pytorch-fid's file with
    python -c "import torch, safetensors.torch as st; sd = torch.load('pt_inception-2015-12-05-6726825d.pth',
    weights_only=True); st.save_file({k: v.contiguous() for k, v in sd.items()}, 'inception_fid.safetensors')"
torchvision's ImageNet Inception-v3 weights load too (same names) but are not the FID network, and their
numbers are not comparable with published FID.

Protocol (pytorch-fid's): frames uint8 [0, 255] or float in [-1, 1] (architecture.md §3), mapped to [-1, 1]; resized
to 299 x 299 bilinear with half-pixel centres and no antialiasing (torch `F.interpolate(mode="bilinear",
align_corners=False)`); features: the 2048-d global average after Mixed_7c. The FID variant differs from
torchvision's Inception-v3 in its pools: the average pools of the A, C and first E blocks leave the zero
padding out of the mean (count_include_pad=False), and the last E block (Mixed_7c) max-pools its pool
branch. BatchNorm epsilon 1e-3. Videos [..., H, W, 3] count as their frames. At least 2 frames per side (an
error below), more than 2048 for a full-rank covariance (a warning below), 50,000 generated frames for
numbers comparable with published FID.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import safetensors.numpy
from jax import lax

from hydra0_jax.eval.frechet import FeatureStats, frechet_distance_stats
from hydra0_jax.eval.fvd import check_pixels

RESOLUTION = 299
FEATURE_DIM = 2048
RECOMMENDED_IMAGES = 50_000
BATCH_SIZE = 16
BN_EPSILON = 1e-3
WEIGHTS_ENV = "HYDRA0_INCEPTION_WEIGHTS"
NOT_COMPUTED = "FID: not computed"


# ---------------------------------------------------------------------------------------- layout


def _a(cin, pool_features):
  return {"branch1x1": (cin, 64, 1), "branch5x5_1": (cin, 48, 1), "branch5x5_2": (48, 64, 5),
          "branch3x3dbl_1": (cin, 64, 1), "branch3x3dbl_2": (64, 96, 3), "branch3x3dbl_3": (96, 96, 3),
          "branch_pool": (cin, pool_features, 1)}


def _b(cin):
  return {"branch3x3": (cin, 384, 3), "branch3x3dbl_1": (cin, 64, 1), "branch3x3dbl_2": (64, 96, 3),
          "branch3x3dbl_3": (96, 96, 3)}


def _c(cin, c7):
  return {"branch1x1": (cin, 192, 1), "branch7x7_1": (cin, c7, 1), "branch7x7_2": (c7, c7, (1, 7)),
          "branch7x7_3": (c7, 192, (7, 1)), "branch7x7dbl_1": (cin, c7, 1), "branch7x7dbl_2": (c7, c7, (7, 1)),
          "branch7x7dbl_3": (c7, c7, (1, 7)), "branch7x7dbl_4": (c7, c7, (7, 1)),
          "branch7x7dbl_5": (c7, 192, (1, 7)), "branch_pool": (cin, 192, 1)}


def _d(cin):
  return {"branch3x3_1": (cin, 192, 1), "branch3x3_2": (192, 320, 3), "branch7x7x3_1": (cin, 192, 1),
          "branch7x7x3_2": (192, 192, (1, 7)), "branch7x7x3_3": (192, 192, (7, 1)), "branch7x7x3_4": (192, 192, 3)}


def _e(cin):
  return {"branch1x1": (cin, 320, 1), "branch3x3_1": (cin, 384, 1), "branch3x3_2a": (384, 384, (1, 3)),
          "branch3x3_2b": (384, 384, (3, 1)), "branch3x3dbl_1": (cin, 448, 1), "branch3x3dbl_2": (448, 384, 3),
          "branch3x3dbl_3a": (384, 384, (1, 3)), "branch3x3dbl_3b": (384, 384, (3, 1)), "branch_pool": (cin, 192, 1)}


# (block, kind, units {name: (in, out, kernel)}): the torchvision / pytorch-fid module names and widths.
BLOCKS = (("Mixed_5b", "A", _a(192, 32)), ("Mixed_5c", "A", _a(256, 64)), ("Mixed_5d", "A", _a(288, 64)),
          ("Mixed_6a", "B", _b(288)), ("Mixed_6b", "C", _c(768, 128)), ("Mixed_6c", "C", _c(768, 160)),
          ("Mixed_6d", "C", _c(768, 160)), ("Mixed_6e", "C", _c(768, 192)), ("Mixed_7a", "D", _d(768)),
          ("Mixed_7b", "E", _e(1280)), ("Mixed_7c", "E_max", _e(2048)))
STEM = {"Conv2d_1a_3x3": (3, 32, 3), "Conv2d_2a_3x3": (32, 32, 3), "Conv2d_2b_3x3": (32, 64, 3),
        "Conv2d_3b_1x1": (64, 80, 1), "Conv2d_4a_3x3": (80, 192, 3)}
# Units with stride 2 and no padding (the grid reductions); every other unit pads by kernel // 2 ("same").
STRIDE2_VALID = {"Conv2d_1a_3x3", "Mixed_6a.branch3x3", "Mixed_6a.branch3x3dbl_3", "Mixed_7a.branch3x3_2",
                 "Mixed_7a.branch7x7x3_4"}
UNPADDED = STRIDE2_VALID | {"Conv2d_2a_3x3", "Conv2d_4a_3x3"}


def unit_specs() -> dict[str, tuple[int, int, tuple[int, int]]]:
  """Every conv unit: name -> (in, out, (kh, kw))."""
  units = {name: spec for name, spec in STEM.items()}
  for block, _, block_units in BLOCKS:
    units.update({f"{block}.{name}": spec for name, spec in block_units.items()})
  return {name: (cin, cout, k if isinstance(k, tuple) else (k, k)) for name, (cin, cout, k) in units.items()}


def load_weights(path: str | os.PathLike) -> dict:
  """The forward's parameters from a safetensors file (module docstring): per unit the HWIO kernel and the
  BatchNorm folded to scale / shift, float32. Errors name the file, the tensor, the expected and the actual."""
  path = Path(path)
  if not path.is_file():
    raise ValueError(f"Inception weights: expected a safetensors file, got a path that does not exist: {path}")
  try:
    tensors = safetensors.numpy.load_file(str(path))
  except Exception as err:  # safetensors raises its own error types for a file that is not safetensors
    raise ValueError(f"{path}: expected a safetensors file of Inception-v3 weights, could not read it ({err})")
  params = {}
  for name, (cin, cout, (kh, kw)) in unit_specs().items():
    shapes = {f"{name}.conv.weight": (cout, cin, kh, kw),
              **{f"{name}.bn.{field}": (cout,) for field in ("weight", "bias", "running_mean", "running_var")}}
    for key, shape in shapes.items():
      if key not in tensors:
        raise ValueError(f"{path}: expected tensor {key} {shape} (pytorch-fid / torchvision Inception-v3 names), "
                         f"got none; the file has {len(tensors)} tensors, e.g. {sorted(tensors)[:3]}")
      if tuple(tensors[key].shape) != shape:
        raise ValueError(f"{path}: tensor {key}: expected shape {shape}, got {tuple(tensors[key].shape)}")
    f64 = lambda field: tensors[f"{name}.bn.{field}"].astype(np.float64)  # noqa: E731
    scale = f64("weight") / np.sqrt(f64("running_var") + BN_EPSILON)
    params[name] = {"kernel": tensors[f"{name}.conv.weight"].transpose(2, 3, 1, 0).astype(np.float32),
                    "scale": scale.astype(np.float32),
                    "shift": (f64("bias") - f64("running_mean") * scale).astype(np.float32)}
  return params


# ------------------------------------------------------------------------------------------ network


def _unit(params, name, x):
  p = params[name]
  kh, kw = p["kernel"].shape[:2]
  stride = 2 if name in STRIDE2_VALID else 1
  padding = ((0, 0), (0, 0)) if name in UNPADDED else ((kh // 2, kh // 2), (kw // 2, kw // 2))
  y = lax.conv_general_dilated(x, p["kernel"], (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                               precision=lax.Precision.HIGHEST)
  return jax.nn.relu(y * p["scale"] + p["shift"])


def _max_pool(x, stride, padding):
  pad = ((0, 0), (padding, padding), (padding, padding), (0, 0))
  return lax.reduce_window(x, -jnp.inf, lax.max, (1, 3, 3, 1), (1, stride, stride, 1), pad)


def _avg_pool_exclusive(x):
  """3x3, stride 1, padding 1, dividing by the in-image pixels only (count_include_pad=False)."""
  pad = ((0, 0), (1, 1), (1, 1), (0, 0))
  total = lax.reduce_window(x, 0.0, lax.add, (1, 3, 3, 1), (1, 1, 1, 1), pad)
  count = lax.reduce_window(jnp.ones((1, *x.shape[1:3], 1), x.dtype), 0.0, lax.add, (1, 3, 3, 1), (1, 1, 1, 1), pad)
  return total / count


def _block(params, block, kind, x):
  u = lambda name, y: _unit(params, f"{block}.{name}", y)  # noqa: E731
  if kind == "A":
    return jnp.concatenate([u("branch1x1", x), u("branch5x5_2", u("branch5x5_1", x)),
                            u("branch3x3dbl_3", u("branch3x3dbl_2", u("branch3x3dbl_1", x))),
                            u("branch_pool", _avg_pool_exclusive(x))], axis=-1)
  if kind == "B":
    return jnp.concatenate([u("branch3x3", x), u("branch3x3dbl_3", u("branch3x3dbl_2", u("branch3x3dbl_1", x))),
                            _max_pool(x, 2, 0)], axis=-1)
  if kind == "C":
    b7 = u("branch7x7_3", u("branch7x7_2", u("branch7x7_1", x)))
    d7 = x
    for i in range(1, 6):
      d7 = u(f"branch7x7dbl_{i}", d7)
    return jnp.concatenate([u("branch1x1", x), b7, d7, u("branch_pool", _avg_pool_exclusive(x))], axis=-1)
  if kind == "D":
    b7 = x
    for i in range(1, 5):
      b7 = u(f"branch7x7x3_{i}", b7)
    return jnp.concatenate([u("branch3x3_2", u("branch3x3_1", x)), b7, _max_pool(x, 2, 0)], axis=-1)
  b3 = u("branch3x3_1", x)
  d3 = u("branch3x3dbl_2", u("branch3x3dbl_1", x))
  pooled = _max_pool(x, 1, 1) if kind == "E_max" else _avg_pool_exclusive(x)
  return jnp.concatenate([u("branch1x1", x), u("branch3x3_2a", b3), u("branch3x3_2b", b3), u("branch3x3dbl_3a", d3),
                          u("branch3x3dbl_3b", d3), u("branch_pool", pooled)], axis=-1)


def inception_forward(params, images) -> jax.Array:
  """Pool3 features [N, 2048] of images[N, H, W, 3] in [-1, 1] (H, W >= 75; the protocol uses 299)."""
  if images.ndim != 4 or images.shape[-1] != 3 or min(images.shape[1:3]) < 75:
    raise ValueError(f"images: expected [N, H >= 75, W >= 75, 3], got shape {images.shape}")
  x = _unit(params, "Conv2d_2b_3x3", _unit(params, "Conv2d_2a_3x3", _unit(params, "Conv2d_1a_3x3", images)))
  x = _unit(params, "Conv2d_4a_3x3", _unit(params, "Conv2d_3b_1x1", _max_pool(x, 2, 0)))
  x = _max_pool(x, 2, 0)
  for block, kind, _ in BLOCKS:
    x = _block(params, block, kind, x)
  return jnp.mean(x, axis=(1, 2))


def preprocess(images) -> jax.Array:
  """uint8 or [-1, 1] float images[N, H, W, 3] -> float32 [N, 299, 299, 3] in [-1, 1] (bilinear, half-pixel
  centres, no antialiasing)."""
  x = images.astype(jnp.float32) / 127.5 - 1.0 if images.dtype == jnp.uint8 else images.astype(jnp.float32)
  return jax.image.resize(x, (x.shape[0], RESOLUTION, RESOLUTION, 3), "bilinear", antialias=False)


@jax.jit
def _features(params, images):
  return inception_forward(params, preprocess(images))


# ----------------------------------------------------------------------------------------- protocol


def resolve_weights(weights: str | os.PathLike | None = None) -> Path | None:
  """The weight file to use: `weights`, else $HYDRA0_INCEPTION_WEIGHTS, else None (FID not computed)."""
  chosen = weights if weights is not None else os.environ.get(WEIGHTS_ENV) or None
  return Path(chosen) if chosen is not None else None


class InceptionV3:
  """The FID feature extractor: weights from a user file (`load_weights`) and a jitted feature function."""

  def __init__(self, weights: str | os.PathLike, *, batch_size: int = BATCH_SIZE):
    self.source = str(weights)
    self.params = jax.device_put(load_weights(weights))
    self.batch_size = batch_size

  def features(self, images) -> np.ndarray:
    """Pool3 features [N, 2048] float32 of frames [..., H, W, 3] (uint8, or float in [-1, 1])."""
    x = check_pixels(images, "images")
    if x.ndim < 3 or x.shape[-1] != 3:
      raise ValueError(f"images: expected frames [..., H, W, 3], got shape {x.shape}")
    x = x.reshape(-1, *x.shape[-3:])
    out = []
    for start in range(0, x.shape[0], self.batch_size):
      batch = x[start:start + self.batch_size]
      pad = self.batch_size - batch.shape[0]  # one compiled shape for the last, partial batch too
      batch = np.concatenate([batch, np.zeros((pad, *batch.shape[1:]), batch.dtype)]) if pad else batch
      out.append(np.asarray(_features(self.params, jnp.asarray(batch)))[:self.batch_size - pad])
    return np.concatenate(out) if out else np.zeros((0, FEATURE_DIM), np.float32)

  def accumulate(self, stats: FeatureStats, images) -> FeatureStats:
    """Adds the features of frames [..., H, W, 3] (or an iterable of such batches) to `stats`. Returns stats."""
    batches = [images] if isinstance(images, (np.ndarray, jax.Array)) else images
    for batch in batches:
      stats.update(self.features(batch))
    return stats


def fid(real_images, fake_images, *, weights=None, inception: InceptionV3 | None = None) -> float | None:
  """FID between two frame sets ([..., H, W, 3] arrays or iterables of them), or None when no weights are
  given (neither `weights`, `inception` nor $HYDRA0_INCEPTION_WEIGHTS): the report then says NOT_COMPUTED."""
  if inception is None:
    path = resolve_weights(weights)
    if path is None:
      return None
    inception = InceptionV3(path)
  real = inception.accumulate(FeatureStats("FID real frames", FEATURE_DIM), real_images)
  fake = inception.accumulate(FeatureStats("FID fake frames", FEATURE_DIM), fake_images)
  return frechet_distance_stats(real, fake)


def report_line(value: float | None) -> str:
  """"FID: 12.34", or "FID: not computed" when `fid` returned None."""
  return NOT_COMPUTED if value is None else f"FID: {value:.2f}"
