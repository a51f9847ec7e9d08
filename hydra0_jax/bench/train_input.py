"""`python -m hydra0_jax.bench train_input --config configs/NAME.py [--config.k=v ...] [--batches N] [--pipeline-only]`.

The training loop's input path alone, as `python -m hydra0_jax.train` runs it (train/loop.py step 7): the
config's own pipeline (`make_pipeline_config`: its reader threads, prefetch, window cache and collating
thread), then per step `model_inputs` (the captions through the text encoder) and
`parallel.global_batch_from_local` onto the job's mesh, blocked until the arrays are on the device. No model
and no step run, so the figure is the most steps per second the input can feed: when it is below the step's
own rate (`bench train_step`), the trainer waits on its input (docs/perf.md, 2026-12-25: 3.5-5 steps/s of
`small_flow` on an H200 whose step does about 11).

The corpus is the config's `data.roots` (it must exist: no generation here; `--config.data.roots=...` points
it elsewhere); the window index is built when missing, as the trainer does. The window cache is filled
first: `--warm-epochs` passes over the training windows (default 1, so with `data.cache_gb` set the timed
batches read from memory, the trainer's steady state; 0 times the first epoch's decode instead).

One JSON line: per-batch median/min/max seconds of the three stages (the wait for the next collated batch,
the host inputs, the device transfer) and of their sum, samples/s and steps/s over the timed batches.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import jax

from hydra0_jax.bench.common import card, emit
from hydra0_jax.bench.train_step import _load_config


def _stats(samples: list[float]) -> dict:
  return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples)}


def run(argv: list[str] | None = None) -> dict:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench train_input")
  parser.add_argument("--batches", type=int, default=20, help="timed batches")
  parser.add_argument("--pipeline-only", action="store_true",
                      help="time only the wait for the next collated batch (no host inputs, no transfer): what "
                           "the reader threads and the collating thread deliver when nothing else runs")
  parser.add_argument("--warm-epochs", type=float, default=1.0,
                      help="passes over the training windows before timing (fills the window cache)")
  args, config_argv = parser.parse_known_args(argv or [])
  if args.batches < 1 or not (math.isfinite(args.warm_epochs) and args.warm_epochs >= 0):
    raise ValueError(f"--batches: expected >= 1 and --warm-epochs >= 0, got {args.batches}, {args.warm_epochs}")
  c = _load_config(config_argv)
  from hydra0_jax import parallel  # noqa: PLC0415
  from hydra0_jax.data import pipeline  # noqa: PLC0415
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415
  from hydra0_jax.train import data as data_lib  # noqa: PLC0415
  from hydra0_jax.train import loop  # noqa: PLC0415

  with c.unlocked():
    c.data.generate_preset = ""  # time the input, never generate a corpus here
  job = loop.build_job(c)
  data_lib.ensure_corpus(c, log=lambda *a: print(*a, file=sys.stderr))
  local_batch = data_lib.local_batch_size(int(c.data.batch_size))
  pcfg = config_lib.make_pipeline_config(c, job.codec, job.model, batch_size=local_batch,
                                         stack_video=bool(c.data.stack_video))
  specs = data_lib.specs(c, "train")
  windows = sum(len(pipeline.load_records(s)) for s in specs)
  iterator = pipeline.make_iterator(specs, pcfg)
  warm = max(2, math.ceil(args.warm_epochs * windows / local_batch))  # >= 2: the jitted pieces compile
  for _ in range(warm):
    arrays, _ = data_lib.model_inputs(next(iterator), job.text_encoder)
    jax.block_until_ready(parallel.global_batch_from_local(arrays, job.mesh, job.rules))
  waits, hosts, puts, totals = [], [], [], []
  start = time.perf_counter()
  for _ in range(args.batches):
    t0 = time.perf_counter()
    batch = next(iterator)
    t1 = time.perf_counter()
    if not args.pipeline_only:
      arrays, _ = data_lib.model_inputs(batch, job.text_encoder)
    t2 = time.perf_counter()
    if not args.pipeline_only:
      jax.block_until_ready(parallel.global_batch_from_local(arrays, job.mesh, job.rules))
    t3 = time.perf_counter()
    waits.append(t1 - t0)
    hosts.append(t2 - t1)
    puts.append(t3 - t2)
    totals.append(t3 - t0)
  elapsed = time.perf_counter() - start
  config = dict(args=list(config_argv), roots=list(c.data.roots), batch=int(c.data.batch_size),
                local_batch=local_batch, threads=int(c.data.num_threads), prefetch=int(c.data.prefetch),
                batch_prefetch=int(c.data.batch_prefetch), cache_gb=float(c.data.cache_gb), windows=windows,
                warm_batches=warm, host_cpus=_cpus(), pipeline_only=bool(args.pipeline_only))
  batch_bytes = int(sum(v.nbytes for v in arrays.values()))  # parallel.Rows has nbytes too
  return emit("train.input", config, dict(_stats(totals), iters=args.batches), card=card(),
              next_batch=_stats(waits), host_inputs=_stats(hosts), device_put=_stats(puts),
              batch_bytes=batch_bytes, samples_per_s=args.batches * local_batch / elapsed,
              steps_per_s=args.batches / elapsed)


def _cpus() -> int:
  return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def main(argv: list[str]) -> None:
  try:
    run(argv)
  except ValueError as err:
    sys.exit(f"bench train_input: {err}")
