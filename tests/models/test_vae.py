"""models/vae.py against diffusers' `AutoencoderKLWan` (PyTorch, float32, CPU): encode / decode of a
13-frame clip (first chunk + three scanned chunks), the tiled decode and encode, the tiling's blend
order in 2D, the codec normalisation, the one-scan chunk loop and the input checks.

Weights come from tiny random diffusers models (real latent widths 16 / 48, base widths 8 / 16, one
residual block per stage, RMS gains and biases randomised) saved with `save_pretrained` and read back
with `load_pretrained_vae` (the diffusers-layout rule table; the official layout: test_vae_convert.py).
Functions are jitted with XLA's backend optimisation level 0: the same numerics (every comparison
below is against PyTorch), a third of the compile time on CPU.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import vae, vae_tiling

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
from hydra0_jax.convert.wan_vae import load_pretrained_vae  # noqa: E402

FAST_COMPILE = {"xla_backend_optimization_level": 0}
FRAMES = 13  # 4 latent frames: the first chunk and 3 steps of the scan


def fast_jit(fn):
  return jax.jit(fn, compiler_options=FAST_COMPILE)


def tiny_diffusers_vae(kind: str, seed: int = 0, num_res_blocks: int = 1):
  """A random `AutoencoderKLWan` of the tiny-wan2.1-vae / tiny-wan2.2-vae architecture, with random
  RMS gains, biases and latent constants (so that none of them can be ignored unnoticed)."""
  torch.manual_seed(seed)
  z = 16 if kind == "wan2.1" else 48
  rng = np.random.default_rng(seed)
  consts = dict(latents_mean=rng.normal(0, 0.5, z).round(4).tolist(),
                latents_std=rng.uniform(0.5, 2.0, z).round(4).tolist())
  if kind == "wan2.1":
    model = diffusers.AutoencoderKLWan(base_dim=8, z_dim=z, num_res_blocks=num_res_blocks, **consts)
  else:
    model = diffusers.AutoencoderKLWan(base_dim=8, decoder_base_dim=16, z_dim=z, is_residual=True, in_channels=12,
                                       out_channels=12, patch_size=2, scale_factor_spatial=16,
                                       num_res_blocks=num_res_blocks, **consts)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith("gamma"):
        p.copy_(1.0 + 0.3 * torch.randn_like(p))
      elif name.endswith("bias"):
        p.copy_(0.1 * torch.randn_like(p))
  return model.eval()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
  """{kind: (diffusers model, VAEConfig, params loaded from its save_pretrained directory)}."""
  out = {}
  for seed, kind in enumerate(("wan2.1", "wan2.2")):
    model = tiny_diffusers_vae(kind, seed=seed)
    path = tmp_path_factory.mktemp(kind)
    model.save_pretrained(path)
    out[kind] = (model, *load_pretrained_vae(path))
  return out


def to_torch(x):
  """Channels-last [B, T, H, W, C] -> PyTorch [B, C, T, H, W]."""
  return torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(x), -1, 1)))


def to_jax(x):
  return jnp.asarray(np.moveaxis(x.detach().numpy(), 1, -1))


def rel_err(ours, ref) -> float:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  return float(np.abs(ours - ref).max() / np.abs(ref).max())


def random_video(shape, seed=0):
  return np.random.default_rng(seed).uniform(-1, 1, shape).astype(np.float32)


@pytest.mark.parametrize("kind", ["wan2.1", "wan2.2"])
def test_encode_decode_match_diffusers(models, kind):
  model, config, params = models[kind]
  assert config.name == f"tiny-{kind}-vae" and config.z_dim == model.config.z_dim
  size = 4 * config.spatial_stride  # 4 x 4 latent cells
  video = random_video((1, FRAMES, size, size, 3))
  with torch.no_grad():
    ref_mu = model.encode(to_torch(video)).latent_dist.mean
    ref_video = model.decode(ref_mu).sample
  mu = fast_jit(lambda p, v: vae.encode(config, p, v))(params, video)
  assert mu.shape == (1, 4, 4, 4, config.z_dim) and mu.dtype == jnp.float32
  assert rel_err(mu, to_jax(ref_mu)) < 1e-5
  decoded = fast_jit(lambda p, z: vae.decode(config, p, z))(params, to_jax(ref_mu))
  ref = to_jax(ref_video)
  assert decoded.shape == video.shape and rel_err(decoded, ref) < 1e-5
  # The comparison is not vacuous: most values lie inside the clamp and they vary across frames.
  assert np.mean(np.abs(np.asarray(ref)) < 1) > 0.5 and float(np.std(np.diff(np.asarray(ref), axis=1))) > 1e-3


def test_tiled_decode_matches_diffusers(models):
  # Tiles 64 px (4 latent cells) every 32 px: one tile row, columns at 0, 2, 4 (widths 4, 4, 2), blends
  # over 16 patchified pixels (diffusers counts the Wan2.2 blend in patchified units). One latent frame
  # (the chunk loop inside a tile is `decode`'s, tested above): each tile shape compiles a decoder.
  model, config, params = models["wan2.2"]
  latents = np.random.default_rng(3).normal(size=(1, 1, 2, 6, config.z_dim)).astype(np.float32)
  model.enable_tiling(tile_sample_min_height=64, tile_sample_min_width=64, tile_sample_stride_height=32,
                      tile_sample_stride_width=32)
  try:
    with torch.no_grad():
      ref = to_jax(model.decode(to_torch(latents)).sample)
  finally:
    model.disable_tiling()
  tiled = fast_jit(lambda p, z: vae.decode_tiled(config, p, z, tile_size=64, tile_stride=32))(params, latents)
  assert tiled.shape == (1, 1, 32, 96, 3) and rel_err(tiled, ref) < 1e-5
  # Split over 2 (fake CPU) devices: the two full tiles one each, the border tile padded to two.
  mesh = jax.make_mesh((2,), ("data",), devices=jax.devices()[:2], axis_types=(jax.sharding.AxisType.Auto,))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
  sharded = fast_jit(lambda p, z: vae.decode_tiled(config, p, z, tile_size=64, tile_stride=32,
                                                   tile_sharding=sharding))(params, latents)
  assert rel_err(sharded, ref) < 1e-5


def test_tiled_encode_matches_diffusers(models):
  # Tiles 32 px every 16 px along the width (one row: the stride covers the height); 5 frames, so the
  # tiles run the chunked encoder with its cache.
  model, config, params = models["wan2.1"]
  video = random_video((1, 5, 32, 64, 3), seed=4)
  model.enable_tiling(tile_sample_min_height=32, tile_sample_min_width=32, tile_sample_stride_height=32,
                      tile_sample_stride_width=16)
  try:
    with torch.no_grad():
      ref = to_jax(model.encode(to_torch(video)).latent_dist.mean)
  finally:
    model.disable_tiling()
  kw = dict(tile_size=(32, 32), tile_stride=(32, 16))
  tiled = fast_jit(lambda p, v: vae.encode_tiled(config, p, v, **kw))(params, video)
  assert tiled.shape == (1, 2, 4, 8, 16) and rel_err(tiled, ref) < 1e-5


class _FakeDecoder(torch.nn.Module):
  """Stands in for the decoder: each latent cell becomes an s x s patch of its first output channels,
  minus the tile's mean (so overlapping tiles disagree and only the right blend reproduces the mosaic)."""

  def __init__(self, up, channels):
    super().__init__()
    self.up, self.channels = up, channels

  def forward(self, x, feat_cache=None, feat_idx=None, first_chunk=False):
    x = x[:, :self.channels] - x[:, :self.channels].mean(dim=(3, 4), keepdim=True)
    x = x.repeat_interleave(self.up, dim=3).repeat_interleave(self.up, dim=4)
    return x if first_chunk else x.repeat_interleave(4, dim=2)


