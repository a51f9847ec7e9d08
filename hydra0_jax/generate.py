"""`python -m hydra0_jax.generate`: forward-mode prediction from a trained checkpoint (paper §2.2, §2.1 deployment).

  python -m hydra0_jax.generate --checkpoint WORKDIR [--step N] --out OUT.mp4 [--num-steps 50] [--seed 0]
      [--guidance 0] --episode ROOT:EPISODE_ID[:CAMERA[:WINDOW]] [--command FILE.json] [--num-tracks 128]
      [--first-frame render|video] [--no-ema] [--devices N] [--json PATH]

Two routes, both through `rollout.rollout` (first frame + action flow + caption -> video):

- `--episode` alone: a recorded window of a corpus (`data/windows.py` index; camera and window default
  to the episode's first), conditioned as at deployment on the robot's own action flow (embodiment
  tracks only, up to `--num-tracks`, the most training drew) or, for the native-action baseline, on the
  recorded actions. Writes the paper's panel (action-flow overlay / generated / ground truth) and prints
  PSNR / SSIM of frames 1.. against the ground truth (eval/metrics.py; `train/inference.forward_episode`)
  with their still-frame references (`psnr_still`, `ssim_still`: the first frame held), and the paper's
  gripper / object EPE and the whole robot's (§4 "Metrics"; `epe_<pool>` pixels, `epe480_<pool>` at
  480p, pools gripper / robot / object, None when empty) with the tracker's floor (`floor_`) and the
  static video (`static_`) as references, as train/evaluate.py scores its windows (eval/tracking.py
  `window_epe`; a corpus without end-effector flags has no gripper pool).
- `--command FILE.json` with `--episode` naming the scene: the built-in corpus' scene is rebuilt from the
  episode's (seed, index) (data/synth/generate.py `episode_scene`) at the state of the window's first
  frame; the first frame is rendered there (or taken from the video, `--first-frame video`); the robot's
  visible points come from the generator's query grid on that render (`surface.points_from_depth`); the
  command runs through the MJX controller and physics into action flow and the rollout predicts the
  video, command -> flow -> video in ONE `jax.jit` (`CommandRollout`). Writes the generated video with
  the flow drawn over it, above the clean one. The command file (flow/command_file.py, README "Forward
  prediction": keys, units, frames, an example):

    {"mode": "joint" | "ee_delta", "commands": [[...], ...] ([T, width], or [B, T, width] candidates),
     "site": ..., "gripper": ..., "rotation": false, "closed_loop": true, "damping": 0.05, "substeps": ...}

  as `flow.command.CommandSpec.create` takes them (site / gripper default to the embodiment's first end
  effector; ee_delta moves an arm through IK and a mocap-welded gripper or hand through its mocap pose);
  T rows give T + 1 frames, so T must be a multiple of the codec's temporal stride (4). The scene and the
  file are checked before the run loads or anything compiles: a scene MJX cannot simulate (flex cloth) is
  refused naming the episode and the feature (`command_scene.check_command_scene`). The simulation starts
  at the recorded qpos, servo targets and mocap poses with zero velocities; MJX has no cylinder-box
  contact, so colliding cylinders are simulated as their bounding boxes (`mjx_compatible`).

`--json PATH` also writes the printed summary (the metrics above, or the command route's counts) as JSON.
Every output is written atomically (data/video_io.write_mp4; the JSON through a temporary file and
os.replace). Bad specs raise ValueError naming the field.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hydra0_jax import rollout as rollout_lib  # noqa: E402
# The scene half of the command route lives in command_scene.py (re-exported for callers and the notebook).
from hydra0_jax.command_scene import (SYNTH_GENERATOR, Scene, check_command_scene, command_episode,  # noqa: E402, F401
                                      example_command, mjx_compatible, read_command, rebuild_scene, render_start,
                                      robot_points)
from hydra0_jax.data import pipeline, windows  # noqa: E402
from hydra0_jax.files import write_json  # noqa: E402
from hydra0_jax.data.video_io import write_mp4  # noqa: E402
from hydra0_jax.eval import metrics, panels, tracking  # noqa: E402
from hydra0_jax.flow import draw  # noqa: E402
from hydra0_jax.flow.command_file import COMMAND_KEYS  # noqa: E402, F401 (the command file's keys)
from hydra0_jax.train import config as config_lib  # noqa: E402
from hydra0_jax.train.evaluate import reference_flow  # noqa: E402
# The recorded-window route and the run loader live in train/inference.py (re-exported for callers).
from hydra0_jax.train.inference import (DEFAULT_TRACKS, EpisodeSpec, Loaded, episode_batch,  # noqa: E402, F401
                                        find_window, forward_episode, load_run, parse_episode_spec,
                                        replicated)


# ----------------------------------------------------------------------------------- commands


def _fit_tracks(tracks, visible, size, target):
  """pipeline.fit_resolution's track transform, in jnp (inside the jit): resize-to-cover, centre crop."""
  if target is None or tuple(target) == tuple(size):
    return tracks, visible
  resized, (ox, oy) = pipeline.crop_transform(tuple(size), tuple(target))
  scale = jnp.asarray([resized[0] / size[0], resized[1] / size[1]], jnp.float32)
  tracks = tracks * scale - jnp.asarray([ox, oy], jnp.float32)
  inside = (tracks[..., 0] >= 0) & (tracks[..., 0] < target[0]) & (tracks[..., 1] >= 0) & (tracks[..., 1] < target[1])
  return tracks, visible & inside


