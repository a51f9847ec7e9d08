"""`python -m hydra0_jax.bench train_step --config configs/NAME.py [--config.k=v ...] [--batch B] [--iters N]`.

One sharded training step of a config on every visible device (stage "dmd": one distillation iteration,
timed and measured for memory without a FLOP count; stage "wam" is refused: its targets are not
synthesised): the train state is built straight into its shardings for `mesh.*` / `mesh.preset` (parallel.py, as `python -m hydra0_jax.train`
does), the step is the loop's own jitted `train_step` with donation, and the batch is synthetic latents of
the config's shape (the codec's latent grid for `data.window` frames at `data.resolution`, or the size of
the `data.generate_preset` corpus when the resolution is the stored one; `data.max_tracks`
tracks, every flow mode), so no corpus, VAE or text encoder is needed. Parameters are random (timing only):
a LoRA config still computes every LoRA gradient (B = 0 makes them zero, not absent).

Reports per step: median seconds, tokens per second per device (DiT tokens: latent frames x patches),
model FLOPs, MFU against the card's measured bf16 matmul rate (bench.dit.matmul_rate) and against its
datasheet bf16 peak (mfu_datasheet, the issues' denominator), peak device
memory, and the loss (the same on any mesh for a seed: compare runs of one config across meshes).

Model FLOPs of a step: the DiT forward (bench.dit.dit_flops; a teacher-forced config's forward is over the two
streams, 2K frames, each query counting only the keys its block-causal mask lets it see) times (2 + f): the forward, the backward
through the activations (as many FLOPs as the forward; needed for any trainable parameter upstream), and
the weight gradients of the fraction f of the matmul parameters that are trained (f ~ 0 for LoRA, 1 for
full training). Remat's recomputed forward is not counted (the MFU convention).
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from hydra0_jax import parallel
from hydra0_jax.bench import profile
from hydra0_jax.bench.common import datasheet_peak, emit, executable_bytes, peak_device_bytes, time_fn
from hydra0_jax.bench.dit import dit_flops, matmul_rate, teacher_forcing_key_frames
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import world


def _load_config(config_argv: list[str]):
  from absl import flags  # noqa: PLC0415
  from ml_collections import config_flags  # noqa: PLC0415

  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "experiment config file", flag_values=flag_values,
                                  lock_config=True)
  # ml_collections finds the `--config.key=value` overrides in sys.argv, so an in-process call sets it.
  saved, sys.argv = sys.argv, ["bench"] + list(config_argv)
  try:
    flag_values(sys.argv)
  finally:
    sys.argv = saved
  if flag_values.config is None:
    raise SystemExit("bench train_step: --config: expected a config file such as configs/wan22_ti2v_5b.py")
  return flag_values.config


def latent_grid(c) -> tuple[int, int, int, int]:
  """(K, h, w, C) of the config's windows: `data.window` frames at `data.resolution` through its codec."""
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415

  size = tuple(c.data.resolution)
  if not size and c.data.generate_preset:  # the stored size of the built-in corpus is its preset's
    from hydra0_jax.data.synth.generate import get_preset  # noqa: PLC0415

    preset = get_preset(str(c.data.generate_preset))
    size = (preset.width, preset.height)
  if not size:
    raise SystemExit("bench train_step: data.resolution: expected (W, H) (the stored size is unknown without "
                     "a corpus or data.generate_preset), got ()")
  width, height = (int(v) for v in size)
  stride = config_lib.VAE_CODECS[c.model.codec][1] if c.model.codec in config_lib.VAE_CODECS else int(
      c.model.codec_stride)
  if width % stride or height % stride:
    raise SystemExit(f"bench train_step: data.resolution: expected multiples of the codec stride {stride}, got "
                     f"{(width, height)}")
  return (codec_lib.num_latent_frames(int(c.data.window)), height // stride, width // stride,
          config_lib.codec_channels(c))


def synthetic_batch(c, model: world.WorldModel, batch: int, seed: int = 1) -> dict:
  """Latents, tracks, actions and text context of the config's shapes (host numpy, as the loop feeds)."""
  k, h, w, channels = latent_grid(c)
  rng = np.random.default_rng(seed)
  n = int(c.data.max_tracks)
  cfg = model.dit_config
  arrays = {
      "latents": rng.standard_normal((batch, k, h, w, channels), np.float32),
      "latent_tracks": rng.uniform(-1.0, 1.0, (batch, k, n, 2)).astype(np.float32),
      "latent_visible": rng.random((batch, k, n)) < 0.8,
      "mode": np.arange(batch, dtype=np.int32) % 4,
      "dataset": np.zeros(batch, np.int32),
      "context": rng.standard_normal((batch, cfg.text_len, cfg.text_dim), np.float32),
  }
  if model.condition == "native_action":
    arrays["actions"] = rng.standard_normal((batch, 1 + 4 * (k - 1), model.action_dim), np.float32)
  return arrays


def _trained_matmul_fraction(state_params, frozen) -> float:
  """The fraction f of >= 2-D (matmul) parameters that are trained (module docstring)."""
  count = lambda tree: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree) if np.ndim(x) >= 2)  # noqa: E731
  trained, fixed = count(state_params), count(frozen)
  return trained / max(trained + fixed, 1)


