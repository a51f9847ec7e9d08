"""`python -m hydra0_jax.bench dit [--configs a,b] [--quick] [--no-torch] [--torch-compile off|on|both] [--iters N]`:
one DiT evaluation.

The paper's speed protocol (architecture.md §5): bf16, batch 1, one denoising evaluation of `wan2.1-1.3b`
(21 x 60 x 104 latents -> 21 x 30 x 52 tokens, 480 x 832 through the 8x VAE) and `wan2.2-ti2v-5b` (21 x 30 x 52 latents
-> 21 x 15 x 26 tokens, the 16x VAE), bidirectional and one 7-latent chunk against a 14-latent KV cache;
median time after warm-ups, analytic FLOPs, MFU against the card's measured bf16 matmul rate, and the
same bidirectional shapes through diffusers' `WanTransformer3DModel` (PyTorch, SDPA) in the same run, eager and
under `torch.compile` (impl "diffusers_sdpa" / "diffusers_sdpa_compiled").

FLOPs per evaluation (multiply-adds x 2), per block with L query tokens, Lk keys, Lc = 512 text tokens:
self-attention projections 8 L D^2, scores and values 4 L Lk D, cross-attention 4 L D^2 + 4 Lc D^2 +
4 L Lc D, FFN 4 L D F; plus patch embedding, text embedding and head.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.bench.common import emit, peak_device_bytes, time_fn
from hydra0_jax.models import configs as configs_lib
from hydra0_jax.models import dit

# 81 frames at 480 x 832: the 8x VAE (Wan2.1, also A14B's) and the 16x VAE (Wan2.2, TI2V-5B).
LATENT_GRIDS = {"wan2.1-1.3b": (21, 60, 104), "wan2.2-ti2v-5b": (21, 30, 52), "wan2.2-i2v-a14b": (21, 60, 104),
                "tiny": (9, 8, 8)}
CHUNK, CACHED = 7, 14


def dit_flops(cfg: configs_lib.DiTConfig, frames: int, h: int, w: int, key_frames: int | None = None) -> float:
  """Analytic FLOPs of one evaluation over `frames` latent frames attending to `key_frames` frames."""
  tokens_per_frame = (h // cfg.patch[1]) * (w // cfg.patch[2])
  L = frames * tokens_per_frame
  Lk = (key_frames or frames) * tokens_per_frame
  D, F, Lc = cfg.dim, cfg.ffn_dim, cfg.text_len
  block = 8 * L * D * D + 4 * L * Lk * D + 4 * L * D * D + 4 * Lc * D * D + 4 * L * Lc * D + 4 * L * D * F
  patch_in = int(np.prod(cfg.patch)) * cfg.in_channels
  patch_out = int(np.prod(cfg.patch)) * cfg.out_channels
  extras = 2 * L * patch_in * D + 2 * L * D * patch_out + 2 * Lc * (cfg.text_dim * D + D * D)
  return float(cfg.num_layers * block + extras)


def teacher_forcing_key_frames(frames: int, chunk_frames: int, max_frames: int | None = None) -> float:
  """Mean key frames a query frame of the [clean ; noisy] teacher-forcing forward sees (visible keys only, the
  MFU convention of the speed table): counted on `masks.TeacherForcingMask` at one token a frame, so the cap
  and a partial last chunk count exactly as the training step's mask has them."""
  from hydra0_jax.models import masks  # noqa: PLC0415

  mask = masks.TeacherForcingMask(frames=int(frames), tokens_per_frame=1, chunk_frames=int(chunk_frames),
                                  max_frames=int(max_frames) if max_frames else None).build()
  return float(mask.sum()) / mask.shape[0]


