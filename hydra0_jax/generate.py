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
  the flow drawn over it, above the clean one. The command file:

    {"mode": "joint" | "ee_delta", "commands": [[...], ...] ([T, width], or [B, T, width] candidates),
     "site": ..., "gripper": ..., "rotation": false, "closed_loop": true, "damping": 0.05, "substeps": ...}

  as `flow.command.CommandSpec.create` takes them (site / gripper default to the embodiment's first end
  effector); T rows give T + 1 frames, so T must be a multiple of the codec's temporal stride (4). The
  simulation starts at the recorded qpos, servo targets and mocap poses with zero velocities; MJX has no
  cylinder-box contact, so colliding cylinders are simulated as their bounding boxes (`mjx_compatible`).

`--json PATH` also writes the printed summary (the metrics above, or the command route's counts) as JSON.
Every output is written atomically (data/video_io.write_mp4; the JSON through a temporary file and
os.replace). Bad specs raise ValueError naming the field.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hydra0_jax import rollout as rollout_lib  # noqa: E402
from hydra0_jax.data import layout, pipeline, windows  # noqa: E402
from hydra0_jax.files import read_json, write_json  # noqa: E402
from hydra0_jax.data.video_io import write_mp4  # noqa: E402
from hydra0_jax.eval import metrics, panels, tracking  # noqa: E402
from hydra0_jax.flow import draw  # noqa: E402
from hydra0_jax.flow.tracks import EMBODIMENT  # noqa: E402
from hydra0_jax.train import config as config_lib  # noqa: E402
from hydra0_jax.train.evaluate import reference_flow  # noqa: E402
# The recorded-window route and the run loader live in train/inference.py (re-exported for callers).
from hydra0_jax.train.inference import (DEFAULT_TRACKS, EpisodeSpec, Loaded, episode_batch,  # noqa: E402, F401
                                        find_window, forward_episode, load_run, parse_episode_spec,
                                        replicated)

COMMAND_KEYS = ("mode", "commands", "site", "gripper", "rotation", "closed_loop", "damping", "substeps")
SYNTH_GENERATOR = "hydra0_jax.data.synth"


# ----------------------------------------------------------------------------------- commands


@dataclasses.dataclass
class Scene:
  """A built-in corpus episode's scene at the first frame of one window (host-side MuJoCo)."""
  model: object  # mujoco.MjModel
  data: object  # mujoco.MjData at the window's first state, forward-evaluated
  embodiment: object  # data.synth.embodiments.Embodiment
  preset: object  # data.synth.generate.Preset
  camera: str
  width: int
  height: int
  caption: str
  record: dict
  root: str
  shadows: bool  # the generator's shadow setting for this episode


def rebuild_scene(spec: EpisodeSpec) -> Scene:
  """The episode's scene rebuilt from its (seed, index) and put at its window's first recorded state."""
  import mujoco  # noqa: PLC0415

  from hydra0_jax.data.synth import generate as synth  # noqa: PLC0415

  _, record = find_window(spec)
  path = os.path.join(layout.episode_dir(spec.root, spec.episode_id), "episode.json")
  info = layout.read_episode_info(spec.root, spec.episode_id)
  extra = info.get("extra") or {}
  if extra.get("generator") != SYNTH_GENERATOR:
    raise ValueError(f"{path}: extra.generator: expected {SYNTH_GENERATOR!r} (--command rebuilds the built-in "
                     f"corpus' scene from its seed and index), got {extra.get('generator')!r}")
  preset, seed, index = synth.get_preset(extra["preset"]), int(info["seed"]), int(extra["index"])
  want = json.loads(json.dumps(extra.get("objects")))
  # `generate(embodiments=...)` fixes the embodiment without drawing it (and a task may be fixed too):
  # the variant that reproduces the recorded objects is the episode's.
  for fixed in ((None, None), (info["embodiment_id"], None), (None, info["task_id"]),
                (info["embodiment_id"], info["task_id"])):
    _, name, _, emb, specs, model, data = synth.episode_scene(preset, seed, index, embodiment=fixed[0], task=fixed[1])
    if name == info["embodiment_id"] and json.loads(json.dumps([dataclasses.asdict(s) for s in specs])) == want:
      break
  else:
    raise ValueError(f"{path}: scene: expected seed {seed} index {index} to rebuild embodiment "
                     f"{info['embodiment_id']!r} with the recorded objects, got another scene (another "
                     f"generator version?)")
  episode = layout.read_episode(spec.root, spec.episode_id, cameras=[record["camera"]], load_video=False,
                                load_extras=False)
  frame = int(record["source_start"])
  if episode.states.qpos.shape[1] != model.nq:
    raise ValueError(f"{path}: states.qpos: expected nq = {model.nq} of the rebuilt scene, got shape "
                     f"{episode.states.qpos.shape}")
  data.qpos[:], data.qvel[:] = episode.states.qpos[frame], 0.0
  data.ctrl[:] = episode.states.joint_targets[frame]  # the servos hold the recorded targets
  if model.nmocap:
    data.mocap_pos[:], data.mocap_quat[:] = extra["mocap_pos"][frame], extra["mocap_quat"][frame]
  mujoco.mj_forward(model, data)
  return Scene(model=model, data=data, embodiment=emb, preset=preset, camera=record["camera"],
               width=int(record["width"]), height=int(record["height"]), caption=info["caption"], record=record,
               root=spec.root, shadows=bool(extra.get("shadows", preset.shadows)))


def command_episode(root: str) -> EpisodeSpec:
  """The first indexed window of the built-in corpus whose robot is an IK-driven arm (so an end-effector
  command moves it) among rigid objects (MJX simulates no flex cloth), preferring a training embodiment
  and a fixed camera."""
  from hydra0_jax.data.synth import embodiments  # noqa: PLC0415

  def rank(record):
    emb = embodiments.get(record["embodiment_id"]) if record["embodiment_id"] in embodiments.EMBODIMENTS else None
    arm = emb is not None and bool(emb.effectors[0].arm_actuators)
    rigid = emb is not None and record["task_id"] in emb.tasks  # the scripted rigid-object tasks
    return (not arm, not rigid, bool(emb and emb.held_out), record["camera"] == embodiments.WRIST_CAMERA)

  records = windows.read_index(root)
  if not records:
    raise ValueError(f"{root}: windows: expected at least one indexed window, got none")
  best = min(records, key=rank)  # min keeps the index order among equals
  return EpisodeSpec(root, best["episode_id"], best["camera"], best["window_index"])


def example_command(scene: Scene, frames: int = 16, shift=(0.0, 0.08, 0.04)) -> dict:
  """A short command file for the scene's robot: an arm's end effector moves by `shift` metres along a
  smooth (cosine) profile, gripper held; a floating hand or gripper (no IK arm) closes its grip instead."""
  effector = scene.embodiment.effectors[0]
  import mujoco  # noqa: PLC0415

  actuator = lambda name: mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)  # noqa: E731
  if effector.arm_actuators:
    profile = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, frames + 1))
    rows = np.diff(profile)[:, None] * np.asarray(shift, np.float64)[None]
    if len(effector.grip) == 1:
      rows = np.concatenate([rows, np.full((frames, 1), scene.data.ctrl[actuator(effector.grip[0][0])])], axis=1)
    return {"mode": "ee_delta", "commands": np.round(rows, 6).tolist()}
  rows = np.repeat(np.asarray(scene.data.ctrl, np.float64)[None], frames, axis=0)
  for name, _, closed in effector.grip:
    a = actuator(name)
    rows[:, a] = np.linspace(rows[0, a], closed, frames)
  return {"mode": "joint", "commands": np.round(rows, 6).tolist()}