def run(argv: list[str] | None = None) -> dict:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench train_step")
  parser.add_argument("--batch", type=int, default=0, help="global batch (default: one per device)")
  parser.add_argument("--iters", type=int, default=5)
  parser.add_argument("--warmup", type=int, default=2)
  parser.add_argument("--profile", default="", help="also trace --profile-steps more steps into this folder and "
                                                     "print where their device time goes (bench/profile.py)")
  parser.add_argument("--profile-steps", type=int, default=3)
  args, config_argv = parser.parse_known_args(argv or [])
  c = _load_config(config_argv)
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415
  from hydra0_jax.train import loop  # noqa: PLC0415
  from hydra0_jax.train import step as step_lib  # noqa: PLC0415

  grid = latent_grid(c)
  job = loop.build_job(c, inputs=False)  # latents and context come in ready: no codec, no text encoder
  loop._abstract(job)  # noqa: SLF001 (the loop's own shardings)
  state, frozen = loop._fresh(job, jax.random.key(int(c.seed)))  # noqa: SLF001
  batch_size = int(args.batch) or jax.device_count()
  arrays = synthetic_batch(c, job.model, batch_size)
  if loop._distilling(job):  # noqa: SLF001 (stage "dmd": the loop's distillation step, student + critic states)
    from hydra0_jax.distill import dmd  # noqa: PLC0415

    train_step = dmd.make_distill_step(job.model, config_lib.make_objective(c), config_lib.make_sample_settings(c),
                                       config_lib.make_dmd(c), job.tx, job.critic_tx, job.optim, num_datasets=1,
                                       codec=None)
  elif loop._wam(job):  # noqa: SLF001
    raise ValueError("stage 'wam': its step needs the action and state targets, which the synthetic batch lacks")
  else:
    train_step = step_lib.make_train_step(job.model, config_lib.make_objective(c), job.tx, job.optim,
                                          num_datasets=1, codec=None)
  with parallel.use_rules(job.mesh, job.rules):
    jitted = jax.jit(train_step, in_shardings=(job.state_shardings, job.frozen_shardings, None),
                     out_shardings=(job.state_shardings, None), donate_argnums=(0,),
                     compiler_options=loop._compiler_options(c))  # noqa: SLF001 (as the loop compiles it)
    batch = parallel.global_batch_from_local(arrays, job.mesh, job.rules)
    compiled = jitted.lower(state, frozen, batch).compile()  # once: its memory analysis, then the steps
    temp = executable_bytes(compiled)
    holder = {"state": state, "loss": None}

    def one_step():
      holder["state"], metrics = compiled(holder["state"], frozen, batch)
      holder["loss"] = metrics["loss"]
      return metrics["loss"]

    timing = time_fn(one_step, warmup=args.warmup, iters=args.iters)
    if args.profile:
      profile.trace_steps(args.profile, one_step, steps=args.profile_steps)
  cfg = job.model.dit_config
  k, h, w, _ = grid
  tokens = batch_size * k * (h // cfg.patch[1]) * (w // cfg.patch[2])
  fraction = _trained_matmul_fraction(holder["state"]["params"], frozen)
  o = c.objective
  if o.teacher_forcing:  # the causal stage: [clean ; noisy] streams (2K frames) under the block-causal mask
    per_sample = dit_flops(cfg, 2 * k, h, w, key_frames=teacher_forcing_key_frames(k, o.chunk_frames, o.max_frames))
  else:
    per_sample = dit_flops(cfg, k, h, w)
  flops = batch_size * per_sample * (2.0 + fraction)
  if loop._distilling(job):  # noqa: SLF001
    # A DMD iteration is a critic update or a generator update over a self-forcing rollout (several forwards
    # per chunk, a random exit step): its FLOPs depend on the draw, so no model-FLOP figure (time and memory only).
    flops = None
  rate = None if jax.devices()[0].platform == "cpu" else matmul_rate()
  per_device = None if flops is None else flops / timing["median_s"] / jax.device_count()
  config = dict(args=list(config_argv), preset=c.mesh.preset,
                mesh={a: int(s) for a, s in job.mesh.shape.items()}, devices=jax.device_count(), batch=batch_size,
                latents=list(grid), backbone=c.model.backbone, condition=c.model.condition,
                lora_rank=int(c.model.lora_rank), remat=c.model.remat, dtype=c.model.dtype)
  peak = datasheet_peak()
  line = emit("train.step", config, timing, tokens_per_step=tokens,
              tokens_per_s_per_device=tokens / timing["median_s"] / jax.device_count(),
              flops_per_step=flops, trained_matmul_fraction=fraction, flops_per_s_per_device=per_device,
              matmul_rate=rate, mfu=None if rate is None or per_device is None else per_device / rate,
              mfu_datasheet=None if peak is None or per_device is None else per_device / peak,
              peak_device_bytes=peak_device_bytes(), compiled_temp_bytes=temp,
              trainable_params=world.count_params(holder["state"]["params"]), frozen_params=world.count_params(frozen),
              loss=float(jax.device_get(holder["loss"])))
  if args.profile:  # the traced steps' device time by op and kind: a JSON line of its own, after the timing's
    emit("train.step.profile", config, **profile.summarise(args.profile, steps=args.profile_steps))
  return line


def main(argv: list[str]) -> None:
  try:
    run(argv)
  except ValueError as err:
    sys.exit(f"bench train_step: {err}")