def matmul_rate(size: int = 8192, iters: int = 10) -> float:
  """Measured bf16 matmul FLOP/s of this device (the MFU denominator)."""
  key_a, key_b = jax.random.split(jax.random.key(0))
  a = jax.random.normal(key_a, (size, size), jnp.bfloat16)
  b = jax.random.normal(key_b, (size, size), jnp.bfloat16)
  fn = jax.jit(lambda x, y: x @ y)
  timing = time_fn(lambda: fn(a, b), warmup=3, iters=iters)
  return 2.0 * size**3 / timing["median_s"]


def _inputs(cfg, frames, h, w, key):
  k1, k2 = jax.random.split(key)
  latents = jax.random.normal(k1, (1, frames, h, w, cfg.in_channels), jnp.float32).astype(cfg.compute_dtype)
  context = jax.random.normal(k2, (1, cfg.text_len, cfg.text_dim), jnp.float32).astype(cfg.compute_dtype)
  return latents, jnp.full((1,), 500.0, jnp.float32), context


def bench_ours(name, cfg, grid, *, iters: int, rate: float | None) -> list[dict]:
  frames, h, w = grid
  params = dit.init_params(cfg, jax.random.key(0))
  records = []
  latents, t, context = _inputs(cfg, frames, h, w, jax.random.key(1))
  full = jax.jit(lambda p, x, tt, c: dit.apply(cfg, p, x, tt, c))
  timing = time_fn(lambda: full(params, latents, t, context), warmup=3, iters=iters)
  flops = dit_flops(cfg, frames, h, w)
  records.append(_record(name, cfg, "bidirectional", grid, timing, flops, rate, impl="hydra0_jax"))

  # One 7-latent chunk (absolute chunk index 2) against a cache holding chunks 0 and 1 (14 latents).
  tokens_per_frame = (h // cfg.patch[1]) * (w // cfg.patch[2])
  cache = dit.init_cache(cfg, 1, tokens_per_frame=tokens_per_frame, chunk_frames=CHUNK, max_frames=24)
  chunk_latents, _, _ = _inputs(cfg, CHUNK, h, w, jax.random.key(2))
  step = jax.jit(lambda p, x, tt, c, kv: dit.apply(cfg, p, x, tt, c, cache=kv, cache_write=2))
  timing = time_fn(lambda: step(params, chunk_latents, t, context, cache), warmup=3, iters=iters)
  flops = dit_flops(cfg, CHUNK, h, w, key_frames=CHUNK + CACHED)
  records.append(_record(name, cfg, "chunk7_cache14", (CHUNK, h, w), timing, flops, rate, impl="hydra0_jax"))
  return records


def bench_diffusers(name, cfg, grid, *, iters: int, rate: float | None, compiled: bool = False) -> dict | None:
  """The same bidirectional evaluation through diffusers + PyTorch (SDPA), bf16, on this GPU; `compiled`:
  the module under `torch.compile` (inductor, default mode; the first warm-up call compiles)."""
  try:
    import torch
    from diffusers import WanTransformer3DModel
  except ImportError:
    return None
  if not torch.cuda.is_available():
    return None
  frames, h, w = grid
  model = WanTransformer3DModel(
      patch_size=cfg.patch, num_attention_heads=cfg.num_heads, attention_head_dim=cfg.head_dim,
      in_channels=cfg.in_channels, out_channels=cfg.out_channels, text_dim=cfg.text_dim,
      freq_dim=cfg.freq_dim, ffn_dim=cfg.ffn_dim, num_layers=cfg.num_layers, cross_attn_norm=cfg.cross_attn_norm,
      qk_norm="rms_norm_across_heads", eps=cfg.eps).to("cuda", torch.bfloat16).eval()
  forward = torch.compile(model) if compiled else model
  x = torch.randn(1, cfg.in_channels, frames, h, w, device="cuda", dtype=torch.bfloat16)
  t = torch.full((1,), 500.0, device="cuda")
  ctx = torch.randn(1, cfg.text_len, cfg.text_dim, device="cuda", dtype=torch.bfloat16)
  samples = []
  with torch.no_grad():
    for i in range(3 + iters):
      torch.cuda.synchronize()
      t0 = time.perf_counter()
      forward(hidden_states=x, timestep=t, encoder_hidden_states=ctx, return_dict=False)
      torch.cuda.synchronize()
      if i >= 3:
        samples.append(time.perf_counter() - t0)
  timing = {"median_s": float(np.median(samples)), "min_s": min(samples), "max_s": max(samples), "iters": iters}
  del model, forward
  torch.cuda.empty_cache()
  return _record(name, cfg, "bidirectional", grid, timing, dit_flops(cfg, frames, h, w), rate,
                 impl="diffusers_sdpa_compiled" if compiled else "diffusers_sdpa")


def _record(name, cfg, mode, grid, timing, flops, rate, *, impl):
  config = dict(model=name, mode=mode, impl=impl, latents=list(grid), batch=1,
                dtype=cfg.dtype, param_dtype=cfg.param_dtype, attention=cfg.attention)
  achieved = flops / timing["median_s"]
  return emit("dit.evaluation", config, timing, flops=flops, flops_per_s=achieved,
              matmul_rate=rate, mfu=None if rate is None else achieved / rate, peak_device_bytes=peak_device_bytes())


def run(argv: list[str] | None = None) -> list[dict]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench dit")
  parser.add_argument("--configs", default="wan2.1-1.3b,wan2.2-ti2v-5b")
  parser.add_argument("--quick", action="store_true", help="the tiny config on CPU (smoke run)")
  parser.add_argument("--no-torch", action="store_true", help="skip the diffusers comparison")
  parser.add_argument("--torch-compile", choices=("off", "on", "both"), default="both",
                      help="diffusers eager, under torch.compile, or both (issue 14: the speed table against both)")
  parser.add_argument("--iters", type=int, default=5)
  args = parser.parse_args(argv or [])
  names = ["tiny"] if args.quick else [n.strip() for n in args.configs.split(",") if n.strip()]
  unknown = [n for n in names if n not in LATENT_GRIDS]
  if unknown:
    raise SystemExit(f"bench dit: --configs expected names from {sorted(LATENT_GRIDS)}, got {unknown}")
  rate = None if jax.devices()[0].platform == "cpu" else matmul_rate()
  if rate is not None:
    emit("dit.matmul_rate", {"size": 8192, "dtype": "bfloat16"}, None, flops_per_s=rate)
  records = []
  for name in names:
    # Inference storage in bf16: the frozen base may be stored bf16 (architecture.md §4 "Numerics").
    cfg = configs_lib.CONFIGS[name]
    if cfg.experts:  # one evaluation runs one expert (A14B: high or low noise, the same shapes)
      cfg = dataclasses.replace(cfg, experts=(), boundary=None)
    if not args.quick:
      cfg = dataclasses.replace(cfg, param_dtype="bfloat16", dtype="bfloat16")
    # One failing measurement (e.g. an attention backend a card lacks) must not lose the others.
    torch_runs = [] if args.no_torch else {"off": [False], "on": [True], "both": [False, True]}[args.torch_compile]
    measurements = [("hydra0_jax", lambda: bench_ours(name, cfg, LATENT_GRIDS[name], iters=args.iters, rate=rate))]
    measurements += [("diffusers_sdpa_compiled" if c else "diffusers_sdpa",
                      lambda c=c: [bench_diffusers(name, cfg, LATENT_GRIDS[name], iters=args.iters, rate=rate,
                                                   compiled=c)]) for c in torch_runs]
    for what, fn in measurements:
      if fn is None:
        continue
      try:
        records += [r for r in fn() if r is not None]
      except Exception as err:  # noqa: BLE001 (reported as a JSON line, then the next measurement runs)
        if args.quick:
          raise
        emit("dit.error", {"model": name, "impl": what}, None, error=f"{type(err).__name__}: {err}"[:2000])
  return records


def main(argv: list[str]) -> None:
  run(argv)
