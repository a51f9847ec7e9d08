"""Training curves of runs for the evaluation page (eval/html.py): the periodic held-out evaluations a run
logged (`metrics.jsonl` lines with an "eval" record, train/logs.py) as metric against training step, one
line per run, the still-frame or static reference dashed beside it; and the training loss.

PNG files through matplotlib's Agg backend (no display needed). A run without periodic evaluations (a
weights folder, or a run evaluated only at its end) adds no line; a metric no run logged gets no figure.
"""

from __future__ import annotations

import os

import numpy as np

from hydra0_jax.files import read_jsonl, write_file

# (metric key, label, its reference key or None): the panels, per split.
CURVES = (("psnr", "PSNR (dB) ↑", "psnr_still"), ("ssim", "SSIM ↑", "ssim_still"), ("lpips", "LPIPS ↓", "lpips_still"),
          ("epe_gripper", "gripper EPE (px) ↓", "static_epe_gripper"), ("epe_object", "object EPE (px) ↓",
                                                                       "static_epe_object"))
SPLITS = ("val", "heldout")
REFERENCE_LABELS = {"psnr": "first frame held still", "ssim": "first frame held still",
                    "lpips": "first frame held still", "static": "every track kept at frame 0"}


def read_log(run: str) -> tuple[list[tuple[int, dict]], list[tuple[int, float]]]:
  """([(step, eval record)], [(step, loss)]) of a run's metrics.jsonl ([] and [] without one; a torn last
  line, a run killed mid-write, is skipped: files.py `read_jsonl`)."""
  records, _ = read_jsonl(os.path.join(run, "metrics.jsonl"))
  evals, losses = [], []
  for record in records:
    step = record.get("step") if isinstance(record, dict) else None
    if not isinstance(step, int):
      continue
    if isinstance(record.get("eval"), dict):
      evals.append((step, record["eval"]))
    elif isinstance(record.get("loss"), (int, float)):
      losses.append((step, float(record["loss"])))
  return evals, losses


def _series(evals, key: str) -> tuple[np.ndarray, np.ndarray]:
  points = [(step, r[key]) for step, r in evals if isinstance(r.get(key), (int, float))]
  points = sorted(dict(points).items())  # a resumed run may log a step twice: the last one counts
  return np.asarray([p[0] for p in points]), np.asarray([p[1] for p in points], np.float64)


def training_curves(runs, out: str) -> list[dict]:
  """Writes `out/<split>_<metric>.png` (and `out/loss.png`) for the metrics some run logged, one line per
  distinct run (its folder name; checkpoints of one run share its log) and the reference once (grey, dashed:
  the references depend on the windows, not on the run); returns [{"title", "path"}] of the figures written
  (paths relative to the folder above `out`)."""
  import matplotlib  # noqa: PLC0415

  matplotlib.use("Agg")
  from matplotlib import pyplot as plt  # noqa: PLC0415

  distinct = list(dict.fromkeys(os.path.abspath(r) for r in runs))
  logs = [(os.path.basename(os.path.normpath(run)), *read_log(run)) for run in distinct]
  figures = []

  def save(fig, ax, title: str, filename: str) -> None:
    ax.set_xlabel("training step")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    try:
      write_file(os.path.join(out, filename), lambda handle: fig.savefig(handle, dpi=100, bbox_inches="tight",
                                                                         format="png"))
    finally:
      plt.close(fig)
    figures.append({"title": title, "path": os.path.join(os.path.basename(out), filename)})

  for split in SPLITS:
    for key, label, reference in CURVES:
      lines = [(name, *_series(evals, f"{split}/{key}")) for name, evals, _ in logs]
      lines = [line for line in lines if line[1].size]
      if not lines:
        continue
      fig, ax = plt.subplots(figsize=(5, 3.2))
      for name, steps, values in lines:
        ax.plot(steps, values, marker="o", markersize=3, label=name)
      ref = next((r for r in (_series(evals, f"{split}/{reference}") for _, evals, _ in logs) if r[0].size), None)
      if ref is not None:
        ax.plot(*ref, linestyle="--", color="0.5", label=REFERENCE_LABELS[reference.split("_")[0]])
      ax.set_ylabel(label)
      ax.set_title(f"{split}: {label}")
      save(fig, ax, f"{split}: {label}", f"{split}_{key}.png")
  losses = [(name, loss) for name, _, loss in logs if loss]
  if losses:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for name, loss in losses:
      ax.plot([s for s, _ in loss], [v for _, v in loss], marker="o", markersize=2, label=name)
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.set_title("training loss")
    save(fig, ax, "training loss", "loss.png")
  return figures
