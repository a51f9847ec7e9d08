"""`python -m hydra0_jax.eval.inverse`: inverse control in the loop with the world action model (paper §2.4
"Inverse mode: world action model", §4 "Flow-Conditioned World Action Model"; docs/architecture.md
"Inverse control").

  python -m hydra0_jax.eval.inverse --checkpoint RUN --out DIR [--tasks push,pick_place] [--episodes 20]
      [--demo-embodiment handheld] [--robot arm7] [--seed 2000003] [--batch 4] [--num-steps N] [--step N]
      [--num-tracks 128] [--workers N] [--devices N] [--no-video] [--no-progress]

Per task and episode k (scene index task_number * 10_000 + k of `--seed`, which must not be the training
corpus' seed):

1. a **demonstration** by another embodiment (the handheld gripper or the hand, the scripted planner at full
   skill) is simulated, rendered and tracked; its object tracks in the judged camera are the **desired object
   flow** (eval/inverse_scenes.py: the pairing, the camera, the object-only subset);
2. the **target robot's** scene (the same objects, goal and cameras) is rendered at frame 0 in that camera;
   the WAM (a `--config.stage=wam` run) encodes it, generates the window's latents under the object flow
   alone with the run's sampler (causal chunk by chunk for a causal run), and `train.wam.predict` reads the
   robot's per-frame joint targets off the generated latents; batched over episodes (`--batch`);
3. the predicted joint targets are **executed** in MuJoCo (the corpus' controller and physics) and the task's
   own success predicate scores the result;
4. baselines on the same scenes: the robot's scripted expert (full skill) and the random walk of
   eval/policies.py.

Outputs in DIR: episodes/<id>.json per episode (atomic; a rerun skips finished episodes), inverse.jsonl (one
line per episode), inverse.json (per task and method: successes, trials, rate with Wilson and Jeffreys 95%
intervals), inverse.md (the table), and panels/<id>.mp4 (demonstration | desired object flow over the
robot's first frame | generated robot video | executed result).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402

from hydra0_jax.eval import inverse_scenes as scenes  # noqa: E402
from hydra0_jax.eval import policy_stats as stats  # noqa: E402
from hydra0_jax.files import read_json, split_csv, write_json, write_text  # noqa: E402

DEFAULT_SEED = 2_000_003
METHODS = ("wam", "expert", "random")
FLOW_SALT = 17  # the object-track subset's generator: [seed, index, FLOW_SALT]
EPISODES, PANELS = "episodes", "panels"


# ---------------------------------------------------------------------------------------------- the WAM


def inverse_rollout(model, codec, settings, params, first_frame, tracks_px, visible, category, context, key):
  """(actions [B, T, A], states [B, T, S], video [B, T, H, W, 3] in [-1, 1]) of the WAM: the first frame
  `[B, H, W, 3]` uint8 encoded alone, latents generated under the object tracks of `tracks_px [B, T, N, 2]` /
  `visible [B, T, N]` / `category [B, N]` (other categories dropped), the heads read off the generated latents
  (train/wam.py `predict`, block-causal with the sampler's chunk and cap for a causal run)."""
  import jax
  import jax.numpy as jnp

  from hydra0_jax import rollout as rollout_lib
  from hydra0_jax.flow import motion
  from hydra0_jax.flow.tracks import to_normalized
  from hydra0_jax.models import codec as codec_lib
  from hydra0_jax.train import wam

  frame = jnp.asarray(first_frame).astype(jnp.float32) / 127.5 - 1.0
  visible = motion.only_category(visible, category)
  num_frames = 1 + (tracks_px.shape[1] - 1) // codec.temporal_stride
  height, width = frame.shape[1:3]
  first_latent = codec.encode(frame[:, None])[:, 0]
  pristine = codec_lib.pristine(codec, frame, num_frames) if model.condition == "i2v" else None
  cond = rollout_lib.latent_condition(model, first_latent, tracks_px, visible, width=width, height=height,
                                      num_frames=num_frames, pristine=pristine)
  latents = rollout_lib.sample_latents(model, settings, params, first_latent, cond, context, key,
                                       num_frames=num_frames)
  tracks_norm = to_normalized(jnp.asarray(tracks_px, jnp.float32), int(width), int(height))
  pooled = jax.vmap(lambda x, v: motion.pool_to_latent(x, v, codec.temporal_stride))(tracks_norm, visible)
  batch = dict(latent_tracks=pooled[0], latent_visible=pooled[1], category=category)
  if pristine is not None:
    batch["pristine"] = pristine
  pred = wam.predict(model, params, latents, context, batch, chunk_frames=settings.chunk_frames,
                     max_frames=settings.max_frames)
  video = jnp.clip(rollout_lib.decode(model, codec, latents, frame, first_latent), -1.0, 1.0)
  return pred["actions"], pred["states"], video


def make_inverse(model, codec, settings):
  """`jax.jit` of `inverse_rollout` with the static configuration bound (the codec a pytree argument)."""
  import functools

  import jax

  jitted = jax.jit(lambda codec_, *args: inverse_rollout(model, codec_, settings, *args))
  return functools.partial(jitted, codec)


def check_run(loaded, seed: int) -> None:
  c = loaded.config
  if loaded.job.model.heads is None:
    raise ValueError(f"{c.workdir}: stage: expected a world action model run (--config.stage=wam, heads), got "
                     f"stage {c.stage!r} without heads")
  if str(c.wam.action) != "joint_targets":
    raise ValueError(f"{c.workdir}: wam.action: expected 'joint_targets' (what the controller executes), got "
                     f"{c.wam.action!r}")
  from hydra0_jax.data.synth import generate

  if float(c.data.fps) != generate.FPS:
    raise ValueError(f"{c.workdir}: data.fps: expected the corpus' {generate.FPS} (the episodes are simulated at "
                     f"it), got {c.data.fps}")
  if str(c.data.generate_preset) and int(c.seed) == int(seed):
    raise ValueError(f"--seed: expected a seed other than the run's corpus seed {int(c.seed)} (the scenes would "
                     f"be training scenes), got {seed}")


# ---------------------------------------------------------------------------------------------- episodes


def prepare(pair: scenes.Pair, *, preset, seed: int, demo: str, robot: str, num_tracks: int, size) -> dict:
  """The simulator's part of one episode: the demonstration, its object flow, the robot's start and first
  frame (fitted to the model's `size` (W, H)), and the two baselines."""
  from hydra0_jax.data import pipeline
  from hydra0_jax.data.synth.render import render_episode
  from hydra0_jax.eval import policies

  demo_sim = scenes.simulate(preset, seed, pair.index, pair.task, demo, robot)
  episode = render_episode(demo_sim)
  camera = scenes.judged_camera(demo_sim, episode)
  data = episode.cameras[camera]
  tracks, visible, category = scenes.object_flow(data.flow, num_tracks,
                                                 np.random.default_rng([int(seed), pair.index, FLOW_SALT]))
  start = scenes.target_start(preset, seed, pair.index, pair.task, robot)
  frame0 = scenes.first_frame(start, camera, preset)
  stored = (preset.width, preset.height)
  demo_video = data.video
  if tuple(size) != stored:
    demo_video, tracks, visible = pipeline.fit_resolution(demo_video, tracks, visible, stored, tuple(size))
    frame0 = fit_video(frame0[None], stored, size)[0]
  expert = scenes.simulate(preset, seed, pair.index, pair.task, robot, robot)
  random = scenes.simulate(preset, seed, pair.index, pair.task, robot, robot, policy=policies.get("random"))
  return dict(pair=pair, camera=camera, demo_success=bool(demo_sim.success), demo_video=demo_video, tracks=tracks,
              visible=visible, category=category, start=start, frame0=frame0, caption=start.plan.caption,
              expert_success=bool(expert.success), expert_ctrl=expert.result["ctrl"],
              random_success=bool(random.success))


def _prepare_work(args) -> dict:
  pair, options = args
  return prepare(pair, **options)


def fit_video(video, stored, size) -> np.ndarray:
  """uint8 [T, H, W, 3] resized and centre-cropped from `stored` (w, h) to the model's `size` (W, H), as the
  training pipeline fits its windows (data/pipeline.py `fit_resolution`)."""
  from hydra0_jax.data import pipeline

  if tuple(size) == tuple(stored):
    return video
  t = np.shape(video)[0]
  return pipeline.fit_resolution(video, np.zeros((t, 0, 2), np.float32), np.zeros((t, 0), bool), tuple(stored),
                                 tuple(size))[0]


def _goal_error(start, object_xyz, frame: int = -1) -> float:
  """The task object's xy distance to its goal at `frame` of `object_xyz [T, M, 3]` (m)."""
  return float(np.linalg.norm(object_xyz[frame, start.plan.target, :2] - np.asarray(start.plan.goal)[:2]))


def _travel(start, object_xyz) -> float:
  """How far the task object ended from where it started, in xy (m): 0 when the robot never moved it."""
  return float(np.linalg.norm(object_xyz[-1, start.plan.target, :2] - object_xyz[0, start.plan.target, :2]))


def finish(prep: dict, actions, generated, *, preset, size, step: int, folder: str, write_video: bool) -> dict:
  """Executes one episode's predicted actions, scores it with its baselines, writes its record (and panel)."""
  from hydra0_jax.data.video_io import write_mp4
  from hydra0_jax.eval import panels
  from hydra0_jax.flow.draw import draw_tracks, label

  pair, start = prep["pair"], prep["start"]
  nu = start.model.nu
  executed = scenes.execute(start, actions)
  expert_ctrl = prep["expert_ctrl"]
  record = dict(episode_id=pair.episode_id, task=pair.task, index=pair.index, camera=prep["camera"],
                caption=prep["caption"], demo_success=prep["demo_success"], wam=executed["success"],
                expert=prep["expert_success"], random=prep["random_success"],
                wam_goal_error_m=_goal_error(start, executed["object_xyz"]),
                start_goal_error_m=_goal_error(start, executed["object_xyz"], 0),
                wam_object_travel_m=_travel(start, executed["object_xyz"]),
                wam_ctrl_rmse_vs_expert=float(np.sqrt(np.mean(np.square(actions[:len(expert_ctrl), :nu]
                                                                         - expert_ctrl)))),
                object_tracks=int((prep["category"] >= 0).sum()), step=int(step))
  if write_video:
    stored = (preset.width, preset.height)
    result = scenes.render(start.model, executed["qpos"], prep["camera"], preset)
    result = fit_video(result, stored, size)
    t = result.shape[0]
    flow = draw_tracks(np.ascontiguousarray(np.broadcast_to(prep["frame0"], result.shape)), prep["tracks"][:t],
                       prep["visible"][:t], prep["category"])
    columns = [label(prep["demo_video"][:t], "demonstration"), label(flow, "object flow"),
               label(panels.to_uint8(generated[:t]), "generated"),
               label(result, f"executed: {'success' if record['wam'] else 'failure'}")]
    write_mp4(os.path.join(folder, PANELS, f"{pair.episode_id}.mp4"), panels.grid(columns, gap=2), 16.0)
  write_json(os.path.join(folder, EPISODES, f"{pair.episode_id}.json"), record)
  return record


def run(loaded, pairs, out: str, *, seed: int, demo: str, robot: str, batch: int = 4, num_steps: int | None = None,
        num_tracks: int | None = None, progress: bool = True, write_video: bool = True, key_seed: int = 0,
        workers: int = 1) -> list:
  """Every episode of `pairs` not yet recorded in OUT/episodes, in batches of `batch`; returns all records.
  workers > 1 simulates and renders the episodes (`prepare`) in that many spawned processes, in order, while
  the accelerator works on the previous batch."""
  import jax
  from tqdm import tqdm

  from hydra0_jax.data.synth import generate
  from hydra0_jax.train import config as config_lib
  from hydra0_jax.train import inference

  if batch < 1 or workers < 1:
    raise ValueError(f"--batch / --workers: expected >= 1, got {batch} / {workers}")
  c, job = loaded.config, loaded.job
  preset = dataclasses.replace(generate.get_preset(str(c.data.generate_preset) or "small"),
                               num_frames=int(c.data.window))
  size = tuple(c.data.resolution) or (preset.width, preset.height)
  num_tracks = int(num_tracks or min(inference.DEFAULT_TRACKS, int(c.data.max_tracks)))
  for sub in (EPISODES, PANELS):
    os.makedirs(os.path.join(out, sub), exist_ok=True)
  done = {p.episode_id: read_json(path) for p in pairs
          if os.path.exists(path := os.path.join(out, EPISODES, f"{p.episode_id}.json"))}
  todo = [p for p in pairs if p.episode_id not in done]
  settings = config_lib.make_sample_settings(c, **({"num_steps": int(num_steps)} if num_steps else {}))
  fn = make_inverse(job.model, job.codec, settings)
  key = jax.random.key(key_seed)
  bar = tqdm(total=len(pairs), initial=len(done), desc="inverse control", unit="ep", disable=not progress)
  options = dict(preset=preset, seed=seed, demo=demo, robot=robot, num_tracks=num_tracks, size=size)
  with contextlib.ExitStack() as stack:
    if workers > 1:
      import multiprocessing

      pool = stack.enter_context(multiprocessing.get_context("spawn").Pool(workers, initializer=generate._init_pool_worker))
      prepared = pool.imap(_prepare_work, [(p, options) for p in todo])  # in order, ahead of the consumer
    else:
      prepared = map(_prepare_work, [(p, options) for p in todo])
    _batches(loaded, fn, key, prepared, len(todo), done, batch=batch, preset=preset, size=size, out=out,
             write_video=write_video, bar=bar)
  bar.close()
  return [done[p.episode_id] for p in pairs]


def _batches(loaded, fn, key, prepared, count: int, done: dict, *, batch, preset, size, out, write_video, bar):
  import itertools

  import jax

  from hydra0_jax.train import inference

  job = loaded.job
  for _ in range(0, count, batch):
    group = list(itertools.islice(prepared, batch))
    padded = group + [group[-1]] * (batch - len(group))  # one compiled shape; the padding is dropped
    inputs = dict(first_frame=np.stack([g["frame0"] for g in padded]), tracks=np.stack([g["tracks"] for g in padded]),
                  visible=np.stack([g["visible"] for g in padded]), category=np.stack([g["category"] for g in padded]),
                  context=job.text_encoder.encode([g["caption"] for g in padded]))
    inputs = inference.replicated(job.mesh, inputs)
    actions, _, video = jax.device_get(fn(loaded.params, inputs["first_frame"], inputs["tracks"], inputs["visible"],
                                          inputs["category"], inputs["context"],
                                          jax.random.fold_in(key, group[0]["pair"].index)))
    for k, prep in enumerate(group):
      done[prep["pair"].episode_id] = finish(prep, np.asarray(actions[k], np.float64), np.asarray(video[k]),
                                             preset=preset, size=size, step=loaded.step, folder=out,
                                             write_video=write_video)
      bar.update(1)


# ---------------------------------------------------------------------------------------------- report


def summarise(records, tasks) -> dict:
  """{"rows": [{task, method, successes, trials, rate, wilson, jeffreys}]}: every task and "all", every method
and the demonstrations' own success (method "demo_success")."""
  rows = []
  for task in list(tasks) + ["all"]:
    mine = [r for r in records if task in ("all", r["task"])]
    for method in METHODS + ("demo_success",):  # the demonstrator's own success: how good the desired flow is
      s, n = sum(bool(r[method]) for r in mine), len(mine)
      rows.append(dict(task=task, method=method, successes=s, trials=n, rate=s / n if n else None,
                       wilson=list(stats.wilson_interval(s, n)), jeffreys=list(stats.beta_interval(s, n))))
  return {"rows": rows}


def markdown(report: dict) -> str:
  lines = [f"# Inverse control: {report['demo_embodiment']} demonstrations -> {report['robot']} "
           f"(WAM step {report['step']})", "",
           "| task | method | success | rate | Wilson 95% |", "|---|---|---|---|---|"]
  for r in report["summary"]["rows"]:
    rate = "-" if r["rate"] is None else f"{100 * r['rate']:.0f}%"
    lines.append(f"| {r['task']} | {r['method']} | {r['successes']}/{r['trials']} | {rate} | "
                 f"[{100 * r['wilson'][0]:.0f}, {100 * r['wilson'][1]:.0f}]% |")
  return "\n".join(lines) + "\n"


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.eval.inverse", description=__doc__.split("\n\n")[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--checkpoint", required=True, help="a WAM run's workdir or its shipped weights folder")
  parser.add_argument("--out", required=True)
  parser.add_argument("--step", type=int, default=None)
  parser.add_argument("--tasks", default=",".join(scenes.TASKS))
  parser.add_argument("--episodes", type=int, default=20, help="episodes per task")
  parser.add_argument("--demo-embodiment", default="handheld", help="the demonstrator (handheld, hand)")
  parser.add_argument("--robot", default="arm7", help="the target robot (an actuated arm)")
  parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="scene seed (not the training corpus')")
  parser.add_argument("--batch", type=int, default=4)
  parser.add_argument("--num-steps", type=int, default=None)
  parser.add_argument("--num-tracks", type=int, default=None, help="object tracks of the condition (default 128)")
  parser.add_argument("--workers", type=int, default=1, help="processes that simulate and render the episodes")
  parser.add_argument("--no-ema", action="store_true")
  parser.add_argument("--devices", type=int, default=None)
  parser.add_argument("--no-video", action="store_true", help="skip the per-episode panels")
  parser.add_argument("--no-progress", action="store_true")
  args = parser.parse_args(argv)

  from hydra0_jax.train import inference

  tasks = split_csv(args.tasks)
  pairs = scenes.plan_pairs(tasks, args.episodes)
  scenes.check_embodiments(args.demo_embodiment, args.robot, tasks)
  loaded = inference.load_run(args.checkpoint, step=args.step, use_ema=not args.no_ema, devices=args.devices)
  check_run(loaded, args.seed)
  out = os.path.abspath(args.out)
  records = run(loaded, pairs, out, seed=args.seed, demo=args.demo_embodiment, robot=args.robot, batch=args.batch,
                num_steps=args.num_steps, num_tracks=args.num_tracks, progress=not args.no_progress,
                write_video=not args.no_video, workers=args.workers)
  report = dict(checkpoint=os.path.abspath(args.checkpoint), step=int(loaded.step), seed=int(args.seed), tasks=tasks,
                episodes_per_task=int(args.episodes), demo_embodiment=args.demo_embodiment, robot=args.robot,
                summary=summarise(records, tasks))
  write_text(os.path.join(out, "inverse.jsonl"), "".join(json.dumps(r) + "\n" for r in records))
  write_json(os.path.join(out, "inverse.json"), report)
  write_text(os.path.join(out, "inverse.md"), markdown(report))
  print(json.dumps({f"{r['task']}/{r['method']}": r["rate"] for r in report["summary"]["rows"]}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
