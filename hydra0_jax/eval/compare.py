"""Paired comparison of two runs' held-out evaluations (paper §4 "Checkpoint evaluation": action flow
against the native-action baseline, or any two checkpoints).

    python -m hydra0_jax.eval.compare RUN_A RUN_B [--confidence 0.95]

RUN_A, RUN_B: workdirs (or their summary.json), evaluation folders of `python -m hydra0_jax.eval`, or
`train.evaluate --json` files of one setting. `train/evaluate.py` writes each window's score as
`<split>/<metric>_windows` and the windows' ids as `<split>/window_ids`, so the comparison is per window:
the windows of B are matched to A's by id (a run's window order may differ, e.g. after another
eval.num_windows or corpus order), and two runs that did not evaluate the same set of windows are an
error naming both runs and the ids that differ. Summaries written before the ids were recorded are
paired by position, with a warning. For every split and metric both runs report (PSNR, SSIM, and the
gripper / robot / object EPE of the final evaluation; not the still-frame, floor and static references,
which do not depend on the run): the mean difference A - B with a Student-t confidence interval over the
windows both score (an EPE pool empty in a window is skipped there), and how many windows A wins
(higher PSNR / SSIM, lower LPIPS / EPE). Prints JSON lines.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import numpy as np
from scipy import stats

from hydra0_jax.files import fail
from hydra0_jax.eval.report import load_evaluations

HIGHER_IS_BETTER = ("psnr", "ssim")
LOWER_IS_BETTER = ("lpips",) + tuple(f"{kind}_{pool}" for pool in ("gripper", "robot", "object")
                                     for kind in ("epe", "epe480"))
METRICS = HIGHER_IS_BETTER + LOWER_IS_BETTER


def _summary(path: str) -> dict:
  """{"eval": scores, "workdir": path} of one RUN argument: a training run's workdir or summary.json, an
  evaluation folder of `python -m hydra0_jax.eval`, or a `train.evaluate --json` file of one setting (read by
  eval/report.py's `load_evaluations`)."""
  evaluations = load_evaluations(path)
  if len(evaluations) != 1:
    fail(path, "settings", "one evaluation to compare (a train.evaluate --json file of one sampler setting)",
         f"{len(evaluations)}: {[label for label, _ in evaluations]}")
  return {"eval": evaluations[0][1], "workdir": path}


def paired(a, b, *, confidence: float = 0.95, higher_is_better: bool = True) -> dict:
  """Mean of a - b over paired windows, its Student-t interval, the standard error, wins of a (windows
  where a is better). None / NaN entries (an empty EPE pool) drop their pair."""
  a, b = (np.asarray([np.nan if v is None else v for v in x], np.float64) for x in (a, b))
  if a.shape != b.shape or a.ndim != 1:
    raise ValueError(f"a, b: expected two equal-length lists of per-window scores, got shapes {a.shape}, {b.shape}")
  both = np.isfinite(a) & np.isfinite(b)
  a, b = a[both], b[both]
  if a.size < 2:
    raise ValueError(f"a, b: expected >= 2 windows scored in both runs, got {a.size}")
  diff = a - b
  sem = float(np.std(diff, ddof=1) / np.sqrt(diff.size))
  half = float(stats.t.ppf(0.5 + confidence / 2, diff.size - 1) * sem)
  mean = float(np.mean(diff))
  wins = diff > 0 if higher_is_better else diff < 0
  return {"mean_diff": mean, "ci": [mean - half, mean + half], "sem": sem, "windows": int(diff.size),
          "wins": int(np.sum(wins)), "better": "higher" if higher_is_better else "lower",
          "mean_a": float(np.mean(a)), "mean_b": float(np.mean(b))}


def _pairing(split: str, ea: dict, eb: dict, names: tuple[str, str]) -> list[int] | None:
  """For one split: positions in B of A's windows, by window id; None (pair by position, warned) when a
  summary has no ids. Raises when the two runs evaluated different windows."""
  key = f"{split}/window_ids"
  ids_a, ids_b = ea.get(key), eb.get(key)
  if ids_a is None or ids_b is None:
    missing = " and ".join(n for n, ids in zip(names, (ids_a, ids_b)) if ids is None)
    warnings.warn(f"eval[{key!r}]: {missing} records no window ids (an evaluation written before they were): the "
                  f"windows of split {split!r} are paired by position", stacklevel=3)
    return None
  for name, ids in zip(names, (ids_a, ids_b)):
    if len(set(ids)) != len(ids):
      twice = sorted({i for i in ids if ids.count(i) > 1})
      raise ValueError(f"eval[{key!r}]: expected distinct window ids in {name}, got {twice} more than once")
  only_a, only_b = sorted(set(ids_a) - set(ids_b)), sorted(set(ids_b) - set(ids_a))
  if only_a or only_b:
    raise ValueError(f"eval[{key!r}]: expected the same windows in both runs, got {len(only_a)} only in {names[0]} "
                     f"{only_a[:8]}{' ...' if len(only_a) > 8 else ''} and {len(only_b)} only in {names[1]} "
                     f"{only_b[:8]}{' ...' if len(only_b) > 8 else ''} (another corpus or eval.num_windows?)")
  position = {window: i for i, window in enumerate(ids_b)}
  return [position[window] for window in ids_a]


def compare(summary_a: dict, summary_b: dict, *, confidence: float = 0.95, names: tuple[str, str] | None = None
            ) -> list[dict]:
  """One record per (split, metric) that both evaluations hold per window, B's windows matched to A's by
  id (`<split>/window_ids`; by position, warned, for summaries without ids). names: the runs in errors
  (default: their workdirs)."""
  ea, eb = summary_a["eval"], summary_b["eval"]
  names = names or (str(summary_a.get("workdir", "run A")), str(summary_b.get("workdir", "run B")))
  records, pairings = [], {}
  for key in sorted(ea):
    split, _, name = key.partition("/")
    metric = name.removesuffix("_windows")
    if not name.endswith("_windows") or metric not in METRICS or key not in eb:
      continue
    if split not in pairings:
      pairings[split] = _pairing(split, ea, eb, names)
    order = pairings[split]
    a, b = ea[key], eb[key]
    expected = len(a) if order is None else len(order)
    if len(a) != expected or len(b) != expected:
      raise ValueError(f"eval[{key!r}]: expected the same windows in both runs, got {len(a)} in {names[0]} and "
                       f"{len(b)} in {names[1]}" + (f" for {expected} window ids" if order is not None else "")
                       + " (another corpus or eval.num_windows?)")
    if order is not None:
      b = [b[i] for i in order]
    scored = sum(x is not None and y is not None and np.isfinite(x) and np.isfinite(y) for x, y in zip(a, b))
    if metric in LOWER_IS_BETTER and scored < 2:  # an EPE pool in too few windows (e.g. no gripper in view)
      continue
    records.append({"split": split, "metric": metric,
                    **paired(a, b, confidence=confidence, higher_is_better=metric in HIGHER_IS_BETTER)})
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
    names = (a.get("workdir", args.run_a), b.get("workdir", args.run_b))
    for record in compare(a, b, confidence=args.confidence, names=names):
      print(json.dumps({"a": names[0], "b": names[1], **record}))
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
