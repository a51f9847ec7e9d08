"""`python -m hydra0_jax.bench vae [--config wan2.2-vae|wan2.1-vae|tiny] [--frames 81 --height 480
--width 832] [--tiled] [--encode] [--iters N]`: Wan VAE decode (and encode) time and device memory.

architecture.md §5 / paper §4 inference protocol: batch 1, 81 frames at 480 x 832, median of `iters` after 3
warm-ups, each call blocked until ready. Random-init parameters (fp32, the default storage) are enough
for timing; compute dtype bf16 on accelerators (`--dtype`). One JSON line per measurement (bench/common):
`vae.decode` (mode "whole", and "tiled" with `--tiled`: diffusers' spatial tiling, `--tile-size` /
`--tile-stride` pixels), `vae.encode` with `--encode`; fields frames_per_s, peak_device_bytes
(`memory_stats()['peak_bytes_in_use']`: process-wide and never reset, so the tiled decode runs first;
null on CPU) and compiled_bytes (XLA's scratch + output estimate of that one function).
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp

from hydra0_jax.bench.common import emit, executable_bytes, peak_device_bytes, time_fn
from hydra0_jax.models import vae

ALIASES = {"tiny": "tiny-wan2.2-vae"}


def _measure(name, cfg, mode, shape, fn, args, *, iters, compiler_options, **extra):
  """Compiles `fn` once, times the executable and emits the record."""
  compiled = jax.jit(fn).lower(*args).compile(compiler_options or None)
  compiled_bytes = executable_bytes(compiled)
  timing = time_fn(lambda: compiled(*args), warmup=3, iters=iters)
  b, t, h, w, _ = shape
  config = dict(model=cfg.name, mode=mode, frames=t, height=h, width=w, batch=b, dtype=cfg.dtype,
                param_dtype=cfg.param_dtype, **extra)
  return emit(name, config, timing, frames_per_s=b * t / timing["median_s"], peak_device_bytes=peak_device_bytes(),
              compiled_bytes=compiled_bytes)


def bench(cfg: vae.VAEConfig, *, frames: int, height: int, width: int, tiled: bool, encode: bool, iters: int,
          tile_size: int, tile_stride: int, compiler_options: dict | None = None) -> list[dict]:
  s = cfg.spatial_stride
  if height % s or width % s or (frames - 1) % 4:
    raise SystemExit(f"bench vae: expected --height/--width multiples of {s} and --frames = 1 + 4 k for "
                     f"{cfg.name}, got {frames} x {height} x {width}")
  params = vae.init_params(cfg, jax.random.key(0))
  video_shape = (1, frames, height, width, 3)
  latents = jax.random.normal(jax.random.key(1), (1, 1 + (frames - 1) // 4, height // s, width // s, cfg.z_dim))
  records = []
  # Tiled first: the device's peak counter only grows, so the whole-frame decode's peak comes second.
  if tiled:
    tile_kw = dict(tile_size=(tile_size, tile_size), tile_stride=(tile_stride, tile_stride))
    records.append(_measure("vae.decode", cfg, "tiled", video_shape,
                            lambda p, z: vae.decode_tiled(cfg, p, z, **tile_kw), (params, latents), iters=iters,
                            compiler_options=compiler_options, tile_size=tile_size, tile_stride=tile_stride))
  records.append(_measure("vae.decode", cfg, "whole", video_shape, lambda p, z: vae.decode(cfg, p, z),
                          (params, latents), iters=iters, compiler_options=compiler_options))
  if encode:
    video = jnp.clip(jax.random.normal(jax.random.key(2), video_shape), -1.0, 1.0)
    records.append(_measure("vae.encode", cfg, "whole", video_shape, lambda p, v: vae.encode(cfg, p, v),
                            (params, video), iters=iters, compiler_options=compiler_options))
  return records


def run(argv: list[str] | None = None) -> list[dict]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench vae")
  parser.add_argument("--config", default="wan2.2-vae", help=f"one of {sorted(vae.CONFIGS)} or 'tiny'")
  parser.add_argument("--frames", type=int, default=81)
  parser.add_argument("--height", type=int, default=480)
  parser.add_argument("--width", type=int, default=832)
  parser.add_argument("--tiled", action="store_true", help="also time the spatially tiled decode")
  parser.add_argument("--tile-size", type=int, default=256, help="tile edge in output pixels")
  parser.add_argument("--tile-stride", type=int, default=192, help="tile stride in output pixels")
  parser.add_argument("--encode", action="store_true", help="also time the encoder")
  parser.add_argument("--dtype", default="auto", help="compute dtype; auto: bfloat16, float32 on CPU")
  parser.add_argument("--iters", type=int, default=5)
  parser.add_argument("--compile-option", action="append", default=[], metavar="KEY=VALUE",
                      help="an XLA compiler option (e.g. xla_backend_optimization_level=0: a quick CPU smoke run)")
  args = parser.parse_args(argv or [])
  options = dict(o.split("=", 1) for o in args.compile_option if "=" in o)
  if len(options) != len(args.compile_option):
    raise SystemExit(f"bench vae: --compile-option expected KEY=VALUE, got {args.compile_option}")
  name = ALIASES.get(args.config, args.config)
  if name not in vae.CONFIGS:
    raise SystemExit(f"bench vae: --config expected one of {sorted([*vae.CONFIGS, *ALIASES])}, got {args.config!r}")
  dtype = args.dtype
  if dtype == "auto":
    dtype = "float32" if jax.devices()[0].platform == "cpu" else "bfloat16"
  cfg = dataclasses.replace(vae.CONFIGS[name], dtype=dtype)
  kw = dict(frames=args.frames, height=args.height, width=args.width, tiled=args.tiled, encode=args.encode,
            iters=args.iters, tile_size=args.tile_size, tile_stride=args.tile_stride, compiler_options=options)
  try:
    return bench(cfg, **kw)
  except Exception as err:  # noqa: BLE001 (an out-of-memory on a card is a result: report it as a line)
    if name.startswith("tiny"):
      raise
    emit("vae.error", {"model": name, **kw, "dtype": dtype}, None, error=f"{type(err).__name__}: {err}"[:2000])
    return []


def main(argv: list[str]) -> None:
  run(argv)
