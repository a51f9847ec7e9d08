"""Building blocks of the Wan2.1 / Wan2.2 causal video VAEs in Flax NNX, channels-last `[B, T, H, W, C]`.

Architecture after Wan's `wan/modules/vae2_1.py`, `vae2_2.py` and diffusers' `AutoencoderKLWan`
(notes motion_conditioning.md §3.5, §4.2). The VAEs run a video chunk by chunk (frame 0, then 4-frame
chunks; the decoder one latent frame at a time), and every temporal convolution carries the last
`CACHE_T = 2` frames of its input from one chunk to the next. Here that *feature cache* is an explicit
pytree: each module's `__call__(x, cache)` returns `(y, new_cache)`, and `cache=None` means "the first
chunk" (no history: causal zero padding, the temporal resamplers pass frames through). The caches a
first chunk returns have the shapes of every later chunk's, so the later chunks run under one
`jax.lax.scan` (models/vae.py).

Histories are kept at a fixed `CACHE_T` frames, zero-filled: `history' = (history ++ x)[-CACHE_T:]`
from a zero history reproduces Wan's variable-length cache exactly (its first chunk caches one frame
and pads the missing one with zeros; a 1-frame chunk prepends the previous last frame).

Numerics: parameters in `param_dtype`, convolutions and matmuls in the compute `dtype` with
`precision`; RMS norms and the attention softmax in fp32 (as diffusers does for bf16 inputs).
Kernels are channels-last: Conv3d `[kt, kh, kw, in, out]`, Conv2d `[kh, kw, in, out]`, 1x1 convs `[in, out]`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from hydra0_jax.models.layers import make_param

CACHE_T = 2  # frames of history a temporal convolution carries between chunks (Wan's CACHE_T)

# PyTorch's default Conv init (kaiming-uniform with a = sqrt(5): U(+-1/sqrt(fan_in))); biases zero.
_kernel_init = nnx.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
_zeros = nnx.initializers.zeros_init()


@dataclasses.dataclass(frozen=True)
class Numerics:
  """Compute dtype and conv / matmul precision of a module tree (static, hashable graph data)."""
  dtype: Any = jnp.float32
  precision: Any = None


def _param(rngs: nnx.Rngs, shape, param_dtype, init=_kernel_init) -> nnx.Param:
  return make_param(init, rngs.params(), tuple(shape), param_dtype, (None,) * len(shape))


class CausalConv3d(nnx.Module):
  """3D convolution, causal in time: `pad_t` past frames (history or zeros) are prepended; spatial
  padding symmetric. `__call__(x, history)` -> `(y, history')` with the last `pad_t` input frames.

  kernel (kt, kh, kw), stride in time `stride_t`, `pad_t` frames of history, `pad_s` pixels a side.
  """

  def __init__(self, in_dim, out_dim, kernel=(3, 3, 3), *, pad_t=2, pad_s=1, stride_t=1,
               numerics: Numerics, param_dtype, rngs: nnx.Rngs):
    self.pad_t, self.pad_s, self.stride_t = pad_t, pad_s, stride_t
    self.numerics = numerics
    self.kernel = _param(rngs, (*kernel, in_dim, out_dim), param_dtype)
    self.bias = _param(rngs, (out_dim,), param_dtype, _zeros)

  def conv(self, x):
    """The plain (valid-in-time) convolution of `x` `[B, T, H, W, C]`."""
    dtype = self.numerics.dtype
    y = jax.lax.conv_general_dilated(
        x.astype(dtype), self.kernel[...].astype(dtype), window_strides=(self.stride_t, 1, 1),
        padding=((0, 0), (self.pad_s, self.pad_s), (self.pad_s, self.pad_s)),
        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"), precision=self.numerics.precision)
    return y + self.bias[...].astype(dtype)

  def __call__(self, x, history=None):
    if self.pad_t == 0:
      return self.conv(x), ()
    if history is None:
      history = jnp.zeros((x.shape[0], self.pad_t, *x.shape[2:]), x.dtype)
    padded = jnp.concatenate([history.astype(x.dtype), x], axis=1)
    return self.conv(padded), padded[:, -self.pad_t:]


class Conv2d(nnx.Module):
  """Per-frame 2D convolution `[kh, kw, in, out]` with explicit (top, bottom), (left, right) padding."""

  def __init__(self, in_dim, out_dim, *, stride=1, padding=((1, 1), (1, 1)), numerics: Numerics,
               param_dtype, rngs: nnx.Rngs):
    self.stride, self.padding, self.numerics = stride, tuple(map(tuple, padding)), numerics
    self.kernel = _param(rngs, (3, 3, in_dim, out_dim), param_dtype)
    self.bias = _param(rngs, (out_dim,), param_dtype, _zeros)

  def __call__(self, x):
    b, t = x.shape[:2]
    dtype = self.numerics.dtype
    y = jax.lax.conv_general_dilated(
        x.reshape(b * t, *x.shape[2:]).astype(dtype), self.kernel[...].astype(dtype),
        window_strides=(self.stride, self.stride), padding=self.padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=self.numerics.precision)
    y = y + self.bias[...].astype(dtype)
    return y.reshape(b, t, *y.shape[1:])


class PointwiseConv(nnx.Module):
  """A 1x1(x1) convolution: a matmul over channels, kernel `[in, out]`."""

  def __init__(self, in_dim, out_dim, *, numerics: Numerics, param_dtype, rngs: nnx.Rngs):
    self.numerics = numerics
    self.kernel = _param(rngs, (in_dim, out_dim), param_dtype)
    self.bias = _param(rngs, (out_dim,), param_dtype, _zeros)

  def __call__(self, x):
    dtype = self.numerics.dtype
    y = jnp.matmul(x.astype(dtype), self.kernel[...].astype(dtype), precision=self.numerics.precision)
    return y + self.bias[...].astype(dtype)


class RMSNorm(nnx.Module):
  """Wan's `RMS_norm`: L2-normalise over channels, times sqrt(C) and a learned `gamma[C]` (fp32 math)."""

  def __init__(self, dim, *, param_dtype):
    self.gamma = make_param(nnx.initializers.ones_init(), None, (dim,), param_dtype, (None,))

  def __call__(self, x):
    x32 = x.astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(jnp.square(x32), axis=-1, keepdims=True))
    y = x32 / jnp.maximum(norm, 1e-12) * (x.shape[-1] ** 0.5) * self.gamma[...].astype(jnp.float32)
    return y.astype(x.dtype)


