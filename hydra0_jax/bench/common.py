"""Shared timing and reporting for `python -m hydra0_jax.bench NAME` (architecture.md §4 "Benchmarks").

Each measurement prints one JSON line: name, config, card, median/min/max seconds, and derived rates.
Timing warms up first (compilation excluded), blocks until ready, and reports the median.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from typing import Any, Callable

import jax


# Dense bf16 tensor-core peaks of the datasheets (FLOP/s, without sparsity): the MFU denominator of the issues'
# targets. The H200 has the H100 SXM's compute (and more, faster memory).
DATASHEET_BF16 = {"H100": 989e12, "H200": 989e12}


def datasheet_peak() -> float | None:
  """The datasheet dense bf16 FLOP/s of this accelerator (None: a CPU or a card not listed)."""
  name = card()
  return next((peak for key, peak in DATASHEET_BF16.items() if key in name), None)


def card() -> str:
  """The accelerator's name, e.g. 'NVIDIA H100 80GB HBM3', or 'cpu (N cores)'."""
  d = jax.devices()[0]
  if d.platform == "cpu":
    import os

    return f"cpu ({os.cpu_count()} cores)"
  return getattr(d, "device_kind", d.platform)


def time_fn(fn: Callable[[], Any], *, warmup: int = 3, iters: int = 10) -> dict[str, float]:
  """Median/min/max wall seconds of `fn()` (its result is blocked on), after `warmup` calls."""
  for _ in range(warmup):
    jax.block_until_ready(fn())
  samples = []
  for _ in range(iters):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    samples.append(time.perf_counter() - t0)
  return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples), "iters": iters}


def peak_device_bytes() -> int | None:
  """Peak bytes in use on device 0 since start, where the backend reports it (GPU/TPU), else None."""
  stats = jax.devices()[0].memory_stats()
  if not stats:
    return None
  return int(stats.get("peak_bytes_in_use", stats.get("bytes_in_use", 0)))


def executable_bytes(compiled) -> int | None:
  """XLA's scratch + output size of a compiled executable: the memory it needs beyond its inputs (None
  where the backend has no memory analysis)."""
  try:
    analysis = compiled.memory_analysis()
  except Exception:  # noqa: BLE001 - not every backend implements it
    return None
  if analysis is None:
    return None
  return int(analysis.temp_size_in_bytes + analysis.output_size_in_bytes)


def compiled_temp_bytes(jitted, *args) -> int | None:
  """`executable_bytes` of a jitted function compiled for `args` (compiles it once more)."""
  try:
    compiled = jitted.lower(*args).compile()
  except Exception:  # noqa: BLE001 - not every backend implements it
    return None
  return executable_bytes(compiled)


def emit(name: str, config: dict[str, Any], timing: dict[str, float] | None = None, **derived: Any) -> dict:
  """Prints and returns one JSON line."""
  record = {"name": name, "config": config, "card": card(), **(timing or {}), **derived}
  print(json.dumps(record), flush=True)
  sys.stdout.flush()
  return record
