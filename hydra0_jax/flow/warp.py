"""The pixel-space warp prior of the from-scratch recipe (models/world.py `WorldModel.prior = "pixel_warp"`).

Not part of the paper's method: a crutch for small models trained from nothing (docs/architecture.md "Recipe
for small models from scratch"). The network's predicted change is added to the change the action flow itself
implies, so a fresh model already moves what the flow moves. The latent-space version (`motion.warp_prior`)
carries each track's latent feature vector to its new cell; that is only right for a codec whose latents
translate with the image. The built-in DCT codec's do not: a block's coefficients beyond its mean change
completely when its content moves by a fraction of the 8-pixel block, so on the built-in `small` corpus the
latent warp left the error of the robot's windows where it was (0.998 of holding the first frame still, in
latent MSE over every cell), while this module's warp brought it to 0.65 (docs/results.md, 2026-12-22).

The warp here moves *pixels*: the tracks' displacements since frame 0 are splatted onto the latent grid with
the motion condition's own weights (`motion.splat`: Gaussian, top-k, presence m_{n,0} m_{n,k}), their weighted
mean is the displacement field D_k and the summed weight (clipped to 1) its gate G_k; both are upsampled to
pixels, and warped frame k takes the first frame's pixel at p - D_k(p) where G_k = 1, blends towards the
first frame's own pixel as G_k falls, and is the first frame where no track reaches. The warped frames,
each repeated over its latent frame's 4 video frames, are encoded by the same codec: the prior is that
encoding minus the first latent frame (zero at k = 0). A weight-free linear codec (DCT, pixel shuffle) does
this inside the training step at the cost of one more encode of the window.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydra0_jax.flow import motion


def displacement_field(tracks_norm, visible, grid: tuple[int, int], *, beta: float = 220.0, top_k: int = 2,
                       impl: str = "scatter"):
  """(D `[K, h, w, 2]`, G `[K, h, w]`) on an h x w grid of cells for one sample: D the weighted mean of the kept
  tracks' displacements x_{n,k} - x_{n,0} (normalised units, architecture.md §3; 0 where no track reaches), G
  their summed weight clipped to [0, 1]. tracks_norm `[K, N, 2]`, visible `[K, N]` (a track counts at frame k
  when seen at frames 0 and k)."""
  tracks_norm = jnp.asarray(tracks_norm, jnp.float32)
  total, weight = motion.splat(tracks_norm - tracks_norm[:1], tracks_norm, visible, grid, beta=beta, top_k=top_k,
                               impl=impl)
  reached = weight > 0
  mean = jnp.where(reached[..., None], total / jnp.where(reached, weight, 1.0)[..., None], 0.0)
  return mean, jnp.clip(weight, 0.0, 1.0)


def warp_frames(first_frame, displacement, gate) -> jax.Array:
  """Frames `[K, H, W, 3]` of the first frame `[H, W, 3]` moved by a displacement field on a coarser grid of
  cells (`displacement` `[K, h, w, 2]` normalised, `gate` `[K, h, w]`, H / h = W / w = the stride).

  Both fields are upsampled bilinearly with half-pixel centres (cell j's centre is pixel (j + 1/2) H / h),
  the frame is sampled bilinearly at p - D(p) (edges clamped) and blended with the unmoved frame by the gate."""
  frame = jnp.asarray(first_frame, jnp.float32)
  height, width, _ = frame.shape
  k = displacement.shape[0]
  pixels = 0.5 * float(min(height, width))  # normalised units -> pixels (architecture.md §3)
  d = jax.image.resize(jnp.asarray(displacement, jnp.float32), (k, height, width, 2), "linear") * pixels
  g = jax.image.resize(jnp.asarray(gate, jnp.float32), (k, height, width), "linear")
  rows, cols = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32),
                            indexing="ij")

  def one(d_k):  # pixel (i, j) reads the first frame at continuous index (i - dy, j - dx)
    coords = [rows - d_k[..., 1], cols - d_k[..., 0]]
    return jnp.stack([jax.scipy.ndimage.map_coordinates(frame[..., c], coords, order=1, mode="nearest")
                      for c in range(frame.shape[-1])], axis=-1)

  moved = jax.vmap(one)(d)
  return g[..., None] * moved + (1.0 - g[..., None]) * frame[None]


def pixel_warp_prior(codec, first_latent, latent_tracks, latent_visible, *, beta: float = 220.0, top_k: int = 2,
                     impl: str = "scatter") -> jax.Array:
  """The change `[B, K, h, w, C]` the action flow implies through pixels (module docstring), zero at k = 0.

  codec: a weight-free linear codec (its `decode` of the first latent frame is the first frame it sees);
  first_latent `[B, h, w, C]`; latent_tracks `[B, K, N, 2]` normalised, latent_visible `[B, K, N]`."""
  first_latent = jnp.asarray(first_latent, jnp.float32)
  _, h, w, _ = first_latent.shape
  first = codec.decode(first_latent[:, None])[:, 0]  # [B, H, W, 3]
  field = jax.vmap(lambda x, v: displacement_field(x, v, (h, w), beta=beta, top_k=top_k, impl=impl))
  d, g = field(latent_tracks, latent_visible)
  frames = jax.vmap(warp_frames)(first, d[:, 1:], g[:, 1:])  # [B, K - 1, H, W, 3]
  video = jnp.concatenate([first[:, None], jnp.repeat(frames, codec.temporal_stride, axis=1)], axis=1)
  encoded = codec.encode(video)
  return encoded - encoded[:, :1]
