"""The paper-style results table (paper §4, Table "Checkpoint evaluation": rows are models, columns the
metrics, mean +- standard error over the evaluation windows) from the evaluations this project writes.

`python -m hydra0_jax.eval.report RUN [RUN ...] [--name NAME ...] [--splits val,heldout] [--epe480] [--out FILE]`

Each RUN is a training run's workdir or its `summary.json` (the trainer's final evaluation,
train/evaluate.py), or the JSON that `python -m hydra0_jax.train.evaluate --json` writes (one evaluation
per sampler setting, labelled "<name> (<n> steps)"). Per split, the rows are every evaluation, then the
references the evaluations carry: the first frame held still (PSNR / SSIM / LPIPS `*_still`), every track
kept at its frame-0 position (the EPEs' `static_`), and the tracker on the ground-truth video (`floor_`).
The references are the same for every run that evaluated the same windows; every evaluation of a split
must have evaluated the same windows (`<split>/window_ids`, as eval/compare.py pairs them), else it is an
error naming both. Columns: PSNR and SSIM (higher is better), LPIPS, object, gripper and robot EPE, FVD
(lower is better); a cell is the mean over the windows where that score exists, +- the standard error of
that mean (sample standard deviation / sqrt(n)), and "-" where no evaluation has it (an evaluation without
LPIPS weights, a corpus without end-effector flags, an evaluation without FVD; FVD is one number per split,
without a standard error). EPE is in pixels of the evaluated frames, or with `--epe480` rescaled to a 480-pixel short side (the paper's unit).

Prints the markdown table; `--out` also writes it (atomically), `--json` the numbers.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from hydra0_jax.files import fail, is_real, read_json, split_csv, write_json, write_text

# (column header, metric key, better): the paper's columns in its order.
COLUMNS = (("PSNR ↑", "psnr", "higher"), ("SSIM ↑", "ssim", "higher"), ("LPIPS ↓", "lpips", "lower"),
           ("object EPE ↓", "epe_object", "lower"), ("gripper EPE ↓", "epe_gripper", "lower"),
           ("robot EPE ↓", "epe_robot", "lower"), ("FVD ↓", "fvd", "lower"))
# Reference rows: (label, prefix or suffix applied to a metric key, the metrics that reference has).
REFERENCES = (("first frame held still", "{}_still", ("psnr", "ssim", "lpips", "fvd")),
              ("every track kept at frame 0 (static)", "static_{}", ("epe_object", "epe_gripper", "epe_robot")),
              ("tracker on the ground truth (floor)", "floor_{}", ("epe_object", "epe_gripper", "epe_robot")))


def load_evaluations(path: str, name: str | None = None) -> list[tuple[str, dict]]:
  """[(label, eval dict)] of one RUN argument (module docstring)."""
  file = path if path.endswith(".json") else os.path.join(path, "summary.json")
  if not os.path.isfile(file):
    fail(path, "summary.json", "a run's workdir, its summary.json or a `train.evaluate --json` file", "no such file")
  record = read_json(file)
  default = name or os.path.basename(os.path.normpath(os.path.dirname(file) if file.endswith("summary.json")
                                                      else os.path.splitext(file)[0]))
  if isinstance(record, dict) and isinstance(record.get("eval"), dict):
    return [(default, record["eval"])]
  if isinstance(record, dict) and isinstance(record.get("settings"), list) and record["settings"]:
    out = []
    for i, setting in enumerate(record["settings"]):
      if not isinstance(setting, dict):
        fail(file, f"settings[{i}]", "an evaluation record (a JSON object)", type(setting).__name__)
      steps = setting.get("num_steps")
      out.append((default if steps is None else f"{default} ({steps} steps)", setting))
    return out
  keys = sorted(record) if isinstance(record, dict) else type(record).__name__
  fail(file, "eval / settings", "a training summary ('eval') or a train.evaluate --json file ('settings')", keys)


def cell(scores: dict, split: str, key: str) -> dict | None:
  """{"mean", "sem", "n"} of `<split>/<key>` from its per-window list (None entries and NaNs dropped), or
  from the mean alone (sem None) when only that was recorded; None when absent."""
  windows = scores.get(f"{split}/{key}_windows")
  if windows is not None:
    values = np.asarray([np.nan if v is None else v for v in windows], np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
      return None
    sem = float(np.std(values, ddof=1) / math.sqrt(values.size)) if values.size > 1 else None
    return {"mean": float(np.mean(values)), "sem": sem, "n": int(values.size)}
  mean = scores.get(f"{split}/{key}")
  if is_real(mean) and math.isfinite(mean):
    return {"mean": float(mean), "sem": None, "n": None}
  return None


def _check_same_windows(split: str, evaluations: list[tuple[str, dict]]) -> None:
  seen = [(label, scores.get(f"{split}/window_ids")) for label, scores in evaluations
          if f"{split}/window_ids" in scores]
  for label, ids in seen[1:]:
    if sorted(ids) != sorted(seen[0][1]):
      only_a = sorted(set(seen[0][1]) - set(ids))
      only_b = sorted(set(ids) - set(seen[0][1]))
      raise ValueError(f"eval[{split + '/window_ids'!r}]: expected the same windows in every evaluation, got "
                       f"{len(only_a)} only in {seen[0][0]!r} {only_a[:4]} and {len(only_b)} only in {label!r} "
                       f"{only_b[:4]} (another corpus or eval.num_windows?)")


def table(evaluations: list[tuple[str, dict]], splits=("val", "heldout"), *, epe480: bool = False) -> dict:
  """{split: {"windows": n, "rows": [(label, {metric: cell or None})]}} for the splits any evaluation has."""
  if not evaluations:
    raise ValueError("evaluations: expected at least one, got none")
  unit = (lambda k: k.replace("epe_", "epe480_")) if epe480 else (lambda k: k)  # noqa: E731
  out = {}
  for split in splits:
    present = [(label, s) for label, s in evaluations if f"{split}/psnr" in s or f"{split}/windows" in s]
    if not present:
      continue
    _check_same_windows(split, present)
    rows = [(label, {key: cell(s, split, unit(key)) for _, key, _ in COLUMNS}) for label, s in present]
    for label, pattern, keys in REFERENCES:
      values = {}
      for key in keys:  # the first evaluation that carries the reference (they share the windows)
        values[key] = next((c for _, s in present if (c := cell(s, split, pattern.format(unit(key))))), None)
      if any(v is not None for v in values.values()):
        rows.append((label, {key: values.get(key) for _, key, _ in COLUMNS}))
    out[split] = {"windows": present[0][1].get(f"{split}/windows"), "rows": rows}
  if not out:
    raise ValueError(f"evaluations: expected scores of a split in {tuple(splits)}, got none (keys like "
                     f"'val/psnr')")
  return out


SPLIT_NAMES = {"val": "val (training embodiments)", "heldout": "held-out embodiment",
               "train": "training windows (seen in training)"}


def format_cell(c: dict | None, key: str) -> str:
  """A cell's text: "mean ± s.e." (3 decimals for SSIM / LPIPS, 2 otherwise), "-" when absent."""
  if c is None:
    return "-"
  digits = 3 if key in ("ssim", "lpips") else 2
  text = f"{c['mean']:.{digits}f}"
  return text if c["sem"] is None else f"{text} ± {c['sem']:.{digits}f}"


