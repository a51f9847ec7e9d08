"""Benchmark of the motion-condition splat (appendix "Motion-Feature Aggregation"): dense vs scatter.

`python -m hydra0_jax.bench flow_splat [--quick] [--iters N] [--warmup N]` prints one JSON line per
(impl, N, C): median/min/max seconds of the jitted `propagate`, XLA's compiled temp bytes, the process
peak device bytes so far (GPU/TPU only), and, on scatter lines, the speedup over dense. The full set is
the training-time shape at 480p with the 16x VAE (K = 21 latent frames, 30 x 52 cells), C in {16, 48}
(Cosmos / TI2V-5B latents), N in {128, 1024} (part-mode and all-mode track counts).

All scatter runs come before all dense runs, so the peak bytes reported for scatter are not inflated by
dense's [K, h, w, N] weight tensor (the peak is process-wide and never resets).
"""

from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.bench.common import compiled_temp_bytes, emit, peak_device_bytes, time_fn
from hydra0_jax.flow import motion

FULL = dict(num_tracks=(128, 1024), channels=(16, 48), latent_frames=21, grid=(30, 52), batch=(1, 8))
QUICK = dict(num_tracks=(128,), channels=(16,), latent_frames=5, grid=(30, 52), batch=(1,))


def _inputs(num_tracks: int, channels: int, latent_frames: int, grid: tuple[int, int], batch: int, seed: int = 0):
  """Tracks spread over the grid (a few off it), 90% visible, as the sampler's flows look; batch 1 is a
  single sample (no batch axis), larger batches are vmapped as in a training step."""
  rng = np.random.default_rng(seed)
  h, w = grid
  short = min(h, w)
  extent = np.array([w / short, h / short]) * 1.05
  lead = () if batch == 1 else (batch,)
  first_latent = jnp.asarray(rng.normal(size=lead + (h, w, channels)), jnp.float32)
  tracks = jnp.asarray(rng.uniform(-extent, extent, size=lead + (latent_frames, num_tracks, 2)), jnp.float32)
  visible = jnp.asarray(rng.random(lead + (latent_frames, num_tracks)) < 0.9)
  return first_latent, tracks, visible


def run(argv: list[str] | None = None) -> list[dict]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench flow_splat")
  parser.add_argument("--quick", action="store_true", help="reduced set for CPU smoke tests")
  parser.add_argument("--iters", type=int, default=None, help="timed calls per measurement")
  parser.add_argument("--warmup", type=int, default=None, help="untimed calls first (compile excluded)")
  parser.add_argument("--beta", type=float, default=220.0)
  parser.add_argument("--top-k", type=int, default=2)
  args = parser.parse_args(argv or [])
  spec = QUICK if args.quick else FULL
  iters = args.iters if args.iters is not None else (3 if args.quick else 10)
  warmup = args.warmup if args.warmup is not None else (1 if args.quick else 3)
  if iters < 1 or warmup < 0:
    raise SystemExit(f"flow_splat: --iters expected >= 1 and --warmup >= 0, got {iters} and {warmup}")
  h, w = spec["grid"]
  window = 2 * motion.splat_window_radius(args.beta, min(h, w)) + 1

  measured: dict[tuple[str, int, int, int], dict] = {}
  cases = [(n, c, b) for b in spec["batch"] for n in spec["num_tracks"] for c in spec["channels"]]
  for impl in ("scatter", "dense"):
    single = functools.partial(motion.propagate, beta=args.beta, top_k=args.top_k, impl=impl)
    for num_tracks, channels, batch in cases:
      fn = jax.jit(single if batch == 1 else jax.vmap(single))
      inputs = _inputs(num_tracks, channels, spec["latent_frames"], spec["grid"], batch)
      timing = time_fn(lambda: fn(*inputs), warmup=warmup, iters=iters)
      measured[impl, num_tracks, channels, batch] = dict(
          timing=timing, temp_bytes=compiled_temp_bytes(fn, *inputs), peak_device_bytes=peak_device_bytes())

  records = []
  for num_tracks, channels, batch in cases:
    dense = measured["dense", num_tracks, channels, batch]
    for impl in ("dense", "scatter"):
      m = measured[impl, num_tracks, channels, batch]
      config = dict(impl=impl, num_tracks=num_tracks, channels=channels, latent_frames=spec["latent_frames"],
                    grid=[h, w], batch=batch, beta=args.beta, top_k=args.top_k, window=[window, window])
      derived = dict(temp_bytes=m["temp_bytes"], peak_device_bytes=m["peak_device_bytes"],
                     per_sample_s=m["timing"]["median_s"] / batch,
                     cells_per_s=batch * spec["latent_frames"] * h * w / m["timing"]["median_s"])
      if impl == "scatter":
        derived["speedup_vs_dense"] = dense["timing"]["median_s"] / m["timing"]["median_s"]
        if dense["temp_bytes"] and m["temp_bytes"]:
          derived["temp_bytes_ratio_dense_over_scatter"] = dense["temp_bytes"] / m["temp_bytes"]
      records.append(emit("flow.splat", config, m["timing"], **derived))
  return records


def main(argv: list[str]) -> None:
  run(argv)