class ResidualBlock(nnx.Module):
  """RMS -> SiLU -> conv3 -> RMS -> SiLU -> (dropout: inference, none) -> conv3, plus a shortcut
  (a 1x1x1 conv when the widths differ). Cache: the two convs' histories."""

  def __init__(self, in_dim, out_dim, *, numerics, param_dtype, rngs):
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.norm1 = RMSNorm(in_dim, param_dtype=param_dtype)
    self.conv1 = CausalConv3d(in_dim, out_dim, **kw)
    self.norm2 = RMSNorm(out_dim, param_dtype=param_dtype)
    self.conv2 = CausalConv3d(out_dim, out_dim, **kw)
    self.conv_shortcut = PointwiseConv(in_dim, out_dim, **kw) if in_dim != out_dim else nnx.data(None)

  def __call__(self, x, cache=None):
    history1, history2 = (None, None) if cache is None else cache
    shortcut = x if self.conv_shortcut is None else self.conv_shortcut(x)
    h, history1 = self.conv1(jax.nn.silu(self.norm1(x)), history1)
    h, history2 = self.conv2(jax.nn.silu(self.norm2(h)), history2)
    return h + shortcut, (history1, history2)


class AttentionBlock(nnx.Module):
  """Single-head self-attention over the pixels of each frame (RMS norm, 1x1 qkv, 1x1 proj, residual)."""

  def __init__(self, dim, *, numerics, param_dtype, rngs):
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.norm = RMSNorm(dim, param_dtype=param_dtype)
    self.to_qkv = PointwiseConv(dim, 3 * dim, **kw)
    self.proj = PointwiseConv(dim, dim, **kw)
    self.numerics = numerics

  def __call__(self, x):
    b, t, h, w, c = x.shape
    qkv = self.to_qkv(self.norm(x)).reshape(b * t, h * w, 3, c)
    q, k, v = (qkv[:, :, i] for i in range(3))
    prec = self.numerics.precision
    logits = jnp.einsum("bqc,bkc->bqk", q, k, precision=prec, preferred_element_type=jnp.float32)
    weights = jax.nn.softmax(logits * (c ** -0.5), axis=-1).astype(v.dtype)
    out = jnp.einsum("bqk,bkc->bqc", weights, v, precision=prec)
    return self.proj(out.reshape(b, t, h, w, c)) + x.astype(out.dtype)


