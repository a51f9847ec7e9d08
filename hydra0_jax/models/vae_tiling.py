"""Spatial tiling of the Wan VAEs (models/vae.py), as diffusers' `tiled_encode` / `tiled_decode`.

Overlapping tiles, each blended linearly into the already-blended tiles above and to its left, then
cropped to the stride; the tiles are independent, so they run through one `lax.map` per tile shape
or, with `tile_sharding`, split over devices. `decode_layout` / `encode_layout` give the geometry.
Re-exported by models/vae.py (`vae.decode_tiled` etc.), which this module imports.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx

from hydra0_jax.models.vae import (VAEConfig, _check_latents, _check_video, _decode_patchified, _encode_patchified,
                                   _model, _pair, decode, encode, patchify, unpatchify)


def _blend(a, b, extent: int, axis: int):
  """b with its first `extent` rows (along axis) ramped linearly in from a's last ones."""
  extent = min(a.shape[axis], b.shape[axis], extent)
  if extent <= 0:
    return b
  shape = [1] * b.ndim
  shape[axis] = extent
  ramp = (jnp.arange(extent, dtype=jnp.float32) / extent).reshape(shape).astype(b.dtype)
  head = jax.lax.slice_in_dim(a, a.shape[axis] - extent, a.shape[axis], axis=axis) * (1 - ramp) \
      + jax.lax.slice_in_dim(b, 0, extent, axis=axis) * ramp
  return jnp.concatenate([head, jax.lax.slice_in_dim(b, extent, b.shape[axis], axis=axis)], axis=axis)


def _tiled(fn, x, *, tile, stride, out_stride, blend, out_size, tile_batch, tile_sharding=None):
  """diffusers' tiling over axes (2, 3) of `x`: tiles `x[.., i:i+tile, j:j+tile, :]` every `stride`;
  `fn` maps each (tiles of one shape go through one `lax.map`, `tile_batch` at a time; or, with
  `tile_sharding` (a sharding of the stacked tiles' leading axis), all at once, vmapped and split over
  its devices, the tile count padded to a multiple of them); each output tile is blended with the
  already-blended tiles above and to its left, cropped to `out_stride` and the mosaic to `out_size`."""
  rows = range(0, x.shape[2], stride[0])
  cols = range(0, x.shape[3], stride[1])
  groups: dict[tuple[int, int], list[tuple[int, int]]] = {}
  for i in rows:
    for j in cols:
      shape = (min(tile[0], x.shape[2] - i), min(tile[1], x.shape[3] - j))
      groups.setdefault(shape, []).append((i, j))
  outputs = {}
  for (th, tw), starts in groups.items():
    stacked = jnp.stack([x[:, :, i:i + th, j:j + tw] for i, j in starts])
    if tile_sharding is None:
      mapped = jax.lax.map(fn, stacked, batch_size=min(tile_batch, len(starts)))
    else:
      parts = math.prod(tile_sharding.mesh.shape[a] for a in _spec_axes(tile_sharding.spec))  # devices per tile axis
      padded = -len(starts) % parts
      stacked = jnp.concatenate([stacked, jnp.repeat(stacked[:1], padded, axis=0)]) if padded else stacked
      stacked = jax.lax.with_sharding_constraint(stacked, tile_sharding)
      mapped = jax.lax.with_sharding_constraint(jax.vmap(fn)(stacked), tile_sharding)
    outputs.update({start: mapped[n] for n, start in enumerate(starts)})
  blended: dict[tuple[int, int], jax.Array] = {}
  mosaic_rows = []
  for r, i in enumerate(rows):
    row = []
    for c, j in enumerate(cols):
      out = outputs[(i, j)]
      if r > 0:
        out = _blend(blended[(rows[r - 1], j)], out, blend[0], axis=2)
      if c > 0:
        out = _blend(blended[(i, cols[c - 1])], out, blend[1], axis=3)
      blended[(i, j)] = out
      row.append(out[:, :, :out_stride[0], :out_stride[1]])
    mosaic_rows.append(jnp.concatenate(row, axis=3))
  return jnp.concatenate(mosaic_rows, axis=2)[:, :, :out_size[0], :out_size[1]]


def _spec_axes(spec) -> set[str]:
  """Mesh axes named by the leading entry of a PartitionSpec (a name or a tuple of names)."""
  lead = spec[0] if len(spec) else None
  return set() if lead is None else ({lead} if isinstance(lead, str) else set(lead))


