"""`python -m hydra0_jax.eval.policy`: open-loop policy evaluation in the world model (paper §2.4 "Forward
mode", app. "Open-loop policy evaluation"; docs/architecture.md "Open-loop policy evaluation").

  python -m hydra0_jax.eval.policy --out DIR [--checkpoint RUN] [--policies expert,noisy,...]
      [--tasks push,pick_place,drag_rope] [--rollouts 10] [--embodiments arm7] [--preset small]
      [--seed 1000003] [--camera auto|all|NAME] [--batch 4] [--num-steps N] [--step N] [--workers 2] [--devices N]

The protocol of the paper (RoboLab: 5 policies x 6 tasks x 10 rollouts; Pearson, Spearman and MAE of the
replayed against the reference success rates across policy-task pairs):

1. **Rollouts.** Each policy (eval/policies.py) runs each task `--rollouts` times in MuJoCo on scenes of
   seed `--seed`, which must not be the training corpus' seed (the run's `seed` when it generated the
   built-in corpus): rollout k of a task is the same scene for every policy. Each rollout is rendered and
   tracked like a corpus episode (data/synth/generate.py) and written atomically to DIR/episodes (a
   corpus: manifest, episodes; resumable, finished rollouts are kept). Its reference success is the
   task's predicate on the simulator state; its judge spec (eval/judge.py) what an evaluator knows
   before the rollout, per fixed camera.
2. **The judge's own accuracy**: the judge on every rollout's recorded (ground-truth) video, against the
   reference. This is the ceiling of the agreement the world model can reach, reported first.
3. **Generation** (with `--checkpoint`): the run (or a shipped weights folder) predicts each rollout's
   video from its true first frame, its caption and the robot's action flow from the achieved states
   (embodiment tracks only, as train/inference.py's `episode_batch`: the deployment route), in batches of
   `--batch` through the run's sampler (bidirectional, causal or the distilled student, with the run's
   evaluation steps unless `--num-steps`); the judge decides success from the generated video alone.
   Per rollout DIR/generated/<id>.json (and .mp4): a rerun skips rollouts already judged.
4. **Report**: DIR/policy_eval.json (per policy-task pair the reference and generated successes with
   Wilson and Jeffreys 95% intervals; Pearson, Spearman, MAE in percentage points over the pairs; the
   policies' ranking by each and Kendall's tau-b; the judge's accuracy and confusion on ground truth and
   the same agreement for it; undecided counts; `object_travel`: how far the judge saw the task object
   move in the generated videos against their ground truth, medians and correlation, which tells a world
   model that draws the robot's motion but not its consequences; the median PSNR of the generated videos
   and of the first frame held still over the same windows), DIR/rollouts.jsonl (one line per
   rollout) and the scatter plot DIR/policy_eval.png. Without --checkpoint steps 1, 2 and the judge's
   part of 4 run.

The camera judged per rollout (`--camera auto`) is the fixed camera that sees the most of the task's
target at frame 0; the world model generates that camera's stream. `--camera all` generates and judges every
fixed camera's stream and combines their verdicts (`combine`: success when any decided camera reads it); on
the recorded rollouts of docs/results.md (2026-12-25) it lifts the judge's accuracy on ground truth from
0.77 to 0.83 and cuts its MAE from 17 to 11 points, for as many generated videos as there are cameras.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

from hydra0_jax.data import layout  # noqa: E402
from hydra0_jax.files import read_json, split_csv, write_json, write_text  # noqa: E402
from hydra0_jax.eval import judge as judge_lib  # noqa: E402
from hydra0_jax.eval import policies as policy_lib  # noqa: E402
from hydra0_jax.eval import policy_stats as stats  # noqa: E402

DEFAULT_SEED = 1_000_003
EPISODES = "episodes"
GENERATED = "generated"
SPEC_KEY = "policy_eval"


@dataclasses.dataclass(frozen=True)
class Rollout:
  policy: str
  task: str
  index: int  # the scene (rollout k of the task: the same scene for every policy)
  embodiment: str
  episode_id: str


def _slug(text: str) -> str:
  return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_.-") or "x"


def plan_rollouts(policies: Sequence[str], tasks: Sequence[str], rollouts: int, embodiments: Sequence[str]
                  ) -> list[Rollout]:
  """Every (policy, task, k); scene index task_number * 10_000 + k, embodiment embodiments[k % len]."""
  from hydra0_jax.data.synth import embodiments as emb_lib

  if rollouts < 1:
    raise ValueError(f"--rollouts: expected >= 1, got {rollouts}")
  if not policies or not tasks or not embodiments:
    raise ValueError(f"--policies / --tasks / --embodiments: expected non-empty lists, got {list(policies)}, "
                     f"{list(tasks)}, {list(embodiments)}")
  for task in tasks:
    if task not in judge_lib.JUDGED_TASKS:
      raise ValueError(f"--tasks: expected names from {judge_lib.JUDGED_TASKS}, got {task!r}")
  for name in embodiments:
    emb = emb_lib.get(name)
    missing = [t for t in tasks if t not in emb.tasks and not (t.endswith("rope") and emb.deformables)]
    if missing:
      raise ValueError(f"--embodiments: {name!r} cannot run tasks {missing} (its tasks: {list(emb.tasks)})")
  names = [policy_lib.get(p).name for p in policies]
  if len(set(names)) != len(names):
    raise ValueError(f"--policies: expected distinct policies, got {list(policies)}")
  out = []
  for p, policy in enumerate(names):
    for t, task in enumerate(tasks):
      for k in range(rollouts):
        out.append(Rollout(policy=policy, task=task, index=t * 10_000 + k, embodiment=embodiments[k % len(embodiments)],
                           episode_id=f"p{p}-{_slug(policy)}-{task}-r{k:03d}"))
  return out


def record_rollout(rollout: Rollout, *, preset, seed: int, shadows: bool | None = None):
  """Simulates, renders and tracks one rollout: a `layout.Episode` whose extra[SPEC_KEY] holds the policy,
  task, reference success and the judge spec of every fixed camera."""
  from hydra0_jax.data.synth.render import render_episode

  policy = policy_lib.get(rollout.policy)
  sim = policy_lib.rollout(policy, rollout.task, preset=preset, seed=seed, index=rollout.index,
                           embodiment=rollout.embodiment)
  episode = render_episode(sim, shadows=shadows)
  specs = {}
  for name, data in episode.cameras.items():
    if np.ndim(data.T_CW) != 2:
      continue  # the wrist camera moves: the judge uses fixed cameras
    specs[name] = judge_lib.make_spec(sim, name, data.depth[0], data.segmentation[0], data.K, data.T_CW).to_json()
  if not specs:
    raise ValueError(f"rollout {rollout.episode_id}: expected a fixed camera for the judge, got only "
                     f"{list(episode.cameras)}")
  best = max(specs, key=lambda n: len(specs[n]["query_uv"]))
  episode = dataclasses.replace(episode, episode_id=rollout.episode_id)
  episode.extra[SPEC_KEY] = dict(policy=rollout.policy, task=rollout.task, rollout=int(rollout.index),
                                 embodiment=rollout.embodiment, reference_success=bool(sim.success),
                                 best_camera=best, judge=specs)
  return episode


def _record_work(args) -> str:
  root, rollout, preset, seed, shadows = args
  from hydra0_jax.data.synth import generate

  preset_obj = generate.get_preset(preset) if isinstance(preset, str) else preset
  layout.write_episode(root, record_rollout(rollout, preset=preset_obj, seed=seed, shadows=shadows),
                       lossless=preset_obj.lossless)
  return rollout.episode_id


def record(root: str, rollouts: Sequence[Rollout], *, preset, seed: int, shadows: bool | None = None,
           workers: int = 1, progress: bool = True) -> list[str]:
  """Writes every rollout not yet in ROOT/episodes and the corpus manifest; returns the ids written."""
  from tqdm import tqdm

  from hydra0_jax.data.synth import embodiments as emb_lib
  from hydra0_jax.data.synth import generate

  preset_obj = generate.get_preset(preset) if isinstance(preset, str) else preset
  names = sorted({r.embodiment for r in rollouts})
  manifest = layout.Manifest(
      name=f"hydra0_policy_eval_{preset_obj.name}", fps=generate.FPS, resolution=(preset_obj.width, preset_obj.height),
      embodiments={n: emb_lib.get(n).description for n in names}, cameras=generate.CAMERAS,
      splits={s: ([r.episode_id for r in rollouts] if s == "test" else []) for s in layout.SPLITS},
      license=generate.LICENSE, description=f"Open-loop policy-evaluation rollouts, seed {seed} (eval/policy.py).")
  layout.write_manifest(root, manifest)
  done = set(layout.list_episodes(root))
  todo = [(root, r, preset_obj, int(seed), shadows) for r in rollouts if r.episode_id not in done]
  bar = tqdm(total=len(rollouts), initial=len(rollouts) - len(todo), desc="policy rollouts", unit="ep",
             disable=not progress)
  written = []
  if workers <= 1:
    generate._init_worker()
    for args in todo:
      written.append(_record_work(args))
      bar.update(1)
  else:
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(workers, initializer=generate._init_pool_worker) as pool:
      for done_id in pool.imap_unordered(_record_work, todo):
        written.append(done_id)
        bar.update(1)
  bar.close()
  return sorted(written)


def rollout_info(root: str, episode_id: str) -> dict:
  """The rollout's extra[SPEC_KEY] (policy, task, reference success, judge specs), checked."""
  info = layout.read_episode_info(root, episode_id)
  record = (info.get("extra") or {}).get(SPEC_KEY)
  if not isinstance(record, dict) or "judge" not in record:
    raise ValueError(f"{layout.episode_dir(root, episode_id)}: extra.{SPEC_KEY}: expected the policy-evaluation "
                     f"record that eval/policy.py writes, got {type(record).__name__}")
  return record