class CommandRollout:
  """`fn(params, state0, commands[B, T, width], first_frame[1, H, W, 3], context[1, L, D], key) ->
  (video uint8 [B, T+1, H, W, 3], tracks [B, T+1, N, 2], visible [B, T+1, N])`: the command -> MJX ->
  action flow -> rollout path as ONE `jax.jit` (`jitted`); `traces` counts its traces. The B candidates
  share the first frame and the caption."""

  def __init__(self, loaded: Loaded, scene: Scene, points, spec, settings: rollout_lib.SampleSettings):
    from hydra0_jax.flow import command as command_lib  # noqa: PLC0415

    if loaded.job.model.condition == "native_action":
      raise ValueError(f"{loaded.config.workdir}: model.condition: expected an action-flow model for a command "
                       f"(native actions from MJX are not derived here), got 'native_action'; use --episode alone")
    self.loaded, self.spec, self.traces = loaded, spec, 0
    self.category = np.asarray(points.category)
    mjx_model, self.proxies = mjx_compatible(scene.model)
    if self.proxies:  # said once per rollout built (a generate call builds one)
      print(f"note: MJX has no cylinder-box collision: {len(self.proxies)} colliding cylinder geom(s) "
            f"{self.proxies[:6]} are simulated as their bounding boxes; the rendering keeps the cylinders",
            file=sys.stderr)
    try:
      self.command_to_flow = command_lib.make_command_to_flow(mjx_model, points, scene.camera, scene.width,
                                                              scene.height, spec, visibility="ray")
    except NotImplementedError as err:  # a feature of the scene MJX lacks
      raise ValueError(f"{scene.record['episode_id']}: scene: expected a model MJX can simulate, got {err}") from None
    model = loaded.job.model
    size, target = (scene.width, scene.height), tuple(loaded.config.data.resolution) or None
    self.size = tuple(target or size)

    def command_rollout(params, data0, commands, first_frame, context, key, codec):
      self.traces += 1  # runs only while tracing
      tracks, visible, _ = self.command_to_flow.jitted(data0, commands)  # inlined into this jit
      tracks, visible = _fit_tracks(tracks, visible, size, target)
      b = commands.shape[0]
      frames = jnp.broadcast_to(first_frame, (b,) + first_frame.shape[1:])
      context = jnp.broadcast_to(context, (b,) + context.shape[1:])
      video = rollout_lib.rollout(model, codec, settings, params, frames, tracks, visible, context, key)
      return rollout_lib.to_uint8(video), tracks, visible

    self.jitted = jax.jit(command_rollout)

  def __call__(self, params, state0, commands, first_frame, context, key):
    from hydra0_jax.flow import command as command_lib  # noqa: PLC0415

    commands = command_lib.check_commands(commands, self.spec, batched=True)
    data0 = self.command_to_flow.initial_data(state0)
    args = replicated(self.loaded.job.mesh, (data0, jnp.asarray(commands, jnp.float32), jnp.asarray(first_frame),
                                              jnp.asarray(context, jnp.float32)))
    return self.jitted(params, *args, key, self.loaded.job.codec)  # the codec (a pytree) is an argument


