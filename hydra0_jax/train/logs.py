"""Training logs: a progress bar with step rate and ETA, JSONL metrics and TensorBoard event files.

Only process 0 writes (multi-host runs log once). `metrics.jsonl` gets one JSON object per log interval
(step, wall time, the interval's mean loss, loss per flow mode and per dataset, grad norm, learning
rate, steps/s, samples/s) and one per evaluation ({"step", "eval": {...}}); on resume the lines after
the restored step are dropped first, so the file always describes one consistent run. TensorBoard event
files (tensorboardX, no TensorFlow needed) hold the same scalars under `tb/`.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping

import numpy as np

from hydra0_jax.files import write_text


def _scalar(value):
  value = float(np.asarray(value))
  return value if math.isfinite(value) else None


class TrainLog:
  """`log(step, scalars)`, `log_eval(step, record)`, `advance(n)`, `close()`; a no-op off process 0."""

  def __init__(self, workdir: str, *, total_steps: int, start_step: int = 0, enabled: bool = True,
               progress: bool = True):
    self.enabled = enabled
    self.path = os.path.join(workdir, "metrics.jsonl")
    self._writer = self._bar = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    self._truncate_after(start_step)
    try:
      from tensorboardX import SummaryWriter  # noqa: PLC0415

      self._writer = SummaryWriter(os.path.join(workdir, "tb"), purge_step=start_step + 1 if start_step else None)
    except ImportError:  # optional: the JSONL log is the record
      self._writer = None
    if progress:
      from tqdm import tqdm  # noqa: PLC0415

      self._bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True)

  def _truncate_after(self, step: int) -> None:
    """Keeps the lines of steps <= `step` (a resumed run rewrites what came after its checkpoint)."""
    if not os.path.exists(self.path):
      return
    kept = []
    with open(self.path) as f:
      for line in f:
        try:
          if json.loads(line).get("step", 0) <= step:
            kept.append(line if line.endswith("\n") else line + "\n")
        except json.JSONDecodeError:  # a line cut by a kill
          continue
    write_text(self.path, "".join(kept))

  def _append(self, record: Mapping) -> None:
    with open(self.path, "a") as f:
      f.write(json.dumps(record, sort_keys=True) + "\n")
      f.flush()

  def log(self, step: int, scalars: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    clean = {k: _scalar(v) for k, v in scalars.items()}
    self._append({"step": int(step), "time": time.time(), **clean})
    if self._writer is not None:
      for name, value in clean.items():
        if value is not None:
          self._writer.add_scalar(f"train/{name}", value, int(step))
    if self._bar is not None and clean.get("loss") is not None:
      self._bar.set_postfix(loss=f"{clean['loss']:.4f}", refresh=False)

  def log_eval(self, step: int, record: Mapping) -> None:
    if not self.enabled:
      return
    self._append({"step": int(step), "time": time.time(), "eval": dict(record)})
    if self._writer is not None:
      for name, value in record.items():
        if isinstance(value, (int, float)) and math.isfinite(float(value)):
          self._writer.add_scalar(f"eval/{name}", float(value), int(step))
      self._writer.flush()

  def advance(self, steps: int = 1) -> None:
    if self._bar is not None:
      self._bar.update(steps)

  def write(self, message: str) -> None:
    if not self.enabled:
      return
    if self._bar is not None:
      self._bar.write(message)
    else:
      print(message, flush=True)

  def close(self) -> None:
    if self._bar is not None:
      self._bar.close()
    if self._writer is not None:
      self._writer.close()