def judge_camera(record: dict, camera: str) -> str:
  if camera == "auto":
    return record["best_camera"]
  if camera not in record["judge"]:
    raise ValueError(f"--camera: expected 'auto', 'all' or one of {sorted(record['judge'])}, got {camera!r}")
  return camera


def judge_cameras(record: dict, camera: str) -> list[str]:
  """The cameras judged for `--camera`: 'auto' the one that sees most of the target, 'all' every fixed one."""
  return sorted(record["judge"]) if camera == "all" else [judge_camera(record, camera)]


def combine(verdicts) -> bool | None:
  """One verdict from several cameras' (`--camera all`): success when any decided camera reads it, failure
  when every decided one reads failure, undecided when none decided. The judge's errors on ground truth are
  mostly misses (the object lost behind the arm, a thin rope tracked short), so a view that sees the object
  reach its goal outweighs one that does not (docs/results.md, 2026-12-25)."""
  decided = [v for v in verdicts if v is not None]
  return any(decided) if decided else None


def judge_ground_truth(root: str, rollouts: Sequence[Rollout], *, camera: str = "auto") -> list[dict]:
  """The judge on every rollout's recorded video: [{episode_id, policy, task, camera, reference, judged,
  travel_truth}] (travel_truth: `judge.travel`, m, the object's motion the judge read)."""
  out = []
  for r in rollouts:
    record = rollout_info(root, r.episode_id)
    cams = judge_cameras(record, camera)
    episode = layout.read_episode(root, r.episode_id, cameras=cams, load_extras=False)
    verdicts = {}
    for cam in cams:
      spec = judge_lib.JudgeSpec.from_json(record["judge"][cam], where=f"{r.episode_id}: judge[{cam}]")
      verdicts[cam] = judge_lib.judge_video(spec, episode.cameras[cam].video)
    row = dict(episode_id=r.episode_id, policy=r.policy, task=r.task, camera=cams[0] if len(cams) == 1 else "all",
               reference=bool(record["reference_success"]), judged=combine(v.success for v in verdicts.values()),
               travel_truth=judge_lib.travel(verdicts[cams[0]]))
    if len(cams) > 1:
      row["cameras"] = {cam: v.success for cam, v in verdicts.items()}
    out.append(row)
  return out