def first_frame_of(scene: Scene, rgb: np.ndarray, loaded: Loaded, source: str = "render") -> np.ndarray:
  """The rollout's first frame [1, H, W, 3] uint8: the render or the episode video's window frame 0,
  fitted to the model resolution like the training windows."""
  target = tuple(loaded.config.data.resolution) or None
  if source not in ("render", "video"):
    raise ValueError(f"first_frame: expected 'render' or 'video', got {source!r}")
  frame = rgb
  if source == "video":  # the window as the index cut it (resampled like the training windows)
    frame = windows.load_window(scene.root, scene.record, load_extras=False).cameras[scene.camera].video[0]
  size = (scene.width, scene.height)
  if target is not None and tuple(target) != size:
    frame = pipeline.fit_resolution(frame[None], np.zeros((1, 0, 2)), np.zeros((1, 0), bool), size, tuple(target))[0][0]
  return np.asarray(frame, np.uint8)[None]


def run_command(loaded: Loaded, spec: EpisodeSpec, command, *, settings: rollout_lib.SampleSettings, key,
                num_tracks: int = DEFAULT_TRACKS, first_frame: str = "render", seed: int = 0,
                scene: Scene | None = None) -> dict:
  """The command route end to end: {"video" uint8 [B, T+1, H, W, 3], "tracks", "visible", "category",
  "first_frame", "caption", "traces"}. `scene`: the episode's, when the caller rebuilt (and checked) it."""
  if scene is None:
    scene = rebuild_scene(spec)
    check_command_scene(scene)
  command_spec, commands = read_command(command, scene)
  rgb, depth, seg = render_start(scene)
  points = robot_points(scene, depth, seg, num_tracks=num_tracks, seed=seed)
  fn = CommandRollout(loaded, scene, points, command_spec, settings)
  frame = first_frame_of(scene, rgb, loaded, first_frame)
  context = loaded.job.text_encoder.encode([scene.caption])
  video, tracks, visible = jax.device_get(fn(loaded.params, scene.data, commands, frame, context, key))
  return dict(video=np.asarray(video), tracks=np.asarray(tracks), visible=np.asarray(visible), category=fn.category,
              first_frame=frame[0], caption=scene.caption, record=scene.record, traces=fn.traces)


def command_panel(video, tracks, visible, category) -> np.ndarray:
  """Per candidate the generated video with the flow drawn over it above the clean one; candidates side by side."""
  rows = [np.concatenate([draw.label(draw.draw_tracks(v, x, s, category), "action flow"), draw.label(v, "generated")],
                         axis=1) for v, x, s in zip(video, tracks, visible)]
  return panels.grid(rows, gap=2)


# ----------------------------------------------------------------------------------- scores


def episode_scores(result: dict, root: str) -> dict:
  """The recorded-window route's metrics: PSNR / SSIM (from `forward_episode`), their still-frame
  references, and the EPE of every pool with its floor and static references (`tracking.window_epe` on
  the window's full ground-truth flow, fitted to the generated frames' size as train/evaluate.py does)."""
  generated, gt = result["generated"], result["ground_truth"]
  still = np.broadcast_to(gt[:1], gt[1:].shape)
  scores = {"psnr": result["psnr"], "ssim": result["ssim"],
            "psnr_still": float(metrics.psnr(still, gt[1:], data_range=255.0).mean),
            "ssim_still": float(metrics.ssim(still, gt[1:], data_range=255.0).mean)}
  flow = reference_flow(root, result["record"], (gt.shape[2], gt.shape[1]))
  if flow["end_effector"] is None:
    print(f"python -m hydra0_jax.generate: warning: {root}: tracks.npz has no per-track end_effector flags (a "
          f"corpus written before they were recorded): no gripper EPE, the robot and object EPE only",
          file=sys.stderr)
  scores.update(tracking.window_epe(generated, gt, flow["tracks"], flow["visible"], flow["category"],
                                    end_effector=flow["end_effector"]))
  return scores