def markdown(tables: dict, *, epe480: bool = False) -> str:
  """The tables as markdown, one per split, columns only where some row has a value."""
  names = SPLIT_NAMES
  parts = []
  for split, t in tables.items():
    columns = [(h, k) for h, k, _ in COLUMNS if any(r[1].get(k) is not None for r in t["rows"])]
    unit = "480p px" if epe480 else "px of the evaluated frames"
    title = f"**{names.get(split, split)}**" + (f", {t['windows']} windows" if t["windows"] else "")
    lines = [f"{title} (mean ± standard error over windows; EPE in {unit})", "",
             "| | " + " | ".join(h for h, _ in columns) + " |", "|---|" + "---|" * len(columns)]
    for label, row in t["rows"]:
      lines.append(f"| {label} | " + " | ".join(format_cell(row.get(k), k) for _, k in columns) + " |")
    parts.append("\n".join(lines))
  return "\n\n".join(parts) + "\n"


def tables_json(tables: dict) -> dict:
  """The tables as JSON: {split: {"windows", "rows": [{"label", <metric>: cell or None}]}}."""
  return {split: {"windows": t["windows"], "rows": [{"label": label, **row} for label, row in t["rows"]]}
          for split, t in tables.items()}


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.eval.report", description=__doc__.split("\n\n")[0])
  parser.add_argument("runs", nargs="+", help="run workdirs, summary.json files or train.evaluate --json files")
  parser.add_argument("--name", action="append", default=[], help="a row label per RUN, in order")
  parser.add_argument("--splits", default="val,heldout")
  parser.add_argument("--epe480", action="store_true", help="EPE rescaled to a 480-pixel short side")
  parser.add_argument("--out", default="", help="also write the markdown here")
  parser.add_argument("--json", default="", help="also write the numbers here")
  args = parser.parse_args(argv)
  try:
    if args.name and len(args.name) != len(args.runs):
      raise ValueError(f"--name: expected one per RUN ({len(args.runs)}), got {len(args.name)}")
    names = args.name or [None] * len(args.runs)
    evaluations = [e for run, name in zip(args.runs, names) for e in load_evaluations(run, name)]
    tables = table(evaluations, tuple(split_csv(args.splits)), epe480=args.epe480)
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  text = markdown(tables, epe480=args.epe480)
  print(text, end="")
  if args.out:
    write_text(args.out, text)
  if args.json:
    write_json(args.json, tables_json(tables))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