def _fake_decode_jax(up, channels):
  def fn(z):
    z = z[..., :channels] - z[..., :channels].mean(axis=(2, 3), keepdims=True)
    z = jnp.repeat(jnp.repeat(z, up, axis=2), up, axis=3)
    return jnp.concatenate([z[:, :1], jnp.repeat(z[:, 1:], 4, axis=1)], axis=1)
  return fn


@pytest.mark.parametrize("name", ["tiny-wan2.1-vae", "tiny-wan2.2-vae"])
def test_tiling_blends_like_diffusers_2d(name):
  """The 2D mosaic: each tile blends into the already-blended tiles above and to its left (diffusers
  blends in place), at the geometry of `decode_layout`; partial tiles at both borders."""
  config = vae.CONFIGS[name]
  p, s = config.patch_size, config.spatial_stride
  model = diffusers.AutoencoderKLWan(base_dim=4, z_dim=config.z_dim, num_res_blocks=1, is_residual=config.is_residual,
                                     decoder_base_dim=8 if p == 2 else None, in_channels=3 * p * p,
                                     out_channels=3 * p * p, patch_size=p if p > 1 else None,
                                     scale_factor_spatial=s, latents_mean=[0.0] * config.z_dim,
                                     latents_std=[1.0] * config.z_dim)
  model.decoder, model.post_quant_conv = _FakeDecoder(s // p, 3 * p * p), torch.nn.Identity()
  tile, stride = (4 * s, 5 * s), (2 * s, 3 * s)
  model.enable_tiling(tile_sample_min_height=tile[0], tile_sample_min_width=tile[1],
                      tile_sample_stride_height=stride[0], tile_sample_stride_width=stride[1])
  latents = np.random.default_rng(5).normal(size=(1, 2, 7, 9, config.z_dim)).astype(np.float32)
  with torch.no_grad():
    ref = to_jax(model.decode(to_torch(latents)).sample)
  layout = vae.decode_layout(config, (7, 9), tile, stride)
  fake = _fake_decode_jax(s // p, 3 * p * p)
  tiled = lambda z: vae_tiling._tiled(fake, z, tile_batch=2, **layout)
  ours = fast_jit(lambda z: jnp.clip(vae.unpatchify(tiled(z), p), -1, 1))(latents)
  assert ours.shape == ref.shape and rel_err(ours, ref) < 1e-6


def test_codec_normalises_like_the_pipelines(models):
  model, config, params = models["wan2.1"]
  codec = vae.WanVAECodec(config, params)
  assert isinstance(codec, codec_lib.Codec)
  assert (codec.channels, codec.temporal_stride, codec.spatial_stride) == (16, 4, 8)
  mean = np.asarray(model.config.latents_mean, np.float32)
  std = np.asarray(model.config.latents_std, np.float32)
  video = random_video((1, 1, 16, 16, 3), seed=6)
  with torch.no_grad():
    mu = model.encode(to_torch(video)).latent_dist.mean
    ref_video = to_jax(model.decode(mu).sample)
  normalised = fast_jit(codec.encode)(video)
  assert rel_err(normalised, (np.asarray(to_jax(mu)) - mean) / std) < 1e-5
  assert rel_err(fast_jit(codec.decode)(normalised), ref_video) < 1e-5
  with pytest.raises(ValueError, match="WanVAECodec std: expected 16 values, got shape"):
    vae.WanVAECodec(config, params, std=np.ones(3))
  # A pytree: passed to jit, its weights are inputs of the program, not constants baked into it.
  leaves = jax.tree.leaves(codec)
  assert sum(np.size(x) for x in leaves) == sum(np.size(x) for x in jax.tree.leaves(params)) + 2 * 16
  jaxpr = jax.make_jaxpr(lambda c, v: c.encode(v))(codec, video)
  assert sum(np.size(x) for x in jaxpr.consts) < 0.01 * sum(np.size(x) for x in leaves)
  assert jax.tree.structure(jax.tree.map(lambda x: x, codec)) == jax.tree.structure(codec)


def test_chunk_loop_compiles_one_chunk_whatever_the_length():
  """Chunks after the first run under one scan: the program does not grow with the clip length."""
  config = vae.CONFIGS["tiny-wan2.1-vae"]
  params = vae.abstract_params(config)

  def program(fn, shape):
    return jax.jit(lambda p, x: fn(config, p, x)).lower(params, jax.ShapeDtypeStruct(shape, jnp.float32)).as_text()

  short, long = program(vae.decode, (1, 2, 2, 2, 16)), program(vae.decode, (1, 9, 2, 2, 16))
  assert "while" in long and len(short.splitlines()) == len(long.splitlines())


def test_patchify_is_wans_and_inverts():
  from diffusers.models.autoencoders.autoencoder_kl_wan import patchify as torch_patchify  # noqa: PLC0415

  video = random_video((2, 3, 8, 12, 3), seed=7)
  ours = vae.patchify(jnp.asarray(video), 2)
  np.testing.assert_array_equal(np.asarray(ours), np.asarray(to_jax(torch_patchify(to_torch(video), 2))))
  np.testing.assert_array_equal(np.asarray(vae.unpatchify(ours, 2)), video)


def test_bad_inputs_name_the_field():
  config = vae.CONFIGS["tiny-wan2.2-vae"]
  params = vae.abstract_params(config)
  with pytest.raises(ValueError, match=r"video: expected T = 1 \+ 4 \(K - 1\) frames, got T = 4"):
    vae.encode(config, params, jnp.zeros((1, 4, 32, 32, 3)))
  with pytest.raises(ValueError, match="video: expected H and W multiples of the spatial stride 16"):
    vae.encode(config, params, jnp.zeros((1, 1, 32, 24, 3)))
  with pytest.raises(ValueError, match=r"latents: expected shape \[B, K, h, w, 48\]"):
    vae.decode(config, params, jnp.zeros((1, 2, 2, 2, 16)))
  with pytest.raises(ValueError, match="VAEConfig.latents_std: expected z_dim = 4 values, got 16"):
    vae.VAEConfig(z_dim=4, latents_mean=(0.0,) * 4)
  with pytest.raises(ValueError, match="VAEConfig.temporal_downsample: expected 3 flags"):
    dataclasses.replace(config, temporal_downsample=(True, True))
  with pytest.raises(ValueError, match="VAEConfig.precision: expected 'auto' or one of"):
    dataclasses.replace(config, precision="tf32")


def test_streamed_decode_equals_the_whole_clip():
  """decode_start + decode_continue over a causal rollout's chunks (1 + 2 + 1 latent frames) = decode."""
  config = dataclasses.replace(vae.CONFIGS["tiny-wan2.1-vae"], dtype="float32")
  params = vae.init_params(config, jax.random.key(0))
  latents = jax.random.normal(jax.random.key(1), (1, 4, 2, 2, config.z_dim))
  whole = fast_jit(lambda p, z: vae.decode(config, p, z))(params, latents)
  start = fast_jit(lambda p, z: vae.decode_start(config, p, z))
  more = fast_jit(lambda p, z, c: vae.decode_continue(config, p, z, c))
  video, cache = start(params, latents[:, :1])
  pieces = [video]
  for lo, hi in ((1, 3), (3, 4)):
    video, cache = more(params, latents[:, lo:hi], cache)
    pieces.append(video)
  streamed = np.concatenate([np.asarray(v) for v in pieces], axis=1)
  assert streamed.shape == whole.shape == (1, 13, 16, 16, 3)
  np.testing.assert_allclose(streamed, np.asarray(whole), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match=r"first: expected latent frame 0 alone"):
    vae.decode_start(config, params, latents[:, :2])