class Resample(nnx.Module):
  """Wan's `Resample`: per-frame 2x spatial down/up sampling, plus a temporal 2x for the "3d" modes.

  downsample: zero-pad right/bottom, 3x3 stride-2 conv; "downsample3d" then a (3, 1, 1) stride-2
    time conv over [last frame of the previous chunk ; this chunk] (the first chunk passes through).
  upsample: "upsample3d" first a (3, 1, 1) causal time conv to 2C channels, interleaved into 2T frames
    (skipped on the first chunk: frame 0 stays one frame); then nearest 2x and a 3x3 conv to `out_dim`.
  """

  MODES = ("downsample2d", "downsample3d", "upsample2d", "upsample3d")

  def __init__(self, dim, mode, *, out_dim=None, numerics, param_dtype, rngs):
    if mode not in self.MODES:
      raise ValueError(f"Resample mode: expected one of {self.MODES}, got {mode!r}")
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.mode = mode
    if mode.startswith("down"):
      self.conv = Conv2d(dim, dim, stride=2, padding=((0, 1), (0, 1)), **kw)
    else:
      self.conv = Conv2d(dim, out_dim or dim // 2, **kw)
    if mode == "downsample3d":
      self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), pad_t=0, pad_s=0, stride_t=2, **kw)
    elif mode == "upsample3d":
      self.time_conv = CausalConv3d(dim, 2 * dim, (3, 1, 1), pad_t=CACHE_T, pad_s=0, **kw)
    else:
      self.time_conv = nnx.data(None)

  def __call__(self, x, cache=None):
    new_cache = ()
    if self.mode == "upsample3d":
      if cache is None:  # first chunk: no temporal upsampling, a zero history for the next chunk
        new_cache = jnp.zeros((x.shape[0], CACHE_T, *x.shape[2:]), x.dtype)
      else:
        y, new_cache = self.time_conv(x, cache)
        b, t, h, w, _ = y.shape
        # Channels [0, C) are the even output frames, [C, 2C) the odd ones.
        x = y.reshape(b, t, h, w, 2, -1).transpose(0, 1, 4, 2, 3, 5).reshape(b, 2 * t, h, w, -1)
    if self.mode.startswith("up"):
      x = jnp.repeat(jnp.repeat(x, 2, axis=2), 2, axis=3)  # nearest(-exact) 2x
      return self.conv(x), new_cache
    x = self.conv(x)
    if self.mode == "downsample3d":
      new_cache = x[:, -1:]
      if cache is not None:
        x = self.time_conv.conv(jnp.concatenate([cache.astype(x.dtype), x], axis=1))
    return x, new_cache