def render_start(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(rgb [H, W, 3] uint8, depth [H, W], geom segmentation [H, W]) at the scene's state, as the generator renders."""
  import mujoco  # noqa: PLC0415

  from hydra0_jax.data.synth import generate as synth  # noqa: PLC0415

  m, d = scene.model, scene.data
  mocap = (d.mocap_pos[None].copy(), d.mocap_quat[None].copy()) if m.nmocap else (None, None)
  renderer = mujoco.Renderer(m, scene.height, scene.width)
  try:
    rgb, depth, seg = synth.render_camera(renderer, m, d.qpos[None].copy(), *mocap, scene.camera,
                                          shadows=scene.shadows)
  finally:
    renderer.close()
  return rgb[0], depth[0], seg[0]


def robot_points(scene: Scene, depth, segmentation, *, num_tracks: int = DEFAULT_TRACKS, seed: int = 0):
  """The robot's visible points at the first frame: the generator's query grid unprojected with the
  render (its ground-truth tracks' construction), embodiment only, at most `num_tracks` (a uniform subset)."""
  from hydra0_jax.flow import egomotion, surface  # noqa: PLC0415

  grid = min(scene.preset.grid, scene.height, scene.width)
  query = egomotion.query_grid(scene.height, scene.width, grid, grid)
  points = surface.points_from_depth(scene.model, scene.data, scene.camera, scene.width, scene.height, query, depth,
                                     segmentation, roots=list(scene.embodiment.roots))
  keep = np.flatnonzero(np.asarray(points.category) == EMBODIMENT)
  if keep.size == 0:
    raise ValueError(f"{scene.record['episode_id']}: camera {scene.camera!r}: expected the robot visible in the "
                     f"first frame (embodiment points), got none")
  if keep.size > num_tracks:
    keep = np.sort(np.random.default_rng(seed).choice(keep, num_tracks, replace=False))
  return jax.tree.map(lambda x: x[keep], points)


def read_command(source, scene: Scene):
  """(CommandSpec, commands [B, T, width] float32) from a command file (or its dict) for the scene's robot."""
  from hydra0_jax.flow import command as command_lib  # noqa: PLC0415

  record, path = (source, "command") if isinstance(source, dict) else (read_json(source), source)
  if not isinstance(record, dict) or "commands" not in record:
    raise ValueError(f"{path}: commands: expected a JSON object with 'commands' ([T, width] rows), got "
                     f"{sorted(record) if isinstance(record, dict) else type(record).__name__}")
  unknown = sorted(set(record) - set(COMMAND_KEYS))
  if unknown:
    raise ValueError(f"{path}: keys: expected only {list(COMMAND_KEYS)}, got unknown {unknown}")
  effector = scene.embodiment.effectors[0]
  gripper = effector.grip[0][0] if len(effector.grip) == 1 else None
  try:
    options = dict(site=record.get("site", effector.site), gripper=record.get("gripper", gripper),
                   rotation=bool(record.get("rotation", False)), closed_loop=bool(record.get("closed_loop", True)),
                   damping=float(record.get("damping", 0.05)), substeps=record.get("substeps"))
    spec = command_lib.CommandSpec.create(scene.model, record.get("mode", "joint"), fps=float(scene.record["fps"]),
                                          **options)
    commands = np.asarray(record["commands"], np.float64)  # ragged or non-numeric rows raise here
    commands = command_lib.check_commands(commands, spec, batched=commands.ndim == 3)
  except (TypeError, ValueError) as err:
    raise ValueError(f"{path}: {err}") from None
  commands = commands if commands.ndim == 3 else commands[None]
  if commands.shape[1] % 4:
    raise ValueError(f"{path}: commands: expected T rows with T a multiple of 4 (the video has T + 1 = "
                     f"1 + 4 (K - 1) frames), got T = {commands.shape[1]}")
  return spec, commands.astype(np.float32)


def _fit_tracks(tracks, visible, size, target):
  """pipeline.fit_resolution's track transform, in jnp (inside the jit): resize-to-cover, centre crop."""
  if target is None or tuple(target) == tuple(size):
    return tracks, visible
  resized, (ox, oy) = pipeline.crop_transform(tuple(size), tuple(target))
  scale = jnp.asarray([resized[0] / size[0], resized[1] / size[1]], jnp.float32)
  tracks = tracks * scale - jnp.asarray([ox, oy], jnp.float32)
  inside = (tracks[..., 0] >= 0) & (tracks[..., 0] < target[0]) & (tracks[..., 1] >= 0) & (tracks[..., 1] < target[1])
  return tracks, visible & inside


def mjx_compatible(model):
  """(a copy of `model` for MJX, names of the geoms changed): every colliding cylinder becomes its bounding
  box, since MJX has no cylinder-box collision (the corpus' cylinders rest on a box table). Rendering
  keeps the original; the robot's flow only changes where it touches such an object."""
  import copy  # noqa: PLC0415

  import mujoco  # noqa: PLC0415

  out, changed = copy.deepcopy(model), []
  for g in range(out.ngeom):
    if out.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER and (out.geom_contype[g] or out.geom_conaffinity[g]):
      radius, half = out.geom_size[g, :2]
      out.geom_type[g] = mujoco.mjtGeom.mjGEOM_BOX
      out.geom_size[g] = (radius, radius, half)
      out.geom_rbound[g] = float(np.sqrt(2 * radius ** 2 + half ** 2))
      changed.append(mujoco.mj_id2name(out, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}")
  return out, changed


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
                num_tracks: int = DEFAULT_TRACKS, first_frame: str = "render", seed: int = 0) -> dict:
  """The command route end to end: {"video" uint8 [B, T+1, H, W, 3], "tracks", "visible", "category",
  "first_frame", "caption", "traces"}."""
  scene = rebuild_scene(spec)
  rgb, depth, seg = render_start(scene)
  points = robot_points(scene, depth, seg, num_tracks=num_tracks, seed=seed)
  command_spec, commands = read_command(command, scene)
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
  parser.add_argument("--json", default=None, help="also write the printed summary (metrics) to this .json")
  args = parser.parse_args(argv)
  try:
    spec = parse_episode_spec(args.episode)
    if not str(args.out).endswith(".mp4"):
      raise ValueError(f"--out: expected a path ending in .mp4, got {args.out!r}")
    _check_json_path(args.json)
    loaded = load_run(args.checkpoint, step=args.step, use_ema=not args.no_ema, devices=args.devices)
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
                           first_frame=args.first_frame, seed=args.seed)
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
