"""One evaluation entry point for runs and checkpoints (paper §4 "Metrics", Table "Checkpoint evaluation").

    python -m hydra0_jax.eval --checkpoint RUN[@STEP] [--checkpoint RUN2 ...] [--name NAME ...]
        [--split val,heldout[,train]] [--windows 100] [--out DIR] [--batch 8] [--num-steps N] [--no-epe]
        [--lpips alex|vgg|none] [--fvd] [--tracks DIR] [--export-tracking] [--videos-from OUT] [--panels 8]
        [--devices N] [--still-detail-tau TAU]

RUN: a training run's workdir (its latest step, or `@STEP`) or a shipped weights folder. Every checkpoint is
evaluated on the same windows as the trainer's final evaluation (train/evaluate.py: the first `--windows`
of each split in index order, conditioned on the robot's own action flow, or the native actions of the
baseline), generated `--batch` windows at a time on the accelerator, and scored on the host: PSNR, SSIM,
LPIPS (eval/lpips.py) with the first frame held still as reference; gripper / robot / object EPE with the
static and tracker-floor references (eval/tracking.py; `--tracks DIR` scores another tracker's tracks of
the same videos instead of the Lucas-Kanade fallback); `--still-detail-tau TAU` decodes a change model keeping
the first frame's detail only where its latents change less than TAU (`rollout.decode`; default the run's own
`model.still_detail_tau`); with `--fvd`, FVD (eval/fvd.py: I3D logits of
16-frame clips, stride 16, bilinear 224 x 224) of each split's windows against the ground truth, with the
still-frame reference.

Written to DIR (default `<first RUN>/eval`):

- `<name>/settings.json`: what decides the numbers (run, step, sampler steps, batch, seed, tracker, ...);
  resuming into a folder evaluated with other settings is an error naming the field.
- `<name>/windows.jsonl`: one line per window (split, index, window id, every score), appended and fsynced
  one batch at a time: a killed evaluation resumes at the first batch it had not finished (each batch's
  noise comes from its own key, so a resumed evaluation writes what an uninterrupted one would).
- `<name>/summary.json`: the trainer's summary layout (`{"eval": {"<split>/<metric>": mean,
  "<split>/<metric>_windows": [...], "<split>/window_ids": [...]}}`), so that `eval.compare` pairs two
  evaluations (or an evaluation and a training run) window by window and `eval.report` tabulates them.
- `<name>/videos/<split>/<index>.mp4`: the panels (action flow, generated, ground truth) of the first
  `--panels` windows; with `--export-tracking`, `<name>/tracking/<split>/<index>.{generated,gt}.mp4` and
  `<index>.queries.npy` (CoTracker's query layout `[N, 3]` = (frame 0, x, y) in its pixel convention) for
  an external tracker, whose outputs `<index>.generated.npz` / `<index>.gt.npz` in `<TRACKS>/<split>/`
  `--tracks TRACKS` then reads; `--videos-from EARLIER_OUT` scores those exported videos (bit-exact) instead
  of generating them again, when EARLIER_OUT's evaluation of the same name had the same generation settings.
- `report.md` / `report.json`: the paper-style table of every checkpoint and the references (eval/report.py);
  `index.html` with the table, the plots of the metrics against training step for runs that logged periodic
  evaluations (`plots/*.png`), and each evaluation's panels playable side by side (eval/html.py).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import json
import os
import sys
import warnings

import jax
import numpy as np
from tqdm import tqdm

from hydra0_jax import rollout as rollout_lib
from hydra0_jax.data import pipeline
from hydra0_jax.data.video_io import read_video, write_mp4
from hydra0_jax.eval import frechet, html, panels, plots, report, tracking
from hydra0_jax.eval.runner_state import (WINDOWS_FILE, Settings, append_lines, check_settings,  # noqa: F401
                                          check_videos_from, parse_checkpoint, read_windows, safe_name)
from hydra0_jax.eval import fvd as fvd_lib
from hydra0_jax.eval import lpips as lpips_lib
from hydra0_jax.train import config as config_lib
from hydra0_jax.files import fail, split_csv, write_json, write_npy, write_npz, write_text
from hydra0_jax.train import evaluate, inference

def cotracker_queries(flow: dict) -> np.ndarray:
  """CoTracker queries `[N, 3]` (0, x, y) of the points the EPE tracks (tracking.queried_points), in
  CoTracker's pixel convention (a pixel's centre at its integer index: ours minus 0.5)."""

  ids = np.flatnonzero(tracking.queried_points(flow["visible"], flow["category"], flow["end_effector"]))
  uv = flow["tracks"][0, ids].astype(np.float32) - 0.5
  return np.concatenate([np.zeros((len(ids), 1), np.float32), uv], axis=1)


class CheckpointEvaluation:
  """Evaluates one checkpoint into `folder` (module docstring); `run()` returns its summary."""
  def __init__(self, loaded, settings: Settings, folder: str, *, progress: bool = True, compiled: dict | None = None):
    self.loaded, self.settings, self.folder, self.progress = loaded, settings, folder, progress
    c = loaded.config.unlock()
    c.eval.num_steps = settings.num_steps
    c.model.still_detail_tau = settings.still_detail_tau
    self.config = c.lock()
    self.job = dataclasses.replace(loaded.job, config=self.config, model=dataclasses.replace(
        loaded.job.model, still_detail_tau=settings.still_detail_tau))
    # Checkpoints of one model and sampler share one jitted rollout (`compiled`: key -> it), so that a
    # second checkpoint of a run is not compiled again; the codec is bound per checkpoint.
    key = json.dumps({k: v for k, v in self.config.to_dict().items() if k not in ("workdir", "train", "optim")},
                     sort_keys=True, default=str)
    compiled = {} if compiled is None else compiled
    if key not in compiled:
      compiled[key] = rollout_lib.make_rollout(self.job.model, self.job.codec,
                                               config_lib.make_sample_settings(self.config)).func
    self.rollout = functools.partial(compiled[key], self.job.codec)
    self.tracker = tracking.make_tracker("" if settings.tracker == "lucas_kanade" else settings.tracker)
    self.lpips = self._load_lpips()
    self.i3d = self._load_i3d()

  def _load_lpips(self):
    if not self.settings.lpips:
      return None
    try:
      return lpips_lib.load_lpips(self.settings.lpips)
    except ValueError as err:
      warnings.warn(f"--lpips {self.settings.lpips}: LPIPS not computed: {err}", stacklevel=2)
      return None

  def _load_i3d(self):
    if not self.settings.fvd:
      return None

    return fvd_lib.I3D()  # --fvd asks for it: missing weights are an error (eval/fvd.py says where it looks)

  def _exported(self, split: str, indices) -> np.ndarray:
    """The generated videos of windows `indices` from the `videos_from` evaluation's lossless export."""
    out = []
    for index in indices:
      path = os.path.join(self.settings.videos_from, "tracking", split, f"{index:04d}.generated.mp4")
      if not os.path.isfile(path):
        fail(path, "file", "the window's exported generated video (an evaluation run with --export-tracking "
             "over at least these windows)", "no such file")
      out.append(np.asarray(read_video(path)[0], np.uint8))
    return np.stack(out)

  def _generate(self, split_index: int, chunk: int, batch) -> np.ndarray:
    video = batch["video"]
    context = self.job.text_encoder.encode([str(s) for s in batch["caption"]])
    inputs = dict(first_frame=video[:, 0], tracks_px=batch["tracks"], visible=batch["visible"], context=context,
                  actions=batch.get("actions"))
    inputs = evaluate._replicated(self.job.mesh, {k: v for k, v in inputs.items() if v is not None})
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(self.settings.seed), split_index), chunk)
    return np.asarray(jax.device_get(rollout_lib.to_uint8(self.rollout(self.loaded.params, key=key, **inputs))))

  def _score(self, split: str, indices, entries, batch, generated, flows) -> list[dict]:
    gt = np.asarray(batch["video"], np.uint8)
    lpips_params = self.lpips
    if lpips_params is not None and min(gt.shape[2:4]) < lpips_lib.min_size(lpips_lib.net_of(lpips_params)):
      warnings.warn(f"{split}: frames {gt.shape[3]} x {gt.shape[2]} are below LPIPS' smallest: not computed",
                    stacklevel=2)
      lpips_params = self.lpips = None
    scores = evaluate.window_scores(generated, gt, lpips_params)
    records = [{"split": split, "index": int(index), "window_id": entry.id,
                **{k: float(v[i]) for k, v in scores.items()}} for i, (index, entry) in enumerate(zip(indices, entries))]
    if self.settings.epe:
      names = [f"{split}/{index:04d}." for index in indices]

      def one(i):
        flow = flows[i]
        return self._epe(generated[i], gt[i], flow, names[i])

      with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        for record, epe in zip(records, pool.map(one, range(len(entries)))):
          record.update(epe)
    return records

  def _epe(self, generated, gt, flow, name) -> dict:
    return tracking.window_epe(generated, gt, flow["tracks"], flow["visible"], flow["category"],
                               end_effector=flow["end_effector"], tracker=self.tracker, name=name)

  def _write_media(self, split: str, indices, batch, generated, flows) -> None:
    fps = float(self.config.data.fps)
    gt = np.asarray(batch["video"], np.uint8)
    for i, index in enumerate(indices):
      if index < self.settings.panels:
        path = os.path.join(self.folder, "videos", split, f"{index:04d}.mp4")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        frames = panels.panel(gt[i], generated[i], batch["tracks"][i], batch["visible"][i], batch["category"][i],
                              labels=("action flow", "generated", "ground truth"))
        write_mp4(path, frames, fps)
      if self.settings.export_tracking and flows:
        base = os.path.join(self.folder, "tracking", split, f"{index:04d}")
        os.makedirs(os.path.dirname(base), exist_ok=True)
        write_mp4(base + ".generated.mp4", generated[i], fps, lossless=True)
        write_mp4(base + ".gt.mp4", gt[i], fps, lossless=True)
        write_npy(base + ".queries.npy", cotracker_queries(flows[i]))

  def _write_features(self, split: str, indices, batch, generated) -> None:
    """Each window's I3D logits (generated, ground truth, still) for the split's FVD at the end."""
    gt = np.asarray(batch["video"], np.uint8)
    for i, index in enumerate(indices):
      still = np.broadcast_to(gt[i, :1], gt[i].shape)
      arrays = {name: self.i3d.features(fvd_lib.video_clips(video)) for name, video in
                (("generated", generated[i]), ("gt", gt[i]), ("still", still))}
      path = os.path.join(self.folder, "features", split, f"{index:04d}.npz")
      os.makedirs(os.path.dirname(path), exist_ok=True)
      write_npz(path, **arrays)

  def run(self) -> dict:
    s, c = self.settings, self.config
    os.makedirs(self.folder, exist_ok=True)
    check_settings(self.folder, s)
    if s.videos_from:
      check_videos_from(s.videos_from, s)
    lines_path = os.path.join(self.folder, WINDOWS_FILE)
    done = read_windows(lines_path)
    pcfg = evaluate.eval_pipeline_config(c, self.job)
    encode = functools.partial(evaluate._ENCODE, self.job.codec)
    splits = {tag: evaluate.eval_windows(c, tag, s.windows) for tag in s.splits}
    total = sum(len(v) for v in splits.values())
    bar = tqdm(total=total, initial=sum((t, e.id) in done for t, v in splits.items() for e in v),
               desc=f"eval {s.name}", unit="window", disable=not self.progress, file=sys.stderr, dynamic_ncols=True)
    for split, entries in splits.items():
      split_index = evaluate.ALL_SPLITS.index(split)  # the key stream of the split's windows
      for chunk in range(0, (len(entries) + s.batch - 1) // s.batch):
        indices = list(range(chunk * s.batch, min(len(entries), (chunk + 1) * s.batch)))
        todo = [i for i in indices if (split, entries[i].id) not in done]
        if not todo:
          continue
        chosen = [entries[i] for i in indices]
        samples, flows = evaluate.load_windows(chosen, pcfg, with_flows=s.epe or s.export_tracking)
        # One compiled shape: the last, partial batch is padded with its last window (outputs dropped).
        samples = samples + [samples[-1]] * (s.batch - len(samples))
        batch = pipeline.collate(samples, pcfg, encode=encode)
        if s.videos_from:  # the same generation, already done and exported bit-exactly
          generated = self._exported(split, indices)
        else:
          generated = self._generate(split_index, chunk, batch)[:len(indices)]
        if jax.process_index() == 0:
          keep = [indices.index(i) for i in todo]
          sub = {k: _rows(v, keep) for k, v in batch.items()}
          records = self._score(split, todo, [entries[i] for i in todo], sub, generated[keep],
                                [flows[j] for j in keep] if flows else [])
          self._write_media(split, todo, sub, generated[keep], [flows[j] for j in keep] if flows else [])
          if self.i3d is not None:
            self._write_features(split, todo, sub, generated[keep])
          append_lines(lines_path, records)  # last: a window is done once its line is written
          for r in records:
            done[(split, r["window_id"])] = r
        bar.update(len(todo))
    bar.close()
    if jax.process_index() != 0:  # process 0 scores and writes
      return {}
    summary = self.summarize(splits, done)
    write_json(os.path.join(self.folder, "summary.json"), summary)
    return summary

  def summarize(self, splits: dict, done: dict) -> dict:
    """The trainer's summary layout (module docstring) from the per-window lines, in window order."""
    results = {}
    for split, entries in splits.items():
      records = [done[(split, e.id)] for e in entries]
      if not records:
        continue
      keys = dict.fromkeys(k for r in records for k in r if k not in ("split", "index", "window_id"))
      for key in keys:
        values = [r.get(key) for r in records]
        counted = [v for v in values if v is not None]
        if counted:
          results[f"{split}/{key}"] = float(np.mean(counted))
          results[f"{split}/{key}_windows"] = values
      results[f"{split}/windows"] = len(records)
      results[f"{split}/window_ids"] = [e.id for e in entries]
      if self.i3d is not None:
        results.update({f"{split}/{k}": v for k, v in self._fvd(split, len(entries)).items()})
      for i in range(min(len(entries), self.settings.panels)):
        results.setdefault(f"{split}/videos", []).append(os.path.join("videos", split, f"{i:04d}.mp4"))
    return {"run": self.settings.run, "workdir": self.settings.run, "step": self.settings.step, "settings": self.settings.record(),
            "eval": results}

  def _fvd(self, split: str, count: int) -> dict:
    stats = {name: frechet.FeatureStats(f"FVD {name} clips ({split})") for name in ("gt", "generated", "still")}
    for index in range(count):
      path = os.path.join(self.folder, "features", split, f"{index:04d}.npz")
      with np.load(path, allow_pickle=False) as arrays:
        for name, acc in stats.items():
          acc.update(arrays[name])
    return {"fvd": frechet.frechet_distance_stats(stats["gt"], stats["generated"]),
            "fvd_still": frechet.frechet_distance_stats(stats["gt"], stats["still"]), "fvd_clips": stats["gt"].count}


def _rows(value, keep: list[int]):
  """The rows `keep` of a collated batch entry (arrays and per-sample lists; anything else as is)."""
  if isinstance(value, np.ndarray) and value.ndim:
    return value[keep]
  if isinstance(value, (list, tuple)):
    return [value[i] for i in keep]
  return value


def write_reports(out: str, evaluations: list[tuple[str, dict]], runs: list[str], splits) -> dict:
  """report.md / report.json / plots / index.html of `evaluations` [(name, summary)] in `out`."""
  tables = report.table([(name, summary["eval"]) for name, summary in evaluations], tuple(splits))
  text = report.markdown(tables)
  write_text(os.path.join(out, "report.md"), text)
  write_json(os.path.join(out, "report.json"), report.tables_json(tables))
  figures = plots.training_curves([r for r in runs if os.path.isfile(os.path.join(r, "metrics.jsonl"))],
                                  os.path.join(out, "plots"))
  html.write_page(os.path.join(out, "index.html"), tables, figures, evaluations)
  return tables


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.eval", description=__doc__.split("\n\n")[0])
  parser.add_argument("--checkpoint", action="append", required=True,
                      help="a run's workdir (latest step), RUN@STEP, or a weights folder; repeat for more rows")
  parser.add_argument("--name", action="append", default=[], help="a row label per --checkpoint, in order")
  parser.add_argument("--split", default="val,heldout",
                      help="comma-separated: val, heldout, train (training windows: the memorisation gap)")
  parser.add_argument("--windows", type=int, default=100, help="windows per split (the paper: 100 clips)")
  parser.add_argument("--out", default="", help="the output folder (default: <first checkpoint>/eval)")
  parser.add_argument("--batch", type=int, default=8, help="windows generated at once")
  parser.add_argument("--num-steps", type=int, default=0, help="sampler steps (default: the run's eval.num_steps)")
  parser.add_argument("--seed", type=int, default=0, help="the generation noise seed")
  parser.add_argument("--still-detail-tau", type=float, default=None,
                      help="decode keeping the first frame's detail only where latents change less than this "
                           "(model.still_detail_tau, rollout.decode; 0: everywhere); default: the run's")
  parser.add_argument("--no-ema", action="store_true", help="the live weights instead of the EMA")
  parser.add_argument("--no-epe", action="store_true", help="skip the tracker-based EPE")
  parser.add_argument("--lpips", default="alex", help="LPIPS trunk: alex, vgg or none")
  parser.add_argument("--fvd", action="store_true", help="FVD per split (I3D; needs its weights, eval/fvd.py)")
  parser.add_argument("--tracks", default="", help="a folder of imported tracks (eval/tracking.py ImportedTracks)")
  parser.add_argument("--videos-from", default="",
                      help="an earlier output folder (run with --export-tracking) whose generated videos to score "
                           "instead of generating them again, e.g. with --tracks; evaluations matched by name")
  parser.add_argument("--export-tracking", action="store_true",
                      help="write each window's videos and queries for an external tracker")
  parser.add_argument("--panels", type=int, default=8, help="windows per split with a video panel")
  parser.add_argument("--devices", type=int, default=0, help="local devices to use (default: all)")
  parser.add_argument("--quiet", action="store_true", help="no progress bar")
  args = parser.parse_args(argv)

  try:
    if args.name and len(args.name) != len(args.checkpoint):
      raise ValueError(f"--name: expected one per --checkpoint ({len(args.checkpoint)}), got {len(args.name)}")
    splits = tuple(split_csv(args.split))
    for s in splits:
      if s not in evaluate.ALL_SPLITS:
        raise ValueError(f"--split: expected some of {evaluate.ALL_SPLITS}, got {s!r}")
    for flag, value, low in (("--windows", args.windows, 1), ("--batch", args.batch, 1), ("--panels", args.panels, 0)):
      if value < low:
        raise ValueError(f"{flag}: expected an integer >= {low}, got {value}")
    if args.still_detail_tau is not None and not args.still_detail_tau >= 0.0:
      raise ValueError(f"--still-detail-tau: expected a value >= 0, got {args.still_detail_tau}")
    if args.tracks and args.no_epe:
      raise ValueError("--tracks: imported tracks are for the EPE, which --no-epe turns off")
    checkpoints = [parse_checkpoint(text) for text in args.checkpoint]
    out = os.path.abspath(args.out or os.path.join(checkpoints[0][0], "eval"))
    evaluations, names, compiled = [], [], {}
    for i, (path, step) in enumerate(checkpoints):
      loaded = inference.load_run(path, step=step, use_ema=not args.no_ema, devices=args.devices or None)
      name = args.name[i] if args.name else _default_name(path, loaded.step, checkpoints)
      if name in names:
        raise ValueError(f"--name: expected a distinct label per checkpoint, got {name!r} twice")
      names.append(name)
      settings = Settings(run=os.path.abspath(path), step=int(loaded.step), name=name, splits=splits,
                          windows=args.windows, batch=args.batch,
                          num_steps=args.num_steps or int(loaded.config.eval.num_steps), seed=args.seed,
                          use_ema=not args.no_ema, epe=not args.no_epe,
                          tracker=os.path.abspath(args.tracks) if args.tracks else "lucas_kanade",
                          lpips="" if args.lpips in ("", "none") else args.lpips, fvd=args.fvd,
                          panels=args.panels, export_tracking=args.export_tracking,
                          videos_from=os.path.join(os.path.abspath(args.videos_from), safe_name(name))
                          if args.videos_from else "",
                          still_detail_tau=float(loaded.config.model.still_detail_tau if args.still_detail_tau is None
                                                 else args.still_detail_tau))
      folder = os.path.join(out, safe_name(name))
      summary = CheckpointEvaluation(loaded, settings, folder, progress=not args.quiet, compiled=compiled).run()
      if not summary:  # another process than 0 of a multi-host evaluation: it generated, process 0 writes
        continue
      evaluations.append((name, summary))
      headline = {k: v for k, v in summary["eval"].items() if not isinstance(v, list)}
      print(json.dumps({"name": name, "step": settings.step, "folder": folder, **headline}), flush=True)
    if jax.process_index() == 0:
      write_reports(out, evaluations, [p for p, _ in checkpoints], splits)
      print(json.dumps({"report": os.path.join(out, "report.md"), "page": os.path.join(out, "index.html")}))
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  return 0


def _default_name(path: str, step: int, checkpoints) -> str:
  base = os.path.basename(os.path.normpath(path))
  same = sum(os.path.normpath(p) == os.path.normpath(path) for p, _ in checkpoints)
  return f"{base}@{step}" if same > 1 else base
