"""Throughput of the grain data pipeline (`hydra0_jax.data.pipeline`, paper §3 and §2.1 track sampling).

`python -m hydra0_jax.bench data [--quick] [--batches N] [--batch-size B] [--threads N] [--root DIR]`
writes a synthetic dataset at the `small` preset's resolution (224 x 128, 81-frame windows at 16 fps,
H.264 at crf 18, a 32 x 56 query grid of tracks, precomputed 16x-VAE-shaped latents), or reads DIR's index
when given, and prints one JSON line per pipeline variant: decode only ("video"), decode + pixel-shuffle
encode ("codec"), and stored latents without decoding ("precomputed"); per-batch median/min/max seconds
after warm-up batches (compilation excluded) and samples/s over all timed batches.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np

from hydra0_jax.bench.common import emit
from hydra0_jax.data import layout, pipeline, windows
from hydra0_jax.flow import sampling
from hydra0_jax.flow.egomotion import query_grid
from hydra0_jax.flow.tracks import ActionFlow
from hydra0_jax.models.codec import PixelShuffleCodec

WIDTH, HEIGHT, WINDOW, FPS = 224, 128, 81, 16.0
LATENT_CHANNELS, LATENT_STRIDE = 48, 16


def _episode(rng, episode_id: str, frames: int, windows_per_stream: int) -> layout.Episode:
  """A smooth moving scene (gradient + drifting blocks, as rendered frames compress) with tracks that
  follow a slow drift, so the static filter keeps every window."""
  rows, cols = np.mgrid[0:HEIGHT, 0:WIDTH]
  video = np.empty((frames, HEIGHT, WIDTH, 3), np.uint8)
  base = np.stack([cols * 255 // WIDTH, rows * 255 // HEIGHT, np.full_like(rows, 96)], -1)
  for t in range(frames):
    frame = base.copy()
    for b in range(3):
      u0, v0 = int(20 + 60 * b + 1.5 * t) % (WIDTH - 24), int(20 + 30 * b + 0.5 * t) % (HEIGHT - 24)
      frame[v0:v0 + 24, u0:u0 + 24] = rng.integers(0, 256, 3)
    video[t] = frame
  query = query_grid(HEIGHT, WIDTH, 32, 56)
  drift = np.arange(frames, dtype=np.float32)[:, None, None] * np.array([1.5, 0.5], np.float32)
  tracks = (query[None] + drift + rng.normal(0, 0.3, (frames,) + query.shape)).astype(np.float32)
  visible = (tracks[..., 0] < WIDTH) & (tracks[..., 1] < HEIGHT)
  category = rng.choice(np.array([0, 1, 2], np.int8), len(query), p=[0.6, 0.2, 0.2])
  flow = ActionFlow.create(np.minimum(tracks, [WIDTH - 1e-3, HEIGHT - 1e-3]), visible, category, width=WIDTH,
                           height=HEIGHT)
  k = 1 + (WINDOW - 1) // 4
  latents = rng.normal(size=(windows_per_stream, k, HEIGHT // LATENT_STRIDE, WIDTH // LATENT_STRIDE,
                             LATENT_CHANNELS)).astype(np.float16)
  camera = layout.CameraData(K=np.array([[100.0, 0, WIDTH / 2], [0, 100.0, HEIGHT / 2], [0, 0, 1]]), T_CW=np.eye(4),
                             flow=flow, query_points=query, video=video, query_grid=(32, 56),
                             latents={"vae16": latents})
  pose = np.concatenate([rng.normal(size=(frames, 1, 3)), np.tile([1.0, 0, 0, 0], (frames, 1, 1))], -1)
  states = layout.States(qpos=rng.normal(size=(frames, 9)), joint_targets=rng.normal(size=(frames, 8)),
                         ee_pose=pose, gripper=rng.uniform(0, 0.04, (frames, 1)), ee_names=("ee",))
  return layout.Episode(episode_id=episode_id, embodiment_id="arm7", task_id="push", caption="push the red block",
                        fps=FPS, states=states, cameras={"front": camera})


def write_dataset(root: str, episodes: int, windows_per_stream: int = 2, seed: int = 0) -> str:
  rng = np.random.default_rng(seed)
  ids = [f"ep{i:04d}" for i in range(episodes)]
  layout.write_manifest(root, layout.Manifest(name="bench", fps=FPS, resolution=(WIDTH, HEIGHT), cameras=("front",),
                                              embodiments={"arm7": "single arm"},
                                              splits={"train": ids, "val": [], "test": []}))
  for episode_id in ids:
    layout.write_episode(root, _episode(rng, episode_id, WINDOW * windows_per_stream, windows_per_stream))
  windows.build_index(root, window=WINDOW, fps=FPS)
  return root


def measure(root: str, config: pipeline.PipelineConfig, batches: int, warmup: int) -> dict:
  iterator = pipeline.make_iterator([pipeline.DatasetSpec(root)], config)
  for _ in range(warmup):
    next(iterator)
  samples = []
  start = time.perf_counter()
  for _ in range(batches):
    t0 = time.perf_counter()
    next(iterator)
    samples.append(time.perf_counter() - t0)
  total = time.perf_counter() - start
  timing = {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples), "iters": batches}
  return dict(timing=timing, samples_per_s=batches * config.batch_size / total)


def main(argv: list[str] | None = None) -> list[dict]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench data")
  parser.add_argument("--quick", action="store_true", help="fewer episodes and batches (CPU smoke test)")
  parser.add_argument("--batches", type=int, default=None, help="timed batches per variant")
  parser.add_argument("--batch-size", type=int, default=4)
  parser.add_argument("--threads", type=int, default=2, help="grain ReadOptions.num_threads")
  parser.add_argument("--episodes", type=int, default=None)
  parser.add_argument("--root", default=None, help="an existing dataset with a window index (default: synthetic)")
  args = parser.parse_args(argv or [])
  batches = args.batches if args.batches is not None else (3 if args.quick else 12)
  episodes = args.episodes if args.episodes is not None else (2 if args.quick else 8)
  if batches < 1 or args.batch_size < 1 or episodes < 1:
    raise SystemExit(f"data: --batches, --batch-size and --episodes expected >= 1, got {batches}, "
                     f"{args.batch_size}, {episodes}")
  variants = {
      "video": dict(),
      "codec": dict(codec=PixelShuffleCodec(spatial_stride=16), include_video=False),
      "precomputed": dict(precomputed_latents="vae16", include_video=False),
  }
  records = []
  with tempfile.TemporaryDirectory() as scratch:
    root = args.root or write_dataset(os.path.join(scratch, "bench"), episodes)
    for name, overrides in variants.items():
      if name == "precomputed" and args.root is not None:
        continue  # a user dataset need not carry these latents
      config = pipeline.PipelineConfig(batch_size=args.batch_size, seed=0, num_threads=args.threads,
                                       prefetch=2 * args.batch_size, sampling=sampling.SamplingConfig(), **overrides)
      result = measure(root, config, batches, warmup=2)
      records.append(emit("data_pipeline", dict(variant=name, batch_size=args.batch_size, threads=args.threads,
                                                window=WINDOW, resolution=[WIDTH, HEIGHT], max_tracks=config.max_tracks,
                                                episodes=episodes if args.root is None else None),
                          result["timing"], samples_per_s=result["samples_per_s"]))
  return records
