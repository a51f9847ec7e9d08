"""Video codecs: the protocol every VAE follows, and a lossless space-time pixel-shuffle codec for tests.

A codec maps a video [B, T, H, W, 3] in [-1, 1] to latents [B, K, h, w, C] in Wan's causal temporal
layout (architecture.md §3 "Latent time"): T = 1 + 4 (K - 1); latent 0 <- frame 0 alone, latent k >= 1 <- frames
4k-3 .. 4k; h = H / s, w = W / s for the spatial stride s. Channels-last throughout. The Wan2.1 / Wan2.2
VAEs (strides 4x8x8 with 16 channels, 4x16x16 with 48) implement the same protocol in the VAE issue.

`DCTCodec` (below) is the lossy, Wan-rate variant for training small models.

`PixelShuffleCodec` is that layout without learning: each latent cell stacks the s x s pixels of its
patch for the 4 frames of its group, so C = 4 * 3 * s^2 and the round trip is exact. Channel order is
(frame in group, row in patch, column in patch, rgb), rgb fastest:

    latent[b, k, i, j, ((f * s + p) * s + q) * 3 + c] = video[b, frame(k, f), i * s + p, j * s + q, c],
    frame(0, f) = 0 (frame 0 repeated 4 times), frame(k, f) = 4k - 3 + f for k >= 1.

Repeating frame 0 (rather than zero-padding it) keeps every latent frame a "4-frame clip" with the same
statistics, and mirrors how Wan's I2V mask repeats frame 0 four times (notes motion_conditioning.md §3.3).
Decoding returns frame 0 exactly where its 4 copies agree (always after `encode`) and their mean where
they do not (a latent that came out of a model: the least-squares frame).

`pristine(codec, first_frame, num_frames)` is the I2V condition latent of Wan2.2 I2V-A14B (paper appendix
"Wan2.2 Implementation"): the codec's encoding of the video [first image, zero frames...]. A codec may
offer its own `pristine` method: the linear codecs here do (latent 0 of the image, then exact zeros: a
zero block encodes to zero); a Wan VAE encodes the whole video, whose later latents are far from zero.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int


@runtime_checkable
class Codec(Protocol):
  """What the DiT, the data pipeline and the rollout rely on; a pure-function encode / decode pair."""

  @property
  def channels(self) -> int: ...  # C of the latents
  @property
  def temporal_stride(self) -> int: ...  # 4: latent k >= 1 covers 4 frames
  @property
  def spatial_stride(self) -> int: ...  # pixels per latent cell along H and W

  def encode(self, video: jax.Array) -> jax.Array: ...  # [B, T, H, W, 3] in [-1, 1] -> [B, K, h, w, C]
  def decode(self, latents: jax.Array) -> jax.Array: ...  # [B, K, h, w, C] -> [B, T, H, W, 3]


def num_latent_frames(num_frames: int, temporal_stride: int = 4) -> int:
  """K for T video frames, T = 1 + stride (K - 1); a ValueError for other T."""
  if not is_int(num_frames) or num_frames < 1 \
      or (num_frames - 1) % temporal_stride:
    raise ValueError(f"num_frames: expected T = 1 + {temporal_stride} (K - 1) for some K >= 1 "
                     f"(1, {1 + temporal_stride}, {1 + 2 * temporal_stride}, ...), got {num_frames!r}")
  return 1 + (int(num_frames) - 1) // temporal_stride


def pristine_video(first_frame, num_frames: int, temporal_stride: int = 4) -> jax.Array:
  """[image, zero frames]: `[B, 1 + stride (K - 1), H, W, 3]` for the first frame `[B, H, W, 3]` in [-1, 1] and
  K = num_frames latent frames (diffusers' `WanImageToVideoPipeline.prepare_latents`: video_condition)."""
  frame = jnp.asarray(first_frame, jnp.float32)
  if frame.ndim != 4 or frame.shape[-1] != 3:
    raise ValueError(f"first_frame: expected [B, H, W, 3] in [-1, 1], got shape {frame.shape}")
  t = num_video_frames(num_frames, temporal_stride)
  return jnp.concatenate([frame[:, None], jnp.zeros((frame.shape[0], t - 1) + frame.shape[1:], frame.dtype)], axis=1)


def pristine(codec, first_frame, num_frames: int) -> jax.Array:
  """The I2V pristine latent `[B, K, h, w, C]` (float32) of the first frame `[B, H, W, 3]` in [-1, 1] over K =
  num_frames latent frames: `codec.pristine` where the codec has one (module docstring), else
  `codec.encode(pristine_video(...))` (a Wan VAE: normalised by its latents_mean / std as `encode` is)."""
  own = getattr(codec, "pristine", None)
  if own is not None:
    return jnp.asarray(own(first_frame, num_frames), jnp.float32)
  return jnp.asarray(codec.encode(pristine_video(first_frame, num_frames, codec.temporal_stride)), jnp.float32)


def _linear_pristine(codec, first_frame, num_frames: int) -> jax.Array:
  """Latent 0 of the image, zeros after it: `encode(pristine_video)` of a block-wise linear codec, without
  encoding the zeros."""
  frame = jnp.asarray(first_frame, jnp.float32)
  if frame.ndim != 4 or frame.shape[-1] != 3:
    raise ValueError(f"first_frame: expected [B, H, W, 3] in [-1, 1], got shape {frame.shape}")
  num_video_frames(num_frames, codec.temporal_stride)  # validates K
  first = codec.encode(frame[:, None])
  return jnp.concatenate([first, jnp.zeros((first.shape[0], num_frames - 1) + first.shape[2:], first.dtype)], axis=1)


def num_video_frames(num_latents: int, temporal_stride: int = 4) -> int:
  """T = 1 + stride (K - 1) video frames for K latent frames."""
  if not is_int(num_latents) or num_latents < 1:
    raise ValueError(f"num_latents: expected an integer >= 1, got {num_latents!r}")
  return 1 + temporal_stride * (int(num_latents) - 1)


@dataclasses.dataclass(frozen=True)
class PixelShuffleCodec:
  """Lossless space-time pixel shuffle in Wan's temporal layout (module docstring for the channel order).

  spatial_stride: s; H and W must be multiples of it. temporal_stride: the group length (4, as Wan).
  """
  spatial_stride: int = 8
  temporal_stride: int = 4
  linear = True  # decode(a + b) = decode(a) + decode(b) (rollout.decode relies on it)

  def __post_init__(self):
    for name in ("spatial_stride", "temporal_stride"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")

  @property
  def channels(self) -> int:
    return self.temporal_stride * 3 * self.spatial_stride ** 2

  def latent_shape(self, video_shape: tuple[int, ...]) -> tuple[int, ...]:
    """[B, T, H, W, 3] -> [B, K, H / s, W / s, C], validating T, H and W."""
    if len(video_shape) != 5 or video_shape[-1] != 3:
      raise ValueError(f"video: expected shape [B, T, H, W, 3], got {tuple(video_shape)}")
    b, t, height, width, _ = video_shape
    s = self.spatial_stride
    if height % s or width % s:
      raise ValueError(f"video: expected H and W multiples of spatial_stride {s}, got H = {height}, W = {width}")
    return (b, num_latent_frames(t, self.temporal_stride), height // s, width // s, self.channels)

  def encode(self, video):
    """video [B, T, H, W, 3] (float, in [-1, 1]) -> latents [B, K, H / s, W / s, 4 * 3 * s^2], same dtype."""
    video = jnp.asarray(video)
    b, k, h, w, c = self.latent_shape(video.shape)
    s, g = self.spatial_stride, self.temporal_stride
    # Frame 0 forms a group of its own, filled with g copies, so every latent frame has g frames.
    groups = jnp.concatenate([jnp.repeat(video[:, :1], g, axis=1), video[:, 1:]], axis=1)
    groups = groups.reshape(b, k, g, h, s, w, s, 3)
    return groups.transpose(0, 1, 3, 5, 2, 4, 6, 7).reshape(b, k, h, w, c)

  def pristine(self, first_frame, num_frames: int):
    """The I2V pristine latent `[B, K, h, w, C]` (module docstring `pristine`): exact, zeros after latent 0."""
    return _linear_pristine(self, first_frame, num_frames)

  def decode(self, latents):
    """latents [B, K, h, w, C] -> video [B, 1 + 4 (K - 1), h s, w s, 3], same dtype."""
    latents = jnp.asarray(latents)
    if latents.ndim != 5 or latents.shape[-1] != self.channels:
      raise ValueError(f"latents: expected shape [B, K, h, w, {self.channels}], got {latents.shape}")
    b, k, h, w, _ = latents.shape
    s, g = self.spatial_stride, self.temporal_stride
    groups = latents.reshape(b, k, h, w, g, s, s, 3).transpose(0, 1, 4, 2, 5, 3, 6, 7)
    groups = groups.reshape(b, k, g, h * s, w * s, 3)
    # The g copies of frame 0 are identical after `encode`: return them bit for bit; a latent that came
    # out of a model gets their mean (the least-squares frame).
    copies = groups[:, 0]
    same = jnp.all(copies == copies[:, :1], axis=1)
    first = jnp.where(same, copies[:, 0], jnp.mean(copies, axis=1))[:, None]
    return jnp.concatenate([first, groups[:, 1:].reshape(b, (k - 1) * g, h * s, w * s, 3)], axis=1)


def _dct_matrix(n: int) -> np.ndarray:
  """Orthonormal DCT-II `[n, n]` (row k = frequency k), float64."""
  k, x = np.arange(n)[:, None], np.arange(n)[None, :]
  m = np.cos(np.pi * (2 * x + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
  m[0] /= np.sqrt(2.0)
  return m


# Orthonormal opponent colour basis: luminance, red-blue, green-magenta (rows).
_COLOUR = np.array([[1, 1, 1], [1, 0, -1], [1, -2, 1]], np.float64) / np.sqrt([[3.0], [2.0], [6.0]])


@dataclasses.dataclass(frozen=True)
class DCTCodec:
  """A weight-free *lossy* codec with Wan-like compression: each latent cell keeps the `channels` lowest
  frequencies of the 3D DCT (4 frames x s x s pixels) x opponent-colour transform of its block.

  Why: the lossless pixel shuffle gives 4 * 3 * s^2 channels per cell, which a small DiT cannot carry
  through its width (a 768-value patch into a 96-wide token loses most of the noise it must predict, so
  flow matching plateaus); the Wan VAEs compress 48x (16 channels for 4 x 8 x 8 x 3 values). This codec
  reaches the same rate with an orthonormal basis truncated in order of frequency (luminance first, then
  by the sum of the temporal, vertical, horizontal and colour indices), so `decode(encode(x))` is the
  least-squares reconstruction from the kept coefficients, exact when `channels` = 4 * 3 * s^2.
  Latents are whitened as the Wan VAEs' are by fixed per-channel constants: coefficient r (in the order
  above) is divided by 0.4 sqrt(P) for r = 0 (the block mean / 0.4) and by 0.15 sqrt(P) (1 + r)^-0.75
  for r >= 1, a power law fitted to the coefficient spread of the built-in corpus (P = 4 * 3 * s^2; the
  fit is within 0.5-6x of every channel's std for s = 4, 8 and 16-48 channels), so every channel enters
  flow matching near unit scale. Latent 0 is frame 0 repeated (Wan's causal layout, as the pixel shuffle).
  """
  spatial_stride: int = 4
  temporal_stride: int = 4
  channels: int = 16
  linear = True  # decode is a linear map (rollout.decode relies on it)

  def __post_init__(self):
    PixelShuffleCodec(self.spatial_stride, self.temporal_stride)  # validates the strides
    full = self.temporal_stride * 3 * self.spatial_stride ** 2
    if not is_int(self.channels) or not 1 <= self.channels <= full:
      raise ValueError(f"channels: expected an integer in [1, {full}] (4 x 3 x s^2 for s = {self.spatial_stride}), "
                       f"got {self.channels!r}")

  @property
  def _shuffle(self) -> PixelShuffleCodec:
    return PixelShuffleCodec(self.spatial_stride, self.temporal_stride)

  def basis(self) -> tuple[np.ndarray, np.ndarray]:
    """(B `[4 * 3 * s^2, channels]` orthonormal columns in the pixel-shuffle channel order, the whitening
    weight of each column `[channels]`: latent = (block @ B) * weight); float32."""
    g, s = self.temporal_stride, self.spatial_stride
    full = np.kron(np.kron(np.kron(_dct_matrix(g), _dct_matrix(s)), _dct_matrix(s)), _COLOUR)  # rows: (ft, fy, fx, cc)
    ft, fy, fx, cc = np.meshgrid(np.arange(g), np.arange(s), np.arange(s), np.arange(3), indexing="ij")
    order = np.lexsort((fx.ravel(), fy.ravel(), ft.ravel(), cc.ravel(),
                        (ft + fy + fx + cc).ravel()))[:self.channels]
    rank = np.arange(self.channels, dtype=np.float64)
    spread = np.where(rank == 0, 0.4, 0.15 * (1.0 + rank) ** -0.75) * np.sqrt(full.shape[0])
    return full[order].T.astype(np.float32), (1.0 / spread).astype(np.float32)

  def encode(self, video):
    """video [B, T, H, W, 3] in [-1, 1] -> latents [B, K, H / s, W / s, channels] (float32)."""
    blocks = self._shuffle.encode(jnp.asarray(video, jnp.float32))
    b, scale = self.basis()
    return jnp.einsum("...p,pc->...c", blocks, b, precision=jax.lax.Precision.HIGHEST) * scale

  def pristine(self, first_frame, num_frames: int):
    """The I2V pristine latent `[B, K, h, w, C]` (module docstring `pristine`): exact, zeros after latent 0."""
    return _linear_pristine(self, first_frame, num_frames)

  def decode(self, latents):
    """latents [B, K, h, w, channels] -> video [B, 1 + 4 (K - 1), h s, w s, 3] (float32)."""
    latents = jnp.asarray(latents, jnp.float32)
    if latents.ndim != 5 or latents.shape[-1] != self.channels:
      raise ValueError(f"latents: expected shape [B, K, h, w, {self.channels}], got {latents.shape}")
    b, scale = self.basis()
    blocks = jnp.einsum("...c,pc->...p", latents / scale, b, precision=jax.lax.Precision.HIGHEST)
    return self._shuffle.decode(blocks)


# Weight-free codecs are static pytrees (no leaves, hashed by their fields): passed to `jax.jit` as
# arguments like the weight-carrying WanVAECodec (models/vae.py), whose parameters must be jit inputs
# rather than constants baked into every compiled step.
jax.tree_util.register_static(PixelShuffleCodec)
jax.tree_util.register_static(DCTCodec)
