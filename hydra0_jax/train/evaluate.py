"""Held-out evaluation during and after training: sample videos, PSNR / SSIM, gripper and object EPE.

Paper §4 (metrics; the qualitative figures' layout: action-flow overlay, generated, ground truth) and
architecture.md §1.9. Two fixed sets of windows, the first `eval.num_windows` of each in index order, always
the same ones: "val" (windows of the `data.eval_splits` of the training embodiments) and "heldout"
(windows of the embodiments the manifest marks as held out: zero-shot; never in the training split of
the built-in corpus). With `eval.train_windows = N` a third set, "train", holds the first N windows of the
training split of the training embodiments: windows the model was trained on, so the gap between "train"
and "val" shows memorisation (a small corpus learnt by heart scores far above the still frame on "train"
and below it on "val"). `data.eval_keep_only` restricts the sets to windows that pass the filters. Each
window is conditioned as at deployment: the robot's own action flow (flow mode "embodiment": the robot is
the only thing whose motion a command determines; 1-128 of its tracks as in training, or exactly
`eval.flow_tracks`), or the native actions for the baseline. `eval.flow_mode = "none"` evaluates the
same windows without any flow: a model that scores as well without it has not learnt to use the flow.
The rollout (rollout.py) starts from the window's first frame; frames 1.. are scored:

- PSNR and SSIM (eval/metrics.py) of the generated against the ground-truth frames, and of the first
  frame held still (`*_still`: the reference a world model has to beat);
- at the end with `eval.fvd`, FVD (eval/fvd.py: I3D logits of the 16-frame clips of every window) of the
  generated against the ground-truth windows of the split, and of the first frame held still
  (`fvd_still`), with the clip count (`fvd_clips`); one number per split, not per window (a distance
  between distributions: a few hundred clips give a biased, rank-deficient estimate, see eval/fvd.py);
- at the end (`final`), LPIPS (eval/lpips.py, the trunk `eval.lpips`; lower is better) of the same pairs,
  with its still-frame reference `lpips_still`; where no LPIPS weights are found it is left out with a
  warning (eval/lpips.py says where it looks), and `eval.lpips = ""` turns it off;
- at the end (`final`), the paper's gripper / object EPE and the whole robot's: the generated video is
  tracked from the ground-truth frame-0 positions with the fallback tracker and compared with the exact
  ground-truth tracks of the corpus (every embodiment and object track of the window, not just the
  condition's, fitted to the model resolution as the frames are); `<split>/epe480_gripper` pools the
  tracks flagged `end_effector` (docs/data_format.md), `_robot` every embodiment track, `_object` the
  objects'; the same tracker on the ground-truth video gives the floor (`floor_`), a still video the
  static reference (`static_`) (eval/tracking.py `window_epe`). A corpus without end-effector flags gets
  the robot and object EPE only, with a warning.

Every per-window score is also kept as `<key>_windows` (one entry per window, None where an EPE pool is
empty), and `<split>/window_ids` names the windows (`window_id`: dataset, episode, camera, frames), so
that eval/compare.py pairs two runs window by window.

Sample panels of the first `eval.panel_windows` windows go to `<workdir>/samples/<split>_step<step>.mp4`.
Every process runs the (sharded) rollout; process 0 writes.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import warnings

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from hydra0_jax import rollout as rollout_lib
from hydra0_jax.data import layout, pipeline, windows
from hydra0_jax.data.video_io import write_mp4
from hydra0_jax.eval import lpips as lpips_lib
from hydra0_jax.eval import metrics, panels, tracking
from hydra0_jax.flow import sampling
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import step as step_lib


def _replicated(mesh, tree):
  sharding = NamedSharding(mesh, PartitionSpec())
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def held_out_embodiments(root: str) -> set[str]:
  """Embodiments the manifest marks as held out (description "held_out: ..."; data/synth's convention)."""
  manifest = layout.read_manifest(root)
  return {name for name, text in manifest.embodiments.items() if str(text).startswith("held_out")}


_ENCODE = jax.jit(lambda codec, video: codec.encode(video))  # the codec (a pytree) is an argument


def window_scores(generated: np.ndarray, gt: np.ndarray, lpips_params=None) -> dict[str, np.ndarray]:
  """Per-window scores of uint8 videos `[N, T, H, W, 3]` over frames 1.. (frame 0 is the given one): PSNR,
  SSIM and (with `lpips_params`) LPIPS of the generated frames and of the first frame held still, each the
  mean over the frames, `[N]`."""
  still = np.broadcast_to(gt[:, :1], gt[:, 1:].shape)
  scores = {"psnr": metrics.psnr(generated[:, 1:], gt[:, 1:], data_range=255.0).mean,
            "ssim": metrics.ssim(generated[:, 1:], gt[:, 1:], data_range=255.0).mean,
            "psnr_still": metrics.psnr(still, gt[:, 1:], data_range=255.0).mean,
            "ssim_still": metrics.ssim(still, gt[:, 1:], data_range=255.0).mean}
  if lpips_params is not None:  # one window at a time: [T, H, W, 3] through the trunk bounds the memory
    for name, video in (("lpips", generated[:, 1:]), ("lpips_still", still)):
      scores[name] = np.asarray([lpips_lib.lpips_video(lpips_params, video[i], gt[i, 1:]).mean
                                 for i in range(len(gt))], np.float64)
  return {k: np.asarray(v, np.float64).reshape(-1) for k, v in scores.items()}


def fvd_scores(generated: np.ndarray, gt: np.ndarray, i3d) -> dict[str, float]:
  """FVD of uint8 videos `[N, T, H, W, 3]` against the ground truth, and of the first frame held still
  (the still reference), from `i3d` (an `eval.fvd.I3D`: its clips, features and Fréchet distance)."""
  from hydra0_jax.eval import fvd as fvd_lib  # noqa: PLC0415

  def stats(name, videos):
    return i3d.accumulate(fvd_lib.FeatureStats(name), videos)

  real = stats("FVD ground-truth clips", gt)
  still = np.broadcast_to(gt[:, :1], gt.shape)
  return {"fvd": fvd_lib.fvd_from_stats(real, stats("FVD generated clips", generated)),
          "fvd_still": fvd_lib.fvd_from_stats(real, stats("FVD still clips", still)), "fvd_clips": int(real.count)}


def window_id(name: str, record: dict) -> str:
  """A window's id, stable across runs of one corpus: `<dataset>/<episode>/<camera>/<start>:<stop>` (the
  dataset as the pipeline names it, the root's folder name; frames of the index's resampled stream)."""
  start = int(record["start"])
  return f"{name}/{record['episode_id']}/{record['camera']}/{start}:{start + int(record['length'])}"


def reference_flow(root: str, record: dict, resolution) -> dict:
  """The window's full ground-truth flow for the EPE (every track, not the condition's subset), fitted to
  `resolution` (W, H) as pipeline.load_sample fits the frames (None: the index's size): {"tracks",
  "visible", "category", "end_effector" (None when the corpus has no flags)}."""
  data = windows.load_window(root, record, load_video=False, load_extras=False).cameras[record["camera"]]
  tracks, visible = np.asarray(data.flow.tracks), np.asarray(data.flow.visible)
  if resolution is not None and tuple(resolution) != tuple(data.size):
    _, tracks, visible = pipeline.fit_resolution(None, tracks, visible, data.size, tuple(resolution))
  return {"tracks": tracks, "visible": visible, "category": np.asarray(data.flow.category),
          "end_effector": None if data.end_effector is None else np.asarray(data.end_effector, bool)}


SPLITS = ("val", "heldout")  # the evaluation splits (module docstring)
TRAIN = "train"  # the optional set of training windows (eval.train_windows)
ALL_SPLITS = SPLITS + (TRAIN,)


def split_limits(c) -> dict[str, int]:
  """{split tag: windows} of the trainer's evaluation: `eval.num_windows` of each of `SPLITS`, and
  `eval.train_windows` training windows when that is set."""
  limits = {tag: int(c.eval.num_windows) for tag in SPLITS}
  train = int(c.eval.train_windows)
  if train < 0:
    raise ValueError(f"eval.train_windows: expected an integer >= 0, got {train}")
  if train:
    limits[TRAIN] = train
  return limits


@dataclasses.dataclass(frozen=True)
class EvalWindow:
  """One evaluation window: where it is in the index (`pipeline.load_sample`'s arguments) and its id."""

  spec: pipeline.DatasetSpec
  name: str  # the dataset's name (its root's folder)
  dataset: int  # its position in data.roots
  line: int  # the record's line in the window index
  record: dict
  id: str  # window_id


def eval_windows(c, tag: str, limit: int) -> list[EvalWindow]:
  """The first `limit` windows of split `tag` ("val": the `data.eval_splits` of the training embodiments;
  "heldout": the `data.heldout_splits` of the held-out ones; "train": the training split of the training
  embodiments), in index order over `data.roots`."""
  if tag not in ALL_SPLITS:
    raise ValueError(f"split: expected one of {ALL_SPLITS}, got {tag!r}")
  splits = {"val": tuple(c.data.eval_splits), "heldout": tuple(c.data.heldout_splits), TRAIN: ("train",)}[tag]
  out = []
  for dataset, root in enumerate(c.data.roots):
    # Training windows are those the training pipeline reads: the ones that pass the filters.
    keep_only = True if tag == TRAIN else bool(c.data.eval_keep_only)
    spec = pipeline.DatasetSpec(root=root, split=None, keep_only=keep_only,
                                cameras=tuple(c.data.cameras) or None)  # the cameras the run trains on
    name = os.path.basename(os.path.normpath(root))
    held = held_out_embodiments(root)
    for line, record in pipeline.load_records(spec):
      if len(out) == limit:
        return out
      if record["split"] in splits and (record["embodiment_id"] in held) == (tag == "heldout"):
        out.append(EvalWindow(spec, name, dataset, line, record, window_id(name, record)))
  return out


def load_windows(entries, pcfg, *, with_flows: bool) -> tuple[list, list]:
  """(pipeline samples, `reference_flow`s (empty unless with_flows)) of `eval_windows` entries."""
  samples, flows = [], []
  for e in entries:
    samples.append(pipeline.load_sample(e.spec, e.name, e.dataset, e.line, e.record, 0, pcfg))
    if with_flows:
      flows.append(reference_flow(e.spec.root, e.record, pcfg.resolution))
      if flows[-1]["end_effector"] is None:
        warnings.warn(f"{e.spec.root}: tracks.npz: no per-track end_effector flags (a corpus written before they "
                      f"were recorded): no gripper EPE, the robot and object EPE only", stacklevel=2)
  return samples, flows


def eval_sampling(c) -> sampling.SamplingConfig:
  """The track sampling of evaluation: `eval.flow_mode` (default the robot's own flow) always, with
  `eval.flow_tracks` of its tracks (0: the training ranges)."""
  return sampling.single_mode(str(c.eval.flow_mode), c.eval.flow_tracks, names=("eval.flow_mode", "eval.flow_tracks"))


def eval_pipeline_config(c, job):
  """The pipeline settings of evaluation: one window at a time in index order, with its video, conditioned
  as `eval_sampling` says (the robot's own flow only, by default)."""
  pcfg = config_lib.make_pipeline_config(c, job.codec, job.model, batch_size=1, shuffle=False)
  return dataclasses.replace(pcfg, include_video=True, sampling=eval_sampling(c))


class Evaluator:
  """`run(state, frozen, step, final) -> {metric: value}` over the fixed evaluation windows."""

  def __init__(self, job, workdir: str):
    self.job, self.config = job, job.config
    self.sample_dir = os.path.join(workdir, "samples")
    self.settings = config_lib.make_sample_settings(self.config)
    self._windows = None
    self._lpips = None  # loaded on the first final evaluation; False: not available (warned once)
    self._i3d = None  # the same for FVD's I3D
    self._rollout = rollout_lib.make_rollout(job.model, job.codec, self.settings)

  def _lpips_params(self):
    net = str(self.config.eval.get("lpips", ""))
    if not net:
      return None
    if self._lpips is None:
      try:
        self._lpips = lpips_lib.load_lpips(net)
      except ValueError as err:
        warnings.warn(f"eval.lpips = {net!r}: LPIPS not computed: {err}", stacklevel=2)
        self._lpips = False
    return self._lpips or None

  def _fvd_extractor(self):
    if not bool(self.config.eval.get("fvd", False)):
      return None
    if self._i3d is None:
      from hydra0_jax.eval import fvd as fvd_lib  # noqa: PLC0415

      try:
        self._i3d = fvd_lib.I3D()
      except ValueError as err:
        warnings.warn(f"eval.fvd: FVD not computed: {err}", stacklevel=2)
        self._i3d = False
    return self._i3d or None

  def _load(self) -> dict[str, dict]:
    """split -> {"batch": collated pipeline batch, "flows": the windows' full ground-truth flows
    (`reference_flow`; only with eval.flow_epe), "ids": their `window_id`s}."""
    if self._windows is not None:
      return self._windows
    c, job = self.config, self.job
    pcfg = eval_pipeline_config(c, job)
    out = {}
    for tag, limit in split_limits(c).items():
      entries = eval_windows(c, tag, limit)
      if entries:
        samples, flows = load_windows(entries, pcfg, with_flows=bool(c.eval.flow_epe))
        out[tag] = {"batch": pipeline.collate(samples, pcfg, encode=functools.partial(_ENCODE, job.codec)),
                    "flows": flows, "ids": [e.id for e in entries]}
    self._windows = out
    return out

  def run(self, state, frozen, step: int, *, final: bool) -> dict:
    c, job = self.config, self.job
    params = step_lib.eval_params(state, frozen, use_ema=bool(c.eval.use_ema))
    results = {}
    for split, item in self._load().items():
      batch, flows = item["batch"], item["flows"]
      video = batch["video"]
      context = job.text_encoder.encode([str(s) for s in batch["caption"]])
      inputs = dict(first_frame=video[:, 0], tracks_px=batch["tracks"], visible=batch["visible"], context=context,
                    actions=batch.get("actions"))
      inputs = _replicated(job.mesh, {k: v for k, v in inputs.items() if v is not None})
      key = jax.random.fold_in(jax.random.key(int(c.seed) + 1), step)
      generated = np.asarray(jax.device_get(rollout_lib.to_uint8(self._rollout(params, key=key, **inputs))))
      gt = np.asarray(video, np.uint8)
      # Beside each score its reference a world model must beat: the first frame held still (`*_still`).
      lpips_params = self._lpips_params() if final else None
      smallest = lpips_lib.min_size(lpips_lib.net_of(lpips_params)) if lpips_params is not None else 0
      if min(gt.shape[2:4]) < smallest:
        warnings.warn(f"{split}: frames {gt.shape[3]} x {gt.shape[2]} are below LPIPS' smallest ({smallest} px a "
                      f"side): LPIPS not computed", stacklevel=2)
        lpips_params = None
      scores = window_scores(generated, gt, lpips_params)
      for name, per_window in scores.items():
        results[f"{split}/{name}"] = float(np.mean(per_window))
        # Per window (the same windows for every run of a corpus: two runs compare pair by pair).
        results[f"{split}/{name}_windows"] = [float(v) for v in per_window]
      results[f"{split}/windows"] = int(len(gt))
      results[f"{split}/window_ids"] = list(item["ids"])  # eval/compare.py pairs runs by these
      if final and c.eval.flow_epe:
        results.update(_flow_epe(split, generated, gt, flows))
      i3d = self._fvd_extractor() if final else None
      if i3d is not None:
        results.update({f"{split}/{k}": v for k, v in fvd_scores(generated, gt, i3d).items()})
      if jax.process_index() == 0:
        os.makedirs(self.sample_dir, exist_ok=True)
        rows = [panels.panel(gt[i], generated[i], batch["tracks"][i], batch["visible"][i], batch["category"][i],
                             labels=("action flow", "generated", "ground truth"))
                for i in range(min(len(gt), int(c.eval.panel_windows)))]
        path = os.path.join(self.sample_dir, f"{split}_step{step:06d}.mp4")
        write_mp4(path, panels.grid(rows, gap=2), float(c.data.fps))
        results[f"{split}/video"] = path
    return results


def _flow_epe(split: str, generated: np.ndarray, gt: np.ndarray, flows) -> dict:
  """Gripper, robot and object EPE (eval/tracking.py `window_epe`) over the windows: the mean over the
  windows where a pool has counted points, and every window's value (`<key>_windows`, None where the pool
  is empty) so that two runs compare window by window. Two references beside it: the tracker's floor (the
  same tracker on the ground-truth video, `floor_`) and the static baseline (every point kept at its
  frame-0 position: what a video that does not move scores; a tracker that loses a point also freezes it,
  `static_`). flows: `reference_flow` per window, in the generated video's pixels."""
  def one(i):
    flow = flows[i]
    return tracking.window_epe(generated[i], gt[i], flow["tracks"], flow["visible"], flow["category"],
                               end_effector=flow["end_effector"])

  # The tracker (OpenCV's pyramidal Lucas-Kanade) releases the GIL: windows are tracked on threads (about
  # 1 s a window on one core at 224 x 128 x 81 frames, for the generated and the ground-truth video).
  with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
    per_window = list(pool.map(one, range(len(flows))))
  out = {}
  for key in dict.fromkeys(k for record in per_window for k in record):  # in order of first appearance
    values = [record.get(key) for record in per_window]
    counted = [v for v in values if v is not None]
    if counted:  # a pool no window has (no flags in any window, or nothing visible) is not reported
      out[f"{split}/{key}"] = float(np.mean(counted))
      out[f"{split}/{key}_windows"] = values
  return out


def main(argv=None) -> int:
  """`python -m hydra0_jax.train.evaluate RUN [--num-steps 1,4,30] [--windows N] [--train-windows N] [--epe]
  [--flow-mode none|embodiment|object|all] [--flow-tracks N] [--data-root DIR] [--json PATH]`: the trainer's
  held-out evaluation of a run (or a shipped weights folder) at other sampler settings, one line of JSON per
  setting (the sampler-steps ablation of docs/results.md)."""
  import argparse  # noqa: PLC0415
  import json  # noqa: PLC0415
  import sys  # noqa: PLC0415

  from flax import nnx  # noqa: PLC0415

  from hydra0_jax.files import split_csv, write_json  # noqa: PLC0415
  from hydra0_jax.train import data as data_lib  # noqa: PLC0415
  from hydra0_jax.train import inference  # noqa: PLC0415 (inference imports this module)

  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.train.evaluate", description=main.__doc__.split("\n")[0])
  parser.add_argument("run", help="a training run's workdir or a weights folder")
  parser.add_argument("--num-steps", default="",
                      help="comma-separated sampler steps (default: the run's eval.num_steps)")
  parser.add_argument("--sampler", default="", choices=("",) + rollout_lib.SAMPLERS,
                      help="sample with this sampler instead of the run's eval.sampler (a distilled run always "
                           "uses its re-noising steps); e.g. 'renoise' scores a teacher as its student starts")
  parser.add_argument("--windows", type=int, default=0, help="windows per split (default: the run's eval.num_windows)")
  parser.add_argument("--train-windows", type=int, default=None,
                      help="also this many training windows (split 'train': memorisation against 'val'; default: "
                           "the run's eval.train_windows)")
  parser.add_argument("--epe", action="store_true", help="also the gripper / robot / object EPE (tracker on CPU)")
  parser.add_argument("--flow-mode", default="", choices=("",) + sampling.MODE_NAMES,
                      help="condition on this flow mode instead of the run's eval.flow_mode (default the robot's "
                           "own); 'none' shows what the model scores without the flow")
  parser.add_argument("--flow-tracks", type=int, default=None,
                      help="exactly this many tracks of that mode (default: the run's eval.flow_tracks; 0: the "
                           "training ranges)")
  parser.add_argument("--data-root", default="",
                      help="read the windows from this corpus instead of the run's data.roots (e.g. a re-rendered "
                           "copy)")
  parser.add_argument("--out", default="", help="folder for the sample panels (default: <run>/eval)")
  parser.add_argument("--json", default="", help="write every setting's metrics here (a JSON list)")
  args = parser.parse_args(argv)
  try:
    loaded = inference.load_run(args.run)
    steps = [int(s) for s in split_csv(args.num_steps)] or [int(loaded.config.eval.num_steps)]
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  records = []
  for n in steps:
    c = loaded.config.unlock()
    c.eval.num_steps, c.eval.flow_epe = n, bool(args.epe)
    if args.sampler:
      c.eval.sampler = args.sampler
    if args.windows:
      c.eval.num_windows = int(args.windows)
    if args.train_windows is not None:
      c.eval.train_windows = int(args.train_windows)
    if args.flow_mode:
      c.eval.flow_mode = args.flow_mode
    if args.flow_tracks is not None:
      c.eval.flow_tracks = int(args.flow_tracks)
    if args.data_root:
      c.data.roots, c.data.weights, c.data.generate_preset = (args.data_root,), (1.0,), ""
      data_lib.ensure_corpus(c)  # its window index, built with the run's window settings if missing
    job = dataclasses.replace(loaded.job, config=c.lock())
    out = os.path.join(args.out or os.path.join(loaded.config.workdir, "eval"), f"steps{n}")
    results = Evaluator(job, out).run({"params": loaded.params, "ema": None}, nnx.State({}), loaded.step, final=True)
    record = {"run": os.path.abspath(args.run), "step": loaded.step, "num_steps": n,
              "sampler": config_lib.make_sample_settings(c).sampler,
              "flow_mode": str(c.eval.flow_mode), "flow_tracks": int(c.eval.flow_tracks), **results}
    records.append(record)
    print(json.dumps({k: v for k, v in record.items() if not k.endswith(("_windows", "window_ids"))}), flush=True)
  if args.json:
    write_json(args.json, {"settings": records})
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
