"""`python -m hydra0_jax.bench rollout [--config wan2.2-ti2v-5b|wan2.1-1.3b|cosmos2.5-2b|tiny] [--frames 21
--height 30 --width 52] [--steps 50] [--student-steps 4] [--modes bidirectional,causal,student,student_vae]
[--chunk-frames 7 --max-frames 24] [--vae wan2.2-vae] [--profile DIR]`: the world model's sampling time, the whole window at once against chunk by chunk through
the KV cache, and the distilled student's few re-noising steps per chunk (paper §4's speed table rows).

Paper §4's inference protocol (bf16, batch 1, 81 frames at 480 x 832 = 21 x 30 x 52 latents for the
Wan2.2 VAE, median of `--iters` after 3 warm-ups), here for the DiT part: `rollout.sample_latents` from
the first latent, the motion condition (side input, 128 random tracks) and a random text context, with
random-init parameters (timing does not depend on their values). `--steps` is the number of denoising
steps of the teachers (50: the bidirectional model, and the causal one per chunk), `--student-steps` that of
the distilled causal student per chunk (4, `samplers.renoise`). `student_vae` adds the VAE decode to pixels,
streamed chunk by chunk through the decoder's feature cache (`vae.decode_start` / `decode_continue`, the
`--vae` config with random weights; its latent width must be the DiT's, e.g. wan2.2-vae for TI2V-5B): the
chunks are decoded after the rollout inside the same program, the same work as decoding each as it comes.
One JSON line per mode (bench/common): median_s, latent and video frames per second, chunk_s (the chunked
rows), the DiT's analytic FLOPs per clip (`sample_flops`: the visible keys only) and their rate, MFU against the
datasheet bf16 peak (null on CPU), peak_device_bytes (null on CPU), compiled_bytes. `--warmup 1 --iters 1`
gives a first figure of the slow rows (the 50-step teachers at TI2V-5B) within one short call. `--frames 61`
is the paper's 241-frame clip under the 24-latent cap (9 chunks, the last generated whole and cut): its
chunk_s and peak_device_bytes against the 21-latent row show whether time per chunk and memory stay flat.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax
import jax.numpy as jnp

from hydra0_jax import rollout
from hydra0_jax.bench import profile
from hydra0_jax.bench.common import datasheet_peak, emit, executable_bytes, peak_device_bytes, time_fn
from hydra0_jax.bench.dit import dit_flops
from hydra0_jax.files import split_csv
from hydra0_jax.models import configs, vae, world

MODES = ("bidirectional", "causal", "student", "student_vae")


def _parse(argv):
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench rollout")
  parser.add_argument("--config", default="wan2.2-ti2v-5b")
  parser.add_argument("--frames", type=int, default=21, help="latent frames")
  parser.add_argument("--height", type=int, default=30, help="latent rows")
  parser.add_argument("--width", type=int, default=52, help="latent columns")
  parser.add_argument("--steps", type=int, default=50, help="denoising steps of the teachers")
  parser.add_argument("--student-steps", type=int, default=4, help="re-noising steps per chunk of the student")
  parser.add_argument("--modes", default=",".join(MODES))
  parser.add_argument("--chunk-frames", type=int, default=7)
  parser.add_argument("--max-frames", type=int, default=24)
  parser.add_argument("--tracks", type=int, default=128)
  parser.add_argument("--vae", default="wan2.2-vae", help="the VAE of the student_vae mode (models/vae.py CONFIGS)")
  parser.add_argument("--dtype", default=None, help="compute dtype (default: the config's; float32 on CPU)")
  parser.add_argument("--iters", type=int, default=5)
  parser.add_argument("--warmup", type=int, default=3, help="untimed calls before the timed ones (the protocol: 3)")
  parser.add_argument("--profile", default="", help="also trace one more call of each mode into DIR/MODE and print where "
                                                     "its device time goes (bench/profile.py)")
  parser.add_argument("--set", action="append", default=[], metavar="FIELD=INT",
                      help="override an integer DiTConfig field, e.g. --set num_layers=8 (repeatable)")
  parser.add_argument("--compile-option", action="append", default=[], metavar="KEY=VALUE",
                      help="an XLA compiler option (e.g. xla_backend_optimization_level=0: a quick CPU smoke run)")
  args = parser.parse_args(argv)
  args.compile_options = dict(o.split("=", 1) for o in args.compile_option if "=" in o)
  if len(args.compile_options) != len(args.compile_option):
    raise SystemExit(f"bench rollout: --compile-option expected KEY=VALUE, got {args.compile_option}")
  if args.config not in configs.CONFIGS:
    raise SystemExit(f"bench rollout: --config expected one of {sorted(configs.CONFIGS)}, got {args.config!r}")
  if args.frames < 1:
    raise SystemExit(f"bench rollout: --frames expected at least 1 latent frame, got {args.frames}")
  modes = tuple(split_csv(args.modes))
  if not modes or any(m not in MODES for m in modes):
    raise SystemExit(f"bench rollout: --modes expected a comma list of {MODES}, got {args.modes!r}")
  overrides = {}
  for item in args.set:
    name, _, value = item.partition("=")
    if name not in {f.name for f in dataclasses.fields(configs.DiTConfig)} or not value.lstrip("-").isdigit():
      raise SystemExit(f"bench rollout: --set expected FIELD=INT with FIELD a DiTConfig field, got {item!r}")
    overrides[name] = int(value)
  return args, modes, overrides


def sample_flops(cfg, frames: int, h: int, w: int, steps: int, *, chunk_frames: int | None = None,
                 max_frames: int | None = None) -> float:
  """Analytic model FLOPs of one clip's DiT calls (bench.dit.dit_flops; the VAE not counted).

  Bidirectional (`chunk_frames` None): `steps` calls over the whole window. Causal: per chunk c, `steps`
  denoising calls and one recache of its `chunk_frames` frames, attending to the keys they see:
  min((c + 1) * chunk_frames, max_frames) frames, the cache's sink, its recent window and the chunk itself
  (`kv_cache.visible_length`). Masked-out cache slots that a dense kernel still computes are not counted
  (they are not the model's work). A clip that is not a whole number of chunks is generated with its last
  chunk whole (`causal/rollout.py`): that chunk is counted whole, as it is computed."""
  if chunk_frames is None:
    return steps * dit_flops(cfg, frames, h, w)
  chunks = -(-frames // chunk_frames)
  cap = max_frames or max(chunks * chunk_frames, 2 * chunk_frames)
  return float(sum((steps + 1) * dit_flops(cfg, chunk_frames, h, w, key_frames=min((c + 1) * chunk_frames, cap))
                   for c in range(chunks)))


def _decoder(args, cfg, dtype):
  """(VAE config, random parameters) of `--vae` for the student_vae mode."""
  if args.vae not in vae.CONFIGS:
    raise SystemExit(f"bench rollout: --vae expected one of {sorted(vae.CONFIGS)}, got {args.vae!r}")
  vcfg = dataclasses.replace(vae.CONFIGS[args.vae], dtype=dtype)
  if vcfg.z_dim != cfg.in_channels:
    raise SystemExit(f"bench rollout: --vae {args.vae} has {vcfg.z_dim} latent channels, expected the DiT's "
                     f"in_channels = {cfg.in_channels}")
  return vcfg, vae.init_params(vcfg, jax.random.key(2))


def run(argv) -> list[dict]:
  args, modes, overrides = _parse(argv)
  cfg = dataclasses.replace(configs.CONFIGS[args.config], **overrides)
  if cfg.experts:
    raise SystemExit(f"bench rollout: --config {args.config} has two experts; the world model runs one")
  dtype = args.dtype or ("float32" if jax.devices()[0].platform == "cpu" else cfg.dtype)
  cfg = dataclasses.replace(cfg, dtype=dtype)
  model = world.WorldModel(cfg, condition="side_input", latent_channels=cfg.in_channels, lora_spec=None)
  params = world.init_params(model, jax.random.key(0))
  keys = jax.random.split(jax.random.key(1), 4)
  b, k, h, w, c = 1, args.frames, args.height, args.width, cfg.in_channels
  first = jax.random.normal(keys[0], (b, h, w, c))
  batch = dict(latent_tracks=jax.random.uniform(keys[1], (b, k, args.tracks, 2), minval=-0.9, maxval=0.9),
               latent_visible=jnp.ones((b, k, args.tracks), bool))
  context = jax.random.normal(keys[2], (b, cfg.text_len, cfg.text_dim))
  records = []
  for mode in modes:
    causal = dict(chunk_frames=args.chunk_frames, max_frames=args.max_frames) if mode != "bidirectional" else {}
    student = mode.startswith("student")
    steps = args.student_steps if student else args.steps
    sampler = "renoise" if student else "unipc"
    settings = rollout.SampleSettings(num_steps=steps, sampler=sampler, **causal)
    vcfg, vparams = _decoder(args, cfg, dtype) if mode == "student_vae" else (None, None)

    def sample(params, vparams, first, batch, context, key, settings=settings, vcfg=vcfg):  # VAE weights: inputs
      x0_like = jnp.broadcast_to(first[:, None], (b, k) + first.shape[1:])
      cond = world.conditions(model, x0_like, batch)
      latents = rollout.sample_latents(model, settings, params, first, cond, context, key, num_frames=k)
      if vcfg is None:
        return latents
      video, cache = vae.decode_start(vcfg, vparams, latents[:, :1])
      pieces = [video]
      for lo in range(0, k, args.chunk_frames):  # chunk by chunk, the cache carried
        piece, cache = vae.decode_continue(vcfg, vparams, latents[:, max(lo, 1):lo + args.chunk_frames], cache)
        pieces.append(piece)
      return jnp.concatenate(pieces, axis=1)

    compiled = jax.jit(sample).lower(params, vparams, first, batch, context, keys[3]).compile(
        args.compile_options or None)
    timing = time_fn(lambda: compiled(params, vparams, first, batch, context, keys[3]), warmup=args.warmup,
                     iters=args.iters)
    config = dict(model=args.config, overrides=overrides, mode=mode, latents=[b, k, h, w, c], steps=steps,
                  sampler=sampler, dtype=dtype,
                  tokens=k * (h // cfg.patch[1]) * (w // cfg.patch[2]), **causal)
    if causal:
      config["vae"] = args.vae if vcfg is not None else None
    # A clip that is not whole chunks (241 frames: 61 latents) runs its last chunk whole (causal/rollout.py).
    per_chunk = {"chunk_s": timing["median_s"] / -(-k // args.chunk_frames)} if causal else {}
    flops = sample_flops(cfg, k, h, w, steps, **causal)
    peak = datasheet_peak()
    records.append(emit("rollout.sample_latents", config, timing, latent_frames_per_s=b * k / timing["median_s"],
                        video_frames_per_s=b * (1 + 4 * (k - 1)) / timing["median_s"], **per_chunk,
                        dit_flops=flops, dit_flops_per_s=flops / timing["median_s"],
                        mfu_datasheet=None if peak is None else flops / timing["median_s"] / peak,
                        peak_device_bytes=peak_device_bytes(), compiled_bytes=executable_bytes(compiled)))
    if args.profile:  # one more call traced, after the timing: a JSON line of its own
      trace = os.path.join(args.profile, mode)
      profile.trace_steps(trace, lambda: compiled(params, vparams, first, batch, context, keys[3]), steps=1)
      emit("rollout.profile", config, **profile.summarise(trace, steps=1))
  return records


def main(argv) -> None:
  run(argv)
