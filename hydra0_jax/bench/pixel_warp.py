"""`python -m hydra0_jax.bench pixel_warp [--config configs/small_flow.py] [--batch 32] [--iters 10]`.

The cost of the pixel warp prior (flow/warp.py) inside a training step, split into its parts, at a config's
shapes (the latent grid of `data.window` frames, `data.max_tracks` tracks, 80% visible, the training codec):
one JSON line per part with the median seconds of the jitted, batched forward (the prior is computed from
the batch alone, so the step has no backward through it):

  field   the displacement field and gate (`displacement_field`: the top-k Gaussian splat of the tracks'
          displacements, vmapped over the batch);
  decode  the first latent frame decoded to pixels;
  warp    the upsampled field applied to the first frame (`warp_frames`, K - 1 frames a sample);
  encode  the warped window (each frame repeated over its latent frame's video frames) encoded again;
  prior   the whole `pixel_warp_prior`, as the step calls it.

Compare `prior` with `bench train_step` of the same config (the step's median) for the warp's share.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.bench.common import emit, time_fn
from hydra0_jax.flow import warp


def main(argv: list[str]) -> None:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench pixel_warp")
  parser.add_argument("--batch", type=int, default=32)
  parser.add_argument("--iters", type=int, default=10)
  parser.add_argument("--warmup", type=int, default=2)
  args, config_argv = parser.parse_known_args(argv)
  from hydra0_jax.bench import train_step  # noqa: PLC0415
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415

  c = train_step._load_config(config_argv or ["--config", "configs/small_flow.py"])  # noqa: SLF001
  if c.model.prior != "pixel_warp":
    raise SystemExit(f"bench pixel_warp: model.prior: expected 'pixel_warp', got {c.model.prior!r}")
  codec = config_lib.make_codec(c)
  k, h, w, channels = train_step.latent_grid(c)
  b, n = int(args.batch), int(c.data.max_tracks)
  rng = np.random.default_rng(0)
  first_latent = jnp.asarray(rng.standard_normal((b, h, w, channels)), jnp.float32)
  extent = np.array([w, h]) / min(h, w)
  tracks = jnp.asarray(rng.uniform(-extent, extent, (b, k, n, 2)), jnp.float32)
  visible = jnp.asarray(rng.random((b, k, n)) < 0.8)
  beta, top_k, impl = float(c.model.beta), int(c.model.top_k), str(c.model.splat_impl)

  field = jax.jit(jax.vmap(lambda x, v: warp.displacement_field(x, v, (h, w), beta=beta, top_k=top_k, impl=impl)))
  decode = jax.jit(lambda z: codec.decode(z[:, None])[:, 0])
  d, g = field(tracks, visible)
  first = decode(first_latent)
  warp_all = jax.jit(lambda f, d, g: jax.vmap(warp.warp_frames)(f, d[:, 1:], g[:, 1:]))
  frames = warp_all(first, d, g)
  video = jnp.concatenate([first[:, None], jnp.repeat(frames, codec.temporal_stride, axis=1)], axis=1)
  encode = jax.jit(codec.encode)
  erase = bool(c.model.warp_erase)  # the whole prior as the config's step calls it (flow/warp.py, erase)
  prior = jax.jit(lambda z, x, v: warp.pixel_warp_prior(codec, z, x, v, beta=beta, top_k=top_k, impl=impl,
                                                        erase=erase))
  config = dict(args=config_argv, batch=b, latents=[k, h, w, channels], tracks=n, pixels=list(video.shape[2:4]),
                codec=str(c.model.codec), splat_impl=impl, erase=erase)
  parts = {"field": lambda: field(tracks, visible), "decode": lambda: decode(first_latent),
           "warp": lambda: warp_all(first, d, g), "encode": lambda: encode(video),
           "prior": lambda: prior(first_latent, tracks, visible)}
  for name, fn in parts.items():
    emit(f"pixel_warp.{name}", config, time_fn(fn, warmup=args.warmup, iters=args.iters))