def avg_down(x, out_dim, factor_t, factor_s):
  """Wan2.2's parameter-free `AvgDown3D` shortcut: space/time-to-channel, then the mean of each group of
  `C * factor / out_dim` channels (channel order (c, t, row, col)); the past is zero-padded to a
  multiple of `factor_t` frames."""
  b, t, h, w, c = x.shape
  pad_t = (-t) % factor_t
  if pad_t:
    x = jnp.concatenate([jnp.zeros((b, pad_t, h, w, c), x.dtype), x], axis=1)
    t += pad_t
  x = x.reshape(b, t // factor_t, factor_t, h // factor_s, factor_s, w // factor_s, factor_s, c)
  x = x.transpose(0, 1, 3, 5, 7, 2, 4, 6)
  x = x.reshape(*x.shape[:4], out_dim, -1)
  return jnp.mean(x.astype(jnp.float32), axis=-1).astype(x.dtype)


def dup_up(x, out_dim, factor_t, factor_s, *, first_chunk):
  """Wan2.2's parameter-free `DupUp3D` shortcut: repeat channels, then channel-to-space/time (channel
  order (c, t, row, col)); the first chunk drops its first `factor_t - 1` frames (frame 0 is one frame)."""
  b, t, h, w, c = x.shape
  x = jnp.repeat(x, out_dim * factor_t * factor_s * factor_s // c, axis=-1)
  x = x.reshape(b, t, h, w, out_dim, factor_t, factor_s, factor_s)
  x = x.transpose(0, 1, 5, 2, 6, 3, 7, 4).reshape(b, t * factor_t, h * factor_s, w * factor_s, out_dim)
  return x[:, factor_t - 1:] if first_chunk else x


def _run_stage(resnets, resample, x, cache):
  """A stage's residual blocks, then its optional resample, each with its slot of the chunk cache
  (`None`: the first chunk); the resample's slot is () when there is none."""
  caches = [None] * (len(resnets) + 1) if cache is None else list(cache)
  h = x
  for i, resnet in enumerate(resnets):
    h, caches[i] = resnet(h, caches[i])
  if resample is not None:
    h, caches[-1] = resample(h, caches[-1])
  else:
    caches[-1] = ()
  return h, tuple(caches)


class DownBlock(nnx.Module):
  """One encoder stage: `num_res_blocks` residual blocks, then an optional `Resample` (downsampler).

  residual (Wan2.2): the stage adds `avg_down` of its input (a parameter-free shortcut).
  """

  def __init__(self, in_dim, out_dim, num_res_blocks, *, down_mode, residual, numerics, param_dtype, rngs):
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.resnets = nnx.List([ResidualBlock(in_dim if i == 0 else out_dim, out_dim, **kw)
                             for i in range(num_res_blocks)])
    self.downsampler = Resample(out_dim, down_mode, **kw) if down_mode else nnx.data(None)
    self.residual, self.out_dim = residual, out_dim
    self.factors = (2 if down_mode == "downsample3d" else 1, 2 if down_mode else 1)

  def __call__(self, x, cache=None):
    h, caches = _run_stage(self.resnets, self.downsampler, x, cache)
    if self.residual:
      h = h + avg_down(x, self.out_dim, *self.factors).astype(h.dtype)
    return h, caches


class UpBlock(nnx.Module):
  """One decoder stage: `num_res_blocks + 1` residual blocks, then an optional `Resample` (upsampler).

  residual (Wan2.2): the stage adds `dup_up` of its input; its upsampler keeps the width (`out_dim`),
  Wan2.1's halves it (and the next stage's input is halved to match).
  """

  def __init__(self, in_dim, out_dim, num_res_blocks, *, up_mode, residual, numerics, param_dtype, rngs):
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.resnets = nnx.List([ResidualBlock(in_dim if i == 0 else out_dim, out_dim, **kw)
                             for i in range(num_res_blocks + 1)])
    self.upsampler = (Resample(out_dim, up_mode, out_dim=out_dim if residual else out_dim // 2, **kw)
                      if up_mode else nnx.data(None))
    self.residual = residual and bool(up_mode)
    self.out_dim = out_dim
    self.factors = (2 if up_mode == "upsample3d" else 1, 2)

  def __call__(self, x, cache=None):
    first_chunk = cache is None
    h, caches = _run_stage(self.resnets, self.upsampler, x, cache)
    if self.residual:
      h = h + dup_up(x, self.out_dim, *self.factors, first_chunk=first_chunk).astype(h.dtype)
    return h, caches


class MidBlock(nnx.Module):
  """Residual block, per-frame attention, residual block (Wan's `middle`)."""

  def __init__(self, dim, *, numerics, param_dtype, rngs):
    kw = dict(numerics=numerics, param_dtype=param_dtype, rngs=rngs)
    self.resnets = nnx.List([ResidualBlock(dim, dim, **kw) for _ in range(2)])
    self.attention = AttentionBlock(dim, **kw)

  def __call__(self, x, cache=None):
    cache0, cache1 = (None, None) if cache is None else cache
    x, cache0 = self.resnets[0](x, cache0)
    x, cache1 = self.resnets[1](self.attention(x), cache1)
    return x, (cache0, cache1)


# ---------------------------------------------------------------------------------------------------
# The networks (`config`: a models.vae.VAEConfig)


class Encoder(nnx.Module):
  """conv_in -> stages (residual blocks + downsampler) -> mid block -> RMS, SiLU, conv_out (2 z)."""

  def __init__(self, config, *, rngs: nnx.Rngs):
    kw = dict(numerics=config.numerics(), param_dtype=jnp.dtype(config.param_dtype), rngs=rngs)
    dims = [config.base_dim * m for m in (1, *config.dim_mult)]
    last = len(config.dim_mult) - 1
    self.conv_in = CausalConv3d(config.pixel_channels, dims[0], **kw)
    self.down_blocks = nnx.List([
        DownBlock(dims[i], dims[i + 1], config.num_res_blocks, residual=config.is_residual,
                  down_mode=None if i == last else
                  ("downsample3d" if config.temporal_downsample[i] else "downsample2d"), **kw)
        for i in range(last + 1)])
    self.mid_block = MidBlock(dims[-1], **kw)
    self.norm_out = RMSNorm(dims[-1], param_dtype=kw["param_dtype"])
    self.conv_out = CausalConv3d(dims[-1], 2 * config.z_dim, **kw)

  def __call__(self, x, cache=None):
    n = len(self.down_blocks)
    caches = [None] * (n + 3) if cache is None else list(cache)
    x, caches[0] = self.conv_in(x, caches[0])
    for i, block in enumerate(self.down_blocks):
      x, caches[1 + i] = block(x, caches[1 + i])
    x, caches[n + 1] = self.mid_block(x, caches[n + 1])
    x, caches[n + 2] = self.conv_out(jax.nn.silu(self.norm_out(x)), caches[n + 2])
    return x, tuple(caches)


class Decoder(nnx.Module):
  """conv_in -> mid block -> stages (residual blocks + upsampler) -> RMS, SiLU, conv_out (pixels)."""

  def __init__(self, config, *, rngs: nnx.Rngs):
    kw = dict(numerics=config.numerics(), param_dtype=jnp.dtype(config.param_dtype), rngs=rngs)
    mult = config.dim_mult
    dims = [config.decoder_dim * m for m in (mult[-1], *mult[::-1])]
    temporal_upsample = config.temporal_downsample[::-1]
    last = len(mult) - 1
    self.conv_in = CausalConv3d(config.z_dim, dims[0], **kw)
    self.mid_block = MidBlock(dims[0], **kw)
    up_blocks = []
    for i in range(last + 1):
      # Wan2.1's upsamplers halve the width, so every later stage reads half of its nominal input.
      in_dim = dims[i] // 2 if i > 0 and not config.is_residual else dims[i]
      mode = None if i == last else ("upsample3d" if temporal_upsample[i] else "upsample2d")
      up_blocks.append(UpBlock(in_dim, dims[i + 1], config.num_res_blocks, up_mode=mode,
                               residual=config.is_residual, **kw))
    self.up_blocks = nnx.List(up_blocks)
    self.norm_out = RMSNorm(dims[-1], param_dtype=kw["param_dtype"])
    self.conv_out = CausalConv3d(dims[-1], config.pixel_channels, **kw)

  def __call__(self, x, cache=None):
    n = len(self.up_blocks)
    caches = [None] * (n + 3) if cache is None else list(cache)
    x, caches[0] = self.conv_in(x, caches[0])
    x, caches[1] = self.mid_block(x, caches[1])
    for i, block in enumerate(self.up_blocks):
      x, caches[2 + i] = block(x, caches[2 + i])
    x, caches[n + 2] = self.conv_out(jax.nn.silu(self.norm_out(x)), caches[n + 2])
    return x, tuple(caches)


class WanVAE(nnx.Module):
  """Encoder, `quant_conv` (2z -> 2z: mean, log-variance), `post_quant_conv` (z -> z), decoder."""

  def __init__(self, config, *, rngs: nnx.Rngs):
    kw = dict(numerics=config.numerics(), param_dtype=jnp.dtype(config.param_dtype), rngs=rngs)
    self.encoder = Encoder(config, rngs=rngs)
    self.quant_conv = PointwiseConv(2 * config.z_dim, 2 * config.z_dim, **kw)
    self.post_quant_conv = PointwiseConv(config.z_dim, config.z_dim, **kw)
    self.decoder = Decoder(config, rngs=rngs)