def decode_layout(config: VAEConfig, latent_hw, tile_size=(256, 256), tile_stride=(192, 192)):
  """diffusers' `tiled_decode` geometry for latents of spatial size `latent_hw`: the `_tiled` keyword
  arguments (tiles in latent cells, strides / blends / sizes in patchified output pixels), or None when
  the latents fit one tile (diffusers then decodes without tiling)."""
  (th, tw), (sh, sw) = _pair(tile_size), _pair(tile_stride)
  s, p = config.spatial_stride, config.patch_size
  tile = (th // s, tw // s)
  if not (latent_hw[0] > tile[0] or latent_hw[1] > tile[1]):
    return None
  out_stride = (sh // p, sw // p)
  return dict(tile=tile, stride=(sh // s, sw // s), out_stride=out_stride,
              blend=(th // p - out_stride[0], tw // p - out_stride[1]),
              out_size=(latent_hw[0] * s // p, latent_hw[1] * s // p))


def encode_layout(config: VAEConfig, video_hw, tile_size=(256, 256), tile_stride=(192, 192)):
  """diffusers' `tiled_encode` geometry for a video of spatial size `video_hw` (its tiles and strides
  count *patchified* pixels: a 256 tile spans 512 input pixels of Wan2.2), or None for one tile."""
  tile, stride = _pair(tile_size), _pair(tile_stride)
  if not (video_hw[0] > tile[0] or video_hw[1] > tile[1]):
    return None
  ratio = config.spatial_stride // config.patch_size  # patchified pixels per latent cell
  latent_tile = (tile[0] // ratio, tile[1] // ratio)
  latent_stride = (stride[0] // ratio, stride[1] // ratio)
  p = config.patch_size
  return dict(tile=tile, stride=stride, out_stride=latent_stride,
              blend=(latent_tile[0] - latent_stride[0], latent_tile[1] - latent_stride[1]),
              out_size=(video_hw[0] // p // ratio, video_hw[1] // p // ratio))


@functools.partial(jax.jit, static_argnums=0,
                   static_argnames=("tile_size", "tile_stride", "tile_batch", "tile_sharding"))
def decode_tiled(config: VAEConfig, params: nnx.State, latents: jax.Array, *, tile_size=(256, 256),
                 tile_stride=(192, 192), tile_batch: int = 1, tile_sharding=None) -> jax.Array:
  """`decode` through overlapping spatial tiles, as diffusers' `tiled_decode`: `tile_size` / `tile_stride`
  are in output pixels, (height, width) (diffusers' `tile_sample_min_*` / `tile_sample_stride_*`); each
  tile blends linearly into the ones above and to its left. Plain `decode` when the latents fit a tile.

  Tiles are independent: the tiles of one shape run through one `lax.map`, `tile_batch` at a time
  (vmapped; 1 keeps the peak at one tile's activations), or with `tile_sharding` (e.g.
  `NamedSharding(mesh, P("data"))`) split over devices, each decoding its share of the tiles. Each
  distinct tile shape (at most 4 when the borders are partial) compiles its own decoder.
  """
  _check_latents(config, latents)
  layout = decode_layout(config, latents.shape[2:4], tile_size, tile_stride)
  if layout is None:
    return decode(config, params, latents)
  model = _model(config, params)
  out = _tiled(lambda z: _decode_patchified(config, model, z), jnp.asarray(latents, config.dtype),
               tile_batch=tile_batch, tile_sharding=tile_sharding, **layout)
  return jnp.clip(unpatchify(out, config.patch_size).astype(jnp.float32), -1.0, 1.0)


@functools.partial(jax.jit, static_argnums=0,
                   static_argnames=("tile_size", "tile_stride", "tile_batch", "tile_sharding"))
def encode_tiled(config: VAEConfig, params: nnx.State, video: jax.Array, *, tile_size=(256, 256),
                 tile_stride=(192, 192), tile_batch: int = 1, tile_sharding=None) -> jax.Array:
  """`encode` through overlapping spatial tiles, as diffusers' `tiled_encode` (`encode_layout`);
  the posterior moments blend in latent space. Plain `encode` when the video fits a tile."""
  _check_video(config, video)
  layout = encode_layout(config, video.shape[2:4], tile_size, tile_stride)
  if layout is None:
    return encode(config, params, video)
  x = patchify(jnp.asarray(video, config.dtype), config.patch_size)
  model = _model(config, params)
  moments = _tiled(lambda v: _encode_patchified(config, model, v), x, tile_batch=tile_batch,
                   tile_sharding=tile_sharding, **layout)
  return moments[..., :config.z_dim].astype(jnp.float32)