def _combined_record(parts: list[dict]) -> dict:
  """The rollout's record from its cameras' records (one camera: that record)."""
  if len(parts) == 1:
    return parts[0]
  # The travel is the first camera's, as the ground truth's `travel_truth` (judge_ground_truth).
  return dict(episode_id=parts[0]["episode_id"], policy=parts[0]["policy"], task=parts[0]["task"], camera="all",
              reference=parts[0]["reference"], generated=combine(p["generated"] for p in parts),
              cameras={p["camera"]: p["generated"] for p in parts}, travel_generated=parts[0].get("travel_generated"),
              psnr=float(np.mean([p["psnr"] for p in parts])),
              psnr_still=float(np.mean([p["psnr_still"] for p in parts])), step=parts[0]["step"])


# ------------------------------------------------------------------------------------------ generation


def _check_seed(loaded, seed: int) -> None:
  c = loaded.config
  if str(c.data.generate_preset) and int(c.seed) == int(seed):
    raise ValueError(f"--seed: expected a seed other than the run's corpus seed {int(c.seed)} (its built-in "
                     f"corpus was generated with it: the rollouts would replay training scenes), got {seed}")


def generate_rollouts(root: str, out: str, loaded, rollouts: Sequence[Rollout], *, camera: str = "auto",
                      batch: int = 4, num_steps: int | None = None, seed: int = 0, progress: bool = True,
                      write_video: bool = True) -> list[dict]:
  """Generates and judges every rollout not yet judged in OUT/generated; returns one record per rollout
  ({episode_id, policy, task, camera, reference, generated, psnr})."""
  import jax
  from tqdm import tqdm

  from hydra0_jax import rollout as rollout_lib
  from hydra0_jax.data import pipeline, windows
  from hydra0_jax.data.video_io import write_mp4
  from hydra0_jax.eval import metrics
  from hydra0_jax.flow import sampling
  from hydra0_jax.train import config as config_lib
  from hydra0_jax.train import inference

  if batch < 1:
    raise ValueError(f"--batch: expected >= 1, got {batch}")
  c, job = loaded.config, loaded.job
  folder = os.path.join(out, GENERATED)
  os.makedirs(folder, exist_ok=True)
  records = windows.build_index(root, window=int(c.data.window), fps=float(c.data.fps), filters=(),
                                index="policy_eval_index")
  where = {}
  for line, rec in enumerate(records):
    if rec["window_index"] == 0:
      where[(rec["episode_id"], rec["camera"])] = (line, rec)
  # One record per (rollout, camera): <id>.json with one camera judged, <id>.<camera>.json with several (the
  # rollout's record then combines them).
  todo, parts, cameras = [], {}, {}
  for r in rollouts:
    info = rollout_info(root, r.episode_id)
    cams = cameras[r.episode_id] = judge_cameras(info, camera)
    for cam in cams:
      path = os.path.join(folder, f"{r.episode_id}.json" if len(cams) == 1 else f"{r.episode_id}.{cam}.json")
      if os.path.exists(path):
        parts[(r.episode_id, cam)] = read_json(path)
        continue
      if (r.episode_id, cam) not in where:
        raise ValueError(f"{root}: rollout {r.episode_id} camera {cam}: expected a {c.data.window}-frame window "
                         f"(the run's data.window), got none: the rollouts are shorter than the model's window")
      todo.append((r, cam, info, *where[(r.episode_id, cam)]))
  settings = config_lib.make_sample_settings(c, **({"num_steps": int(num_steps)} if num_steps else {}))
  pcfg = config_lib.make_pipeline_config(c, job.codec, job.model, batch_size=1, shuffle=False)
  pcfg = dataclasses.replace(pcfg, codec=None, include_video=True, sampling=sampling.single_mode(
      "embodiment", inference.DEFAULT_TRACKS))
  dataset = pipeline.DatasetSpec(root=root, split=None, keep_only=False, index="policy_eval_index")
  name = os.path.basename(os.path.normpath(root))
  fn = rollout_lib.make_rollout(job.model, job.codec, settings)
  key = jax.random.key(seed)
  total = sum(len(v) for v in cameras.values())
  bar = tqdm(total=total, initial=total - len(todo), desc="generate + judge", unit="video", disable=not progress)
  for start in range(0, len(todo), batch):
    group = todo[start:start + batch]
    samples = [pipeline.load_sample(dataset, name, 0, line, rec, 0, pcfg) for _, _, _, line, rec in group]
    samples += [samples[-1]] * (batch - len(samples))  # one compiled shape; the padding is dropped
    collated = pipeline.collate(samples, pcfg)
    inputs = dict(first_frame=collated["video"][:, 0], tracks_px=collated["tracks"], visible=collated["visible"],
                  context=job.text_encoder.encode([str(s) for s in collated["caption"]]),
                  actions=collated.get("actions"))
    inputs = inference.replicated(job.mesh, {k: v for k, v in inputs.items() if v is not None})
    video = fn(loaded.params, key=jax.random.fold_in(key, start), **inputs)
    generated = np.asarray(jax.device_get(rollout_lib.to_uint8(video)))
    truth = np.asarray(collated["video"], np.uint8)
    for k, (r, cam, info, _, _) in enumerate(group):
      spec = judge_lib.JudgeSpec.from_json(info["judge"][cam], where=f"{r.episode_id}: judge[{cam}]")
      spec = dataclasses.replace(spec, ee=spec.ee[:generated.shape[1]])
      verdict = judge_lib.judge_video(spec, generated[k])
      still = np.broadcast_to(truth[k:k + 1, :1], truth[k:k + 1, 1:].shape)  # the first frame held
      record = dict(episode_id=r.episode_id, policy=r.policy, task=r.task, camera=cam,
                    reference=bool(info["reference_success"]), generated=verdict.success,
                    travel_generated=judge_lib.travel(verdict),
                    psnr=float(metrics.psnr(generated[k:k + 1, 1:], truth[k:k + 1, 1:], data_range=255.0).mean[0]),
                    psnr_still=float(metrics.psnr(still, truth[k:k + 1, 1:], data_range=255.0).mean[0]),
                    step=int(loaded.step))
      stem = r.episode_id if len(cameras[r.episode_id]) == 1 else f"{r.episode_id}.{cam}"
      if write_video:
        write_mp4(os.path.join(folder, f"{stem}.mp4"), np.concatenate([generated[k], truth[k]], axis=2),
                  float(c.data.fps))
      write_json(os.path.join(folder, f"{stem}.json"), record)
      parts[(r.episode_id, cam)] = record
      bar.update(1)
  bar.close()
  return [_combined_record([parts[(r.episode_id, cam)] for cam in cameras[r.episode_id]]) for r in rollouts]


