"""The Wan2.1 and Wan2.2 causal video VAEs in JAX (Flax NNX, tree mode) and their `Codec` wrapper.

Paper §4.1 and appendix "Wan2.2": the backbones work in these VAEs' latent spaces (Wan2.1: 16 channels,
stride 4x8x8, for I2V-A14B; Wan2.2: 48 channels, stride 4x16x16 with a 2x2 input patchify, for TI2V-5B);
notes motion_conditioning.md §3.5 (official code) and §4.2 (diffusers' `AutoencoderKLWan`, which this
matches: `is_residual`, `patch_size`, `decoder_base_dim`). Building blocks in models/vae_blocks.py.

Public contract (channels-last, architecture.md §3 "Latent time"):
- `encode(config, params, video[B, T, H, W, 3] in [-1, 1]) -> latents[B, K, h, w, z]`: the raw posterior
  mean (diffusers' `latent_dist.mean`), T = 1 + 4 (K - 1); latent 0 <- frame 0, latent k <- 4k-3..4k.
- `decode(config, params, latents) -> video[B, T, H, W, 3]`: raw latents in, clamped to [-1, 1].
- `decode_start` / `decode_continue`: the same decode streamed piece by piece with the feature cache
  carried between calls (a causal rollout decodes each chunk as it is generated).
- `encode_tiled` / `decode_tiled`: diffusers' spatial tiling (overlapping tiles, linear blends) for memory
  (models/vae_tiling.py, re-exported here).
- `WanVAECodec`: the `models.codec.Codec` protocol with the per-channel normalisation (mu - mean) / std.

Time runs chunk by chunk as in Wan (encode: frame 0, then 4-frame chunks; decode: one latent frame at
a time) with the explicit feature cache of vae_blocks.py: the first chunk runs alone (it has its own
shape and returns the cache), the rest under one `jax.lax.scan`, so a config compiles once per
input shape and activation memory does not grow with T.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.files import is_int
from hydra0_jax.models import vae_blocks as blocks

# Wan2_1_VAE / diffusers' AutoencoderKLWan defaults; Wan2_2_VAE / diffusers' `vae22_diffusers_config`.
WAN21_MEAN = (-0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508, 0.4134, -0.0715,
              0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921)
WAN21_STD = (2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743, 3.2687, 2.1526, 2.8652,
             1.5579, 1.6382, 1.1253, 2.8251, 1.9160)
WAN22_MEAN = (-0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542,
              0.2813, 0.0891, 0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109,
              0.2665, -0.2108, -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899,
              -0.2799, -0.1230, -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748,
              0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667)
WAN22_STD = (0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894,
             1.0901, 0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146,
             0.8986, 0.5659, 0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709,
             0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537,
             0.5444, 0.4089, 0.7468, 0.7744)
_PRECISIONS = {"default": None, "highest": jax.lax.Precision.HIGHEST}


@dataclasses.dataclass(frozen=True)
class VAEConfig:
  """Static description of a Wan VAE (hashable: it keys the cached graph and the jitted functions).

  base_dim / decoder_base_dim (0: = base_dim): widths of the first encoder / last decoder stage, times
  `dim_mult` per stage; temporal_downsample: per downsampling stage (the decoder mirrors it);
  is_residual: Wan2.2's residual stages (avg-down / dup-up shortcuts, width-keeping upsamplers);
  patch_size: 2x2 pixel patchify of the input (Wan2.2), 1 for none; latents_mean / latents_std: the
  per-channel normalisation constants of the codec (`WanVAECodec`); dtype: compute dtype ("bfloat16"
  for speed), param_dtype: storage; precision: conv / matmul precision ("auto": highest for float32
  compute, so fp32 matches PyTorch on GPUs too, default otherwise).
  """
  name: str = "custom"
  base_dim: int = 96
  decoder_base_dim: int = 0
  z_dim: int = 16
  dim_mult: tuple[int, ...] = (1, 2, 4, 4)
  num_res_blocks: int = 2
  temporal_downsample: tuple[bool, ...] = (False, True, True)
  is_residual: bool = False
  patch_size: int = 1
  latents_mean: tuple[float, ...] = WAN21_MEAN
  latents_std: tuple[float, ...] = WAN21_STD
  dtype: str = "float32"
  param_dtype: str = "float32"
  precision: str = "auto"

  def __post_init__(self):
    for name in ("base_dim", "z_dim", "num_res_blocks", "patch_size"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"VAEConfig.{name}: expected a positive integer, got {value!r}")
    for name in ("dim_mult", "temporal_downsample", "latents_mean", "latents_std"):
      object.__setattr__(self, name, tuple(getattr(self, name)))
    object.__setattr__(self, "temporal_downsample", tuple(bool(t) for t in self.temporal_downsample))
    if len(self.temporal_downsample) != len(self.dim_mult) - 1:
      raise ValueError(f"VAEConfig.temporal_downsample: expected {len(self.dim_mult) - 1} flags (one per "
                       f"downsampling stage of dim_mult {self.dim_mult}), got {self.temporal_downsample}")
    if self.temporal_stride != 4:
      raise ValueError(f"VAEConfig.temporal_downsample: expected two temporal stages (stride 4, Wan's "
                       f"1 + 4 (K - 1) layout), got {self.temporal_downsample}")
    for name in ("latents_mean", "latents_std"):
      if len(getattr(self, name)) != self.z_dim:
        raise ValueError(f"VAEConfig.{name}: expected z_dim = {self.z_dim} values, got "
                         f"{len(getattr(self, name))}")
    for name in ("dtype", "param_dtype"):
      object.__setattr__(self, name, jnp.dtype(getattr(self, name)).name)
    if self.precision not in ("auto", *_PRECISIONS):
      raise ValueError(f"VAEConfig.precision: expected 'auto' or one of {tuple(_PRECISIONS)}, got "
                       f"{self.precision!r}")

  @property
  def decoder_dim(self) -> int:
    return self.decoder_base_dim or self.base_dim

  @property
  def spatial_stride(self) -> int:
    return self.patch_size * 2 ** (len(self.dim_mult) - 1)

  @property
  def temporal_stride(self) -> int:
    return 2 ** sum(self.temporal_downsample)

  @property
  def pixel_channels(self) -> int:
    """Channels the encoder reads and the decoder writes: RGB after the patchify."""
    return 3 * self.patch_size ** 2

  def numerics(self) -> blocks.Numerics:
    precision = self.precision
    if precision == "auto":
      precision = "highest" if self.dtype == "float32" else "default"
    return blocks.Numerics(jnp.dtype(self.dtype), _PRECISIONS[precision])


WAN21 = VAEConfig(name="wan2.1-vae")
WAN22 = VAEConfig(name="wan2.2-vae", base_dim=160, decoder_base_dim=256, z_dim=48, is_residual=True,
                  patch_size=2, latents_mean=WAN22_MEAN, latents_std=WAN22_STD)
CONFIGS = {
    "wan2.1-vae": WAN21,
    "wan2.2-vae": WAN22,
    # Test sizes with the real latent widths (16 / 48 channels) and strides.
    "tiny-wan2.1-vae": dataclasses.replace(WAN21, name="tiny-wan2.1-vae", base_dim=8, num_res_blocks=1),
    "tiny-wan2.2-vae": dataclasses.replace(WAN22, name="tiny-wan2.2-vae", base_dim=8, decoder_base_dim=16,
                                           num_res_blocks=1),
}


# ---------------------------------------------------------------------------------------------------
# Parameters


@functools.lru_cache(maxsize=16)
def _graphdef(config: VAEConfig):
  return nnx.graphdef(nnx.eval_shape(lambda: blocks.WanVAE(config, rngs=nnx.Rngs(0))))


def init_params(config: VAEConfig, key: jax.Array) -> nnx.State:
  """Random parameters in `param_dtype`: PyTorch's default conv init (U(+-1/sqrt(fan_in))), zero biases,
  unit RMS gains. Drawn on the host with numpy seeded from `key`: a jitted init of this many small
  tensors would spend a minute compiling random-number kernels."""
  rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
  dtype = jnp.dtype(config.param_dtype)

  def draw(path, var):
    name, shape = str(path[-1]), var.shape
    if name == "kernel":
      bound = 1.0 / np.sqrt(np.prod(shape[:-1]))
      value = rng.uniform(-bound, bound, shape)
    else:
      value = np.full(shape, 1.0 if name == "gamma" else 0.0)
    return var.replace(value=jnp.asarray(value, dtype))

  return nnx.from_flat_state([(path, draw(path, var)) for path, var in nnx.to_flat_state(abstract_params(config))])


@functools.lru_cache(maxsize=16)
def _abstract_leaves(config: VAEConfig):
  return tuple(nnx.to_flat_state(nnx.state(nnx.eval_shape(lambda: blocks.WanVAE(config, rngs=nnx.Rngs(0))))))


def abstract_params(config: VAEConfig) -> nnx.State:
  """The parameter tree as `jax.ShapeDtypeStruct`s (no memory): the target of the weight importers.
  A fresh tree each call (fresh Variables) from one cached trace of the module."""
  return nnx.from_flat_state([(path, var.replace(value=var.get_value())) for path, var in _abstract_leaves(config)])


def _model(config: VAEConfig, params: nnx.State) -> blocks.WanVAE:
  return nnx.merge(_graphdef(config), params)


# ---------------------------------------------------------------------------------------------------
# Encode / decode


def patchify(video: jax.Array, p: int) -> jax.Array:
  """`[B, T, H, W, C]` -> `[B, T, H/p, W/p, C p p]`, channel order (c, col offset, row offset) as Wan's
  `b c f (h q) (w r) -> b (c r q) f h w`."""
  if p == 1:
    return video
  b, t, h, w, c = video.shape
  x = video.reshape(b, t, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 6, 5, 3)
  return x.reshape(b, t, h // p, w // p, c * p * p)


def unpatchify(x: jax.Array, p: int) -> jax.Array:
  """The inverse of `patchify`."""
  if p == 1:
    return x
  b, t, h, w, cpp = x.shape
  x = x.reshape(b, t, h, w, cpp // (p * p), p, p).transpose(0, 1, 2, 6, 3, 5, 4)
  return x.reshape(b, t, h * p, w * p, cpp // (p * p))


def run_chunks(step, first: jax.Array, rest: jax.Array, chunk: int) -> jax.Array:
  """`step(x, cache) -> (y, cache)` over `first` (no history), then `rest` in `chunk`-frame pieces
  under one `lax.scan` carrying the cache; the outputs concatenated along time."""
  y_first, cache = step(first, None)
  b, t = rest.shape[:2]
  if t == 0:
    return y_first
  pieces = rest.reshape(b, t // chunk, chunk, *rest.shape[2:]).swapaxes(0, 1)
  _, ys = jax.lax.scan(lambda c, x: step(x, c)[::-1], cache, pieces)
  ys = ys.swapaxes(0, 1)
  return jnp.concatenate([y_first, ys.reshape(b, -1, *ys.shape[3:])], axis=1)


def _check_video(config: VAEConfig, video):
  if video.ndim != 5 or video.shape[-1] != 3:
    raise ValueError(f"video: expected shape [B, T, H, W, 3], got {tuple(video.shape)}")
  t, h, w, s = *video.shape[1:4], config.spatial_stride
  if (t - 1) % config.temporal_stride:
    raise ValueError(f"video: expected T = 1 + 4 (K - 1) frames, got T = {t}")
  if h % s or w % s:
    raise ValueError(f"video: expected H and W multiples of the spatial stride {s} ({config.name}), "
                     f"got H = {h}, W = {w}")


def _check_latents(config: VAEConfig, latents):
  if latents.ndim != 5 or latents.shape[-1] != config.z_dim:
    raise ValueError(f"latents: expected shape [B, K, h, w, {config.z_dim}] ({config.name}), got "
                     f"{tuple(latents.shape)}")


def _encode_patchified(config: VAEConfig, model: blocks.WanVAE, x):
  """Posterior moments `[B, K, h, w, 2z]` of a patchified video (compute dtype)."""
  h = run_chunks(model.encoder, x[:, :1], x[:, 1:], config.temporal_stride)
  return model.quant_conv(h)


def _decode_patchified(config: VAEConfig, model: blocks.WanVAE, latents):
  """Unclamped decoder output `[B, T, H/p, W/p, 3 p^2]` of raw latents (compute dtype)."""
  x = model.post_quant_conv(latents)
  return run_chunks(model.decoder, x[:, :1], x[:, 1:], 1)


@functools.partial(jax.jit, static_argnums=0)
def encode(config: VAEConfig, params: nnx.State, video: jax.Array) -> jax.Array:
  """video `[B, T, H, W, 3]` in [-1, 1] -> posterior mean `[B, K, H/s, W/s, z]` (float32, raw)."""
  _check_video(config, video)
  x = patchify(jnp.asarray(video, config.dtype), config.patch_size)
  moments = _encode_patchified(config, _model(config, params), x)
  return moments[..., :config.z_dim].astype(jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def decode(config: VAEConfig, params: nnx.State, latents: jax.Array) -> jax.Array:
  """raw latents `[B, K, h, w, z]` -> video `[B, 1 + 4 (K - 1), h s, w s, 3]` in [-1, 1] (float32)."""
  _check_latents(config, latents)
  out = _decode_patchified(config, _model(config, params), jnp.asarray(latents, config.dtype))
  return jnp.clip(unpatchify(out, config.patch_size).astype(jnp.float32), -1.0, 1.0)


def decode_start(config: VAEConfig, params: nnx.State, first: jax.Array):
  """Streaming decode, first piece: raw latents `[B, 1, h, w, z]` (latent frame 0) -> (video `[B, 1, H, W,
  3]` in [-1, 1], float32; the decoder's feature cache). `decode_continue` then takes the later latent
  frames in any pieces (a causal rollout's chunks); the concatenation equals `decode` of the whole clip."""
  _check_latents(config, first)
  if first.shape[1] != 1:
    raise ValueError(f"first: expected latent frame 0 alone [B, 1, h, w, z], got {tuple(first.shape)}")
  model = _model(config, params)
  y, cache = model.decoder(model.post_quant_conv(jnp.asarray(first, config.dtype)), None)
  return jnp.clip(unpatchify(y, config.patch_size).astype(jnp.float32), -1.0, 1.0), cache


def decode_continue(config: VAEConfig, params: nnx.State, latents: jax.Array, cache):
  """Streaming decode, a later piece: raw latents `[B, n, h, w, z]` and the cache of the previous piece ->
  (video `[B, 4 n, H, W, 3]` in [-1, 1], float32; the cache for the next piece). One latent frame at a time
  under a `lax.scan`, as `decode` runs them."""
  _check_latents(config, latents)
  model = _model(config, params)
  x = model.post_quant_conv(jnp.asarray(latents, config.dtype))
  cache, ys = jax.lax.scan(lambda c, xi: model.decoder(xi[:, None], c)[::-1], cache, x.swapaxes(0, 1))
  ys = ys.swapaxes(0, 1)  # [B, n, 4, H/p, W/p, 3 p^2]
  ys = ys.reshape(ys.shape[0], -1, *ys.shape[3:])
  return jnp.clip(unpatchify(ys, config.patch_size).astype(jnp.float32), -1.0, 1.0), cache


# ---------------------------------------------------------------------------------------------------
# Spatial tiling: models/vae_tiling.py (which imports this module), re-exported lazily (PEP 562) so
# that neither import order makes a cycle.

_TILING = frozenset(("decode_layout", "decode_tiled", "encode_layout", "encode_tiled"))


def __getattr__(name: str):
  if name in _TILING:
    from hydra0_jax.models import vae_tiling  # noqa: PLC0415 (vae_tiling imports this module)
    return getattr(vae_tiling, name)
  raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---------------------------------------------------------------------------------------------------
# The codec


def _pair(v) -> tuple[int, int]:
  """An int or a (height, width) pair as a (height, width) pair (also used by vae_tiling.py)."""
  return (int(v), int(v)) if np.ndim(v) == 0 else (int(v[0]), int(v[1]))


@jax.tree_util.register_pytree_node_class
class WanVAECodec:
  """A Wan VAE as a `models.codec.Codec`: `encode` returns normalised latents `(mu - mean) / std`, and
  `decode` inverts the normalisation before the VAE (the constants Wan's pipelines use: notes
  motion_conditioning.md §3.5, §4.2). `tiled`: decode (and encode) through `decode_tiled` /
  `encode_tiled` with `tile_size` / `tile_stride` pixels."""

  def __init__(self, config: VAEConfig, params: nnx.State, mean=None, std=None, *, tiled: bool = False,
               tile_size=(256, 256), tile_stride=(192, 192)):
    self.config, self.params = config, params
    mean = config.latents_mean if mean is None else mean
    std = config.latents_std if std is None else std
    for name, value in (("mean", mean), ("std", std)):
      if np.shape(value) != (config.z_dim,):
        raise ValueError(f"WanVAECodec {name}: expected {config.z_dim} values, got shape {np.shape(value)}")
    if np.any(np.asarray(std) <= 0):
      raise ValueError(f"WanVAECodec std: expected positive values, got min {np.min(std)}")
    self.mean = jnp.asarray(mean, jnp.float32)
    self.std = jnp.asarray(std, jnp.float32)
    self.tiled, self.tile_size, self.tile_stride = tiled, _pair(tile_size), _pair(tile_stride)

  @property
  def channels(self) -> int:
    return self.config.z_dim

  @property
  def temporal_stride(self) -> int:
    return self.config.temporal_stride

  @property
  def spatial_stride(self) -> int:
    return self.config.spatial_stride

  def encode(self, video: jax.Array) -> jax.Array:
    """video `[B, T, H, W, 3]` in [-1, 1] -> normalised latents `[B, K, h, w, z]` (float32)."""
    if self.tiled:
      from hydra0_jax.models import vae_tiling  # noqa: PLC0415 (vae_tiling imports this module)
      mu = vae_tiling.encode_tiled(self.config, self.params, video, tile_size=self.tile_size,
                                   tile_stride=self.tile_stride)
    else:
      mu = encode(self.config, self.params, video)
    return (mu - self.mean) / self.std

  def tree_flatten(self):
    """A pytree: the parameters and constants are leaves, so a jitted step takes them as arguments
    (hundreds of MB baked into each compiled program as constants otherwise)."""
    return (self.params, self.mean, self.std), (self.config, self.tiled, self.tile_size, self.tile_stride)

  @classmethod
  def tree_unflatten(cls, aux, children):
    codec = object.__new__(cls)  # no validation: the leaves may be tracers
    codec.params, codec.mean, codec.std = children
    codec.config, codec.tiled, codec.tile_size, codec.tile_stride = aux
    return codec

  def decode(self, latents: jax.Array) -> jax.Array:
    """normalised latents `[B, K, h, w, z]` -> video `[B, T, H, W, 3]` in [-1, 1] (float32)."""
    raw = jnp.asarray(latents, jnp.float32) * self.std + self.mean
    if self.tiled:
      from hydra0_jax.models import vae_tiling  # noqa: PLC0415 (vae_tiling imports this module)
      return vae_tiling.decode_tiled(self.config, self.params, raw, tile_size=self.tile_size,
                                     tile_stride=self.tile_stride)
    return decode(self.config, self.params, raw)