def _check_json_path(path: str | None) -> None:
  if path is None:
    return
  folder = os.path.dirname(os.path.abspath(path))
  if not str(path).endswith(".json") or not os.path.isdir(folder):
    raise ValueError(f"--json: expected a path ending in .json in an existing folder, got {path!r}")


# ----------------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.generate", description=__doc__.splitlines()[0])
  parser.add_argument("--checkpoint", required=True, help="a training run's workdir")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
  parser.add_argument("--out", required=True, help="output .mp4")
  parser.add_argument("--episode", required=True, help="ROOT:EPISODE_ID[:CAMERA[:WINDOW]]")
  parser.add_argument("--command", default=None, help="command JSON; the episode then names the scene")
  parser.add_argument("--num-steps", type=int, default=50)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--guidance", type=float, default=0.0)
  parser.add_argument("--num-tracks", type=int, default=DEFAULT_TRACKS)
  parser.add_argument("--first-frame", choices=("render", "video"), default="render")
  parser.add_argument("--no-ema", action="store_true", help="the live weights even when the run kept an EMA")
  parser.add_argument("--devices", type=int, default=None, help="local devices of the mesh (default: all)")
  parser.add_argument("--other-expert", default=None,
                      help="a run that tuned one Wan2.2-A14B expert: the checkpoint of the other one (both experts' "
                           "directory or its own; default: the run's model.pretrained when it holds both)")
  parser.add_argument("--json", default=None, help="also write the printed summary (metrics) to this .json")
  args = parser.parse_args(argv)
  try:
    spec = parse_episode_spec(args.episode)
    if not str(args.out).endswith(".mp4"):
      raise ValueError(f"--out: expected a path ending in .mp4, got {args.out!r}")
    _check_json_path(args.json)
    scene = None
    if args.command is not None:  # the scene and the command file are checked before anything loads or compiles
      scene = rebuild_scene(spec)
      check_command_scene(scene)
      read_command(args.command, scene)
    loaded = load_run(args.checkpoint, step=args.step, use_ema=not args.no_ema, devices=args.devices,
                      other_expert=args.other_expert)
    c = loaded.config
    settings = config_lib.make_sample_settings(c, num_steps=args.num_steps, guidance=float(args.guidance))
    key = jax.random.key(args.seed)
    fps = float(c.data.fps)
    summary = {"checkpoint": c.workdir, "step": loaded.step, "out": os.path.abspath(args.out)}
    if args.command is None:
      result = forward_episode(loaded, spec, settings=settings, key=key, num_tracks=args.num_tracks)
      write_mp4(args.out, panels.panel(result["ground_truth"], result["generated"], result["tracks"], result["visible"],
                                       result["category"], labels=panels.ROW_LABELS), fps)
      summary.update(episode_scores(result, spec.root), frames=int(result["generated"].shape[0]))
    else:
      result = run_command(loaded, spec, args.command, settings=settings, key=key, num_tracks=args.num_tracks,
                           first_frame=args.first_frame, seed=args.seed, scene=scene)
      write_mp4(args.out, command_panel(result["video"], result["tracks"], result["visible"], result["category"]), fps)
      summary.update(candidates=int(result["video"].shape[0]), frames=int(result["video"].shape[1]),
                     tracks=int(result["tracks"].shape[2]))
  except ValueError as err:
    print(f"python -m hydra0_jax.generate: {err}", file=sys.stderr)
    return 2
  summary.update(caption=result["caption"], window=f"{result['record']['episode_id']}/{result['record']['camera']}"
                 f"#{result['record']['window_index']}")
  print(json.dumps(summary, indent=1))
  if args.json is not None:
    write_json(args.json, summary)  # atomic: a temporary file in the same folder, then os.replace
  return 0


if __name__ == "__main__":
  sys.exit(main())
