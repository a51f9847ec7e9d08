"""Paired comparison of two runs' held-out evaluations (paper §4 "Checkpoint evaluation": action flow
against the native-action baseline, or any two checkpoints).

    python -m hydra0_jax.eval.compare RUN_A RUN_B [--confidence 0.95]

RUN_A, RUN_B: workdirs (or their summary.json). Both runs of one corpus evaluate the same windows
(`train/evaluate.py` writes each window's score as `<split>/<metric>_windows`), so the comparison is per
window: for every split and metric both runs report, the mean difference A - B with a Student-t
confidence interval over the windows, and how many windows A wins. Prints JSON lines.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
from scipy import stats

from hydra0_jax.data.files import fail, read_json

METRICS = ("psnr", "ssim")


def _summary(path: str) -> dict:
  file = path if path.endswith(".json") else os.path.join(path, "summary.json")
  if not os.path.isfile(file):
    fail(path, "summary.json", "a run's workdir (or its summary.json) after its final evaluation", "no such file")
  summary = read_json(file)
  if "eval" not in summary:
    fail(file, "eval", "the final evaluation's scores", f"keys {sorted(summary)}")
  return summary


def paired(a, b, *, confidence: float = 0.95) -> dict:
  """Mean of a - b over paired windows, its Student-t interval, the standard error, wins of a."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  if a.shape != b.shape or a.ndim != 1 or a.size < 2:
    raise ValueError(f"a, b: expected two equal-length lists of >= 2 per-window scores, got shapes {a.shape}, "
                     f"{b.shape}")
  diff = a - b
  sem = float(np.std(diff, ddof=1) / np.sqrt(diff.size))
  half = float(stats.t.ppf(0.5 + confidence / 2, diff.size - 1) * sem)
  mean = float(np.mean(diff))
  return {"mean_diff": mean, "ci": [mean - half, mean + half], "sem": sem, "windows": int(diff.size),
          "wins": int(np.sum(diff > 0)), "mean_a": float(np.mean(a)), "mean_b": float(np.mean(b))}


def compare(summary_a: dict, summary_b: dict, *, confidence: float = 0.95) -> list[dict]:
  """One record per (split, metric) that both evaluations hold per window."""
  ea, eb = summary_a["eval"], summary_b["eval"]
  records = []
  for key in sorted(ea):
    split, _, name = key.partition("/")
    metric = name.removesuffix("_windows")
    if not name.endswith("_windows") or metric not in METRICS or key not in eb:
      continue
    if len(ea[key]) != len(eb[key]):
      raise ValueError(f"eval[{key!r}]: expected the same windows in both runs, got {len(ea[key])} and "
                       f"{len(eb[key])} (another corpus or eval.num_windows?)")
    records.append({"split": split, "metric": metric, **paired(ea[key], eb[key], confidence=confidence)})
  if not records:
    raise ValueError("eval: expected per-window scores (<split>/psnr_windows ...) in both summaries, found none "
                     "(evaluations written before they were recorded have only the means)")
  return records


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.eval.compare", description=__doc__.split("\n\n")[0])
  parser.add_argument("run_a")
  parser.add_argument("run_b")
  parser.add_argument("--confidence", type=float, default=0.95)
  args = parser.parse_args(argv)
  try:
    a, b = _summary(args.run_a), _summary(args.run_b)
    for record in compare(a, b, confidence=args.confidence):
      print(json.dumps({"a": a.get("workdir", args.run_a), "b": b.get("workdir", args.run_b), **record}))
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
