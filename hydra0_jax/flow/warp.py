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

With `erase`, the warp also takes the robot out of where it was. Moving the first frame's pixels leaves the
robot's frame-0 image where no track reaches at frame k, and the models trained on that prior drew a faded
copy of the frame-0 arm behind the moved one (docs/results.md, 2026-12-25). The vacated weight V_k splats,
at each track's frame-0 position, how far it has moved since (its displacement in latent cells, clipped to 1;
1 once it is no longer seen), and the erase weight E_k = clip(min(2 V_k, 1) - G_k, 0) is the part of a cell
that the flow vacated and does not cover again (saturated at half coverage: a splat's weight falls off within
a cell, and the robot's rim would otherwise stay half-erased). There the warped frame shows an estimate of the
background behind the robot: the first frame with the footprint F of its frame-0 tracks masked out (kept
weight 1 - min(2 F, 1), upsampled), filled in from the pixels around it by a push-pull pyramid. A warped pixel
is G moved + E background + (1 - G - E) first frame. The background behind the robot was never seen, so the
estimate is a smooth fill, not a reconstruction; the network still has to draw it.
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


def vacated_field(tracks_norm, visible, grid: tuple[int, int], *, beta: float = 220.0, top_k: int = 2,
                  impl: str = "scatter"):
  """(V `[K, h, w]`, F `[h, w]`) for one sample (module docstring, `erase`): V the splat at the tracks' frame-0
  positions of how far each moved since, in cells of this grid, clipped to [0, 1] per track (1 once it is not
  seen at frame k); F the footprint of the tracks seen at frame 0, their frame-0 splat weight clipped to [0, 1].
  Arguments as `displacement_field`."""
  tracks_norm = jnp.asarray(tracks_norm, jnp.float32)
  visible = jnp.asarray(visible, bool)
  h, w = (int(x) for x in grid)
  cell = 2.0 / float(min(h, w))  # one cell in normalised units (architecture.md §3)
  moved = jnp.linalg.norm(tracks_norm - tracks_norm[:1], axis=-1) / cell
  moved = jnp.where(visible, jnp.clip(moved, 0.0, 1.0), 1.0)  # [K, N]
  at_start = jnp.broadcast_to(tracks_norm[:1], tracks_norm.shape)
  seen = jnp.broadcast_to(visible[:1], visible.shape)  # presence m_{n,0} at every k: where it was, not where it is
  total, weight = motion.splat(moved[..., None], at_start, seen, grid, beta=beta, top_k=top_k, impl=impl)
  return jnp.clip(total[..., 0], 0.0, 1.0), jnp.clip(weight[0], 0.0, 1.0)


def fill_background(frame, keep, *, levels: int = 6) -> jax.Array:
  """`[H, W, 3]`: `frame` where `keep` `[H, W]` (in [0, 1]) is 1, elsewhere filled in from the kept pixels around
  it by a push-pull pyramid: each level is the kept-weighted mean of the frame at 1 / 2^l of the size (area
  averaging), the coarsest level fills everything, and each finer level replaces it where at least half its
  area is kept."""
  frame = jnp.asarray(frame, jnp.float32)
  keep = jnp.clip(jnp.asarray(keep, jnp.float32), 0.0, 1.0)
  height, width, channels = frame.shape
  fill = None
  for level in range(levels, -1, -1):
    size = (max(1, height >> level), max(1, width >> level))
    num = jax.image.resize(frame * keep[..., None], (*size, channels), "linear", antialias=True)
    den = jax.image.resize(keep, size, "linear", antialias=True)
    estimate = num / jnp.maximum(den, 1e-6)[..., None]
    if fill is not None:
      coarse = jax.image.resize(fill, (*size, channels), "linear")
      trust = jnp.clip(2.0 * den, 0.0, 1.0)[..., None]
      estimate = trust * estimate + (1.0 - trust) * coarse
    fill = estimate
  return keep[..., None] * frame + (1.0 - keep[..., None]) * fill


def warp_frames(first_frame, displacement, gate, erase=None, background=None) -> jax.Array:
  """Frames `[K, H, W, 3]` of the first frame `[H, W, 3]` moved by a displacement field on a coarser grid of
  cells (`displacement` `[K, h, w, 2]` normalised, `gate` `[K, h, w]`, H / h = W / w = the stride).

  Both fields are upsampled bilinearly with half-pixel centres (cell j's centre is pixel (j + 1/2) H / h),
  the frame is sampled bilinearly at p - D(p) (edges clamped) and blended with the unmoved frame by the gate.
  With `erase` `[K, h, w]` (upsampled the same way) and `background` `[H, W, 3]`, a pixel is
  G moved + E' background + (1 - G - E') first frame, E' = min(E, 1 - G) (module docstring)."""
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
  if erase is None:
    return g[..., None] * moved + (1.0 - g[..., None]) * frame[None]
  e = jax.image.resize(jnp.asarray(erase, jnp.float32), (k, height, width), "linear")
  e = jnp.clip(e, 0.0, 1.0 - g)[..., None]
  g = g[..., None]
  return g * moved + e * jnp.asarray(background, jnp.float32)[None] + (1.0 - g - e) * frame[None]


def pixel_warp_prior(codec, first_latent, latent_tracks, latent_visible, *, beta: float = 220.0, top_k: int = 2,
                     impl: str = "scatter", erase: bool = False) -> jax.Array:
  """The change `[B, K, h, w, C]` the action flow implies through pixels (module docstring), zero at k = 0.

  codec: a weight-free linear codec (its `decode` of the first latent frame is the first frame it sees);
  first_latent `[B, h, w, C]`; latent_tracks `[B, K, N, 2]` normalised, latent_visible `[B, K, N]`; erase (static):
  also replace what the flow vacated by the background estimate (module docstring)."""
  first_latent = jnp.asarray(first_latent, jnp.float32)
  _, h, w, _ = first_latent.shape
  first = codec.decode(first_latent[:, None])[:, 0]  # [B, H, W, 3]
  field = jax.vmap(lambda x, v: displacement_field(x, v, (h, w), beta=beta, top_k=top_k, impl=impl))
  d, g = field(latent_tracks, latent_visible)
  if erase:
    vacated = jax.vmap(lambda x, v: vacated_field(x, v, (h, w), beta=beta, top_k=top_k, impl=impl))
    v, footprint = vacated(latent_tracks, latent_visible)
    height, width = first.shape[1:3]
    # Both are saturated at half a cell's coverage: a splat's weight falls off within a cell, and at the robot's
    # edge a half-covered cell is still robot (otherwise its rim stays, half-erased, or colours the fill).
    keep = 1.0 - jnp.clip(2.0 * jax.image.resize(footprint, (footprint.shape[0], height, width), "linear"), 0.0, 1.0)
    background = jax.vmap(fill_background)(first, keep)
    e = jnp.clip(jnp.clip(2.0 * v, 0.0, 1.0) - g, 0.0, 1.0)
    frames = jax.vmap(warp_frames)(first, d[:, 1:], g[:, 1:], e[:, 1:], background)
  else:
    frames = jax.vmap(warp_frames)(first, d[:, 1:], g[:, 1:])  # [B, K - 1, H, W, 3]
  video = jnp.concatenate([first[:, None], jnp.repeat(frames, codec.temporal_stride, axis=1)], axis=1)
  encoded = codec.encode(video)
  return encoded - encoded[:, :1]