# -------------------------------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.eval.policy", description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--out", required=True, help="output folder (episodes/, generated/, the report)")
  parser.add_argument("--checkpoint", default=None, help="a training run's workdir or a shipped weights folder")
  parser.add_argument("--step", type=int, default=None)
  parser.add_argument("--policies", default=",".join(policy_lib.DEFAULT_POLICIES),
                      help="comma-separated NAME or NAME:KEY=VALUE (eval/policies.py)")
  parser.add_argument("--tasks", default=",".join(policy_lib.EVAL_TASKS))
  parser.add_argument("--rollouts", type=int, default=10)
  parser.add_argument("--embodiments", default="arm7")
  parser.add_argument("--preset", default=None,
                      help="corpus preset of the rollouts (default: the run's data.generate_preset, else 'small')")
  parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene seed (not the training corpus')")
  parser.add_argument("--camera", default="auto", help="the judged camera: auto (the one that sees most of the "
                                                        "target), all (every fixed camera, verdicts combined) or a name")
  parser.add_argument("--batch", type=int, default=4)
  parser.add_argument("--num-steps", type=int, default=None)
  parser.add_argument("--workers", type=int, default=1)
  parser.add_argument("--no-ema", action="store_true")
  parser.add_argument("--devices", type=int, default=None, help="local devices to use (default: all)")
  parser.add_argument("--no-video", action="store_true", help="skip the per-rollout generated / truth mp4")
  parser.add_argument("--no-progress", action="store_true")
  args = parser.parse_args(argv)

  from hydra0_jax.data.synth import generate

  out = os.path.abspath(args.out)
  root = os.path.join(out, EPISODES)
  os.makedirs(root, exist_ok=True)
  loaded = None
  preset = args.preset
  if args.checkpoint:
    from hydra0_jax.train import inference

    loaded = inference.load_run(args.checkpoint, step=args.step, use_ema=not args.no_ema, devices=args.devices)
    _check_seed(loaded, args.seed)
    preset = preset or str(loaded.config.data.generate_preset) or "small"
    window = int(loaded.config.data.window)
  preset_obj = generate.get_preset(preset or "small")
  if loaded is not None:  # each rollout is one window of the model (its reference outcome is the window's)
    preset_obj = dataclasses.replace(preset_obj, num_frames=window)
  rollouts = plan_rollouts(split_csv(args.policies), split_csv(args.tasks), args.rollouts, split_csv(args.embodiments))
  record(root, rollouts, preset=preset_obj, seed=args.seed, workers=args.workers, progress=not args.no_progress)

  truth = judge_ground_truth(root, rollouts, camera=args.camera)
  report = dict(seed=int(args.seed), preset=preset_obj.name, policies=split_csv(args.policies), tasks=split_csv(args.tasks),
                rollouts_per_pair=int(args.rollouts), embodiments=split_csv(args.embodiments), camera=args.camera,
                judge_on_ground_truth=stats.summarise(truth, "judged"))
  rows = [dict(**t) for t in truth]
  if loaded is not None:
    generated = generate_rollouts(root, out, loaded, rollouts, camera=args.camera, batch=args.batch,
                                  num_steps=args.num_steps, progress=not args.no_progress,
                                  write_video=not args.no_video)
    for row, gen in zip(rows, generated):
      row.update(generated=gen["generated"], psnr=gen["psnr"], psnr_still=gen.get("psnr_still"),
                 travel_generated=gen.get("travel_generated"))
      if "cameras" in gen:
        row["cameras_generated"] = gen["cameras"]
    still = [r["psnr_still"] for r in rows if r["psnr_still"] is not None]
    report.update(checkpoint=os.path.abspath(args.checkpoint), step=int(loaded.step),
                  world_model=stats.summarise(rows, "generated"), object_travel=stats.travel_summary(rows),
                  median_psnr=float(np.median([r["psnr"] for r in rows])),
                  median_psnr_still=float(np.median(still)) if still else None)
    stats.scatter_plot(os.path.join(out, "policy_eval.png"), report["world_model"]["pairs"],
                       title=f"open-loop policy evaluation ({os.path.basename(os.path.normpath(args.checkpoint))})")
  stats.scatter_plot(os.path.join(out, "judge_on_ground_truth.png"), report["judge_on_ground_truth"]["pairs"],
                     title="the judge on ground-truth video", ylabel="judged success rate on ground truth (%)")
  write_text(os.path.join(out, "rollouts.jsonl"), "".join(json.dumps(r) + "\n" for r in rows))
  write_json(os.path.join(out, "policy_eval.json"), report)
  brief = {k: report[k]["agreement"] | {"accuracy": report[k]["accuracy"]}
           for k in ("judge_on_ground_truth", "world_model") if k in report}
  if "object_travel" in report:
    brief.update({k: report[k] for k in ("object_travel", "median_psnr", "median_psnr_still")})
  print(json.dumps(brief))
  return 0


if __name__ == "__main__":
  sys.exit(main())
