"""Where a step's device time goes: a `jax.profiler` trace of a few steps, summarised per XLA op and per kind
(architecture.md §4 "Benchmarks"; issue 13's "profile before changing").

    python -m hydra0_jax.bench train_step --config configs/small_flow.py --batch 32 --profile DIR
    python -m hydra0_jax.bench profile DIR        # the summary again, from the trace (on any machine)

`trace_steps` records the steps into DIR (TensorBoard's profile plugin and Perfetto read it too);
`summarise` reads the newest `*.xplane.pb` under DIR with `jax.profiler.ProfileData` and adds up the op
events: on an accelerator the device planes' "XLA Ops" lines, on the CPU the XLA runtime's threads (their
times overlap, so there the shares say more than the total). Each
op (on a GPU stream: each kernel) is put in one kind by its name and HLO text: matmul (cuBLAS / dot), attention (cuDNN fused attention),
collective, copy (copies, transposes), fusion (XLA's own elementwise and reduction kernels), other.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import sys
from typing import Any, Callable

import jax

KINDS = ("matmul", "attention", "collective", "copy", "fusion", "other")
_KIND_PATTERNS = (  # first match wins; searched in the op's name and HLO text
    ("attention", re.compile(r"cudnn|sdpa|fmha|flash|dot_product_attention|attention", re.I)),
    # nvjet_*: cuBLAS's Hopper kernels; gemm_fusion_*: XLA's Triton matmul fusions.
    ("matmul", re.compile(r"gemm|cublas|nvjet|cutlass|matmul|\bdot\b|dot\.|dot_general|triton_gemm", re.I)),
    ("collective", re.compile(r"all-reduce|all-gather|reduce-scatter|all-to-all|collective|nccl", re.I)),
    ("copy", re.compile(r"^copy|^transpose|memcpy|dynamic-update-slice", re.I)),
    ("fusion", re.compile(r"fusion", re.I)),
)
# The CPU runtime's bookkeeping events, and container ops whose bodies' ops are events of their own.
_SKIP = ("ThreadpoolListener", "ThunkExecutor", "end: ", "while", "conditional")


def kind_of(name: str, hlo: str = "") -> str:
  for kind, pattern in _KIND_PATTERNS:
    if pattern.search(name) or (hlo and pattern.search(hlo)):
      return kind
  return "other"


def trace_steps(trace_dir: str, step: Callable[[], Any], steps: int = 3) -> None:
  """Runs `step()` `steps` times inside a profiler trace written under trace_dir."""
  os.makedirs(trace_dir, exist_ok=True)
  with jax.profiler.trace(trace_dir):
    out = None
    for i in range(steps):
      with jax.profiler.StepTraceAnnotation("step", step_num=i):
        out = step()
        jax.block_until_ready(out)


def _op_lines(data):
  """(plane, line) pairs that hold the op events: device "XLA Ops" lines, else the device's stream lines (a GPU
  trace as jax.profiler writes it: one event per kernel, CUDA-graph nodes included), else the CPU runtime's
  threads."""
  planes = [p for p in data.planes if p.name.startswith("/device:")]
  device = [(p, ln) for p in planes for ln in p.lines if ln.name == "XLA Ops"]
  if device:
    return device
  streams = [(p, ln) for p in planes for ln in p.lines if ln.name.startswith("Stream")]
  if streams:
    return streams
  return [(p, ln) for p in data.planes if p.name.startswith("/host:") for ln in p.lines
          if ln.name.startswith("tf_XLA")]


def summarise(trace_dir: str, *, steps: int = 1, top: int = 15) -> dict:
  """{"trace", "ops_ms_per_step", "kinds" {kind: share}, "top" [{name, kind, ms_per_step, calls, share}]}."""
  from jax.profiler import ProfileData  # noqa: PLC0415

  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
  if not files:
    raise ValueError(f"{trace_dir}: expected a jax.profiler trace (a *.xplane.pb under it), found none")
  data = ProfileData.from_file(files[-1])
  times: dict[str, float] = collections.defaultdict(float)
  calls: collections.Counter = collections.Counter()
  kinds: dict[str, str] = {}
  for _, line in _op_lines(data):
    for event in line.events:
      if event.name.startswith(_SKIP) or event.duration_ns <= 0:
        continue
      times[event.name] += event.duration_ns
      calls[event.name] += 1
      if event.name not in kinds:
        stats = dict(event.stats)
        kinds[event.name] = kind_of(event.name, str(stats.get("long_name", stats.get("hlo_op", ""))))
  total = sum(times.values())
  if total <= 0:
    raise ValueError(f"{files[-1]}: no XLA op events with a duration (was the step traced?)")
  by_kind = collections.Counter()
  for name, ns in times.items():
    by_kind[kinds[name]] += ns
  ranked = sorted(times, key=times.get, reverse=True)[:top]
  return {"trace": files[-1], "ops_ms_per_step": total / 1e6 / steps,
          "kinds": {k: by_kind[k] / total for k in KINDS},
          "top": [{"name": n, "kind": kinds[n], "ms_per_step": times[n] / 1e6 / steps, "calls": calls[n] // steps,
                   "share": times[n] / total} for n in ranked]}


def main(argv: list[str]) -> None:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench profile")
  parser.add_argument("trace_dir")
  parser.add_argument("--steps", type=int, default=3, help="steps the trace holds (for the per-step figures)")
  parser.add_argument("--top", type=int, default=15)
  args = parser.parse_args(argv)
  from hydra0_jax.bench.common import emit  # noqa: PLC0415

  try:
    emit("profile", {"trace_dir": args.trace_dir, "steps": args.steps}, **summarise(args.trace_dir, steps=args.steps,
                                                                                     top=args.top))
  except ValueError as err:
    sys.exit(f"bench profile: {err}")
