"""The command route's scene (paper §2.1 deployment): a built-in corpus episode's MuJoCo scene, rebuilt.

`rebuild_scene` rebuilds an episode's scene from its (seed, index) at the state of a window's first frame;
`render_start` / `robot_points` give the first frame and the robot's visible surface points there;
`read_command` reads a command file for the scene's robot (flow/command_file.py); `check_command_scene`
names what MJX cannot simulate before anything compiles; `mjx_compatible` swaps the colliding cylinders
MJX has no collision for; `command_episode` / `example_command` pick a window and a command for demos and
tests. `python -m hydra0_jax.generate --command` (generate.py) runs them.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np

from hydra0_jax.data import layout, windows
from hydra0_jax.flow.tracks import EMBODIMENT
from hydra0_jax.train.inference import DEFAULT_TRACKS, EpisodeSpec, find_window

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
  """The first indexed window of the built-in corpus whose robot is an IK-driven arm (mocap-driven
  effectors take end-effector commands too; arms come first) among rigid objects (MJX simulates no flex
  cloth), preferring a training embodiment and a fixed camera."""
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
  """A short command file for the scene's robot: the end effector (an arm's, or a floating gripper's on its
  mocap body) moves by `shift` metres along a smooth (cosine) profile, a single gripper actuator held; a
  robot with neither closes its grip through joint targets instead."""
  effector = scene.embodiment.effectors[0]
  import mujoco  # noqa: PLC0415

  actuator = lambda name: mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)  # noqa: E731
  if effector.arm_actuators or effector.mocap_body:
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

  from hydra0_jax.data.synth.render import render_camera  # noqa: PLC0415

  m, d = scene.model, scene.data
  mocap = (d.mocap_pos[None].copy(), d.mocap_quat[None].copy()) if m.nmocap else (None, None)
  renderer = mujoco.Renderer(m, scene.height, scene.width)
  try:
    rgb, depth, seg = render_camera(renderer, m, d.qpos[None].copy(), *mocap, scene.camera, shadows=scene.shadows)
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
  """(CommandSpec, commands [B, T, width] float32) from a command file (or its dict) for the scene's robot
  (flow/command_file.py; site and gripper default to the embodiment's first end effector)."""
  from hydra0_jax.flow import command_file  # noqa: PLC0415

  effector = scene.embodiment.effectors[0]
  gripper = effector.grip[0][0] if len(effector.grip) == 1 else None
  return command_file.read_command(source, scene.model, fps=float(scene.record["fps"]), site=effector.site,
                                   gripper=gripper)


def check_command_scene(scene: Scene) -> None:
  """Fails up front, before anything compiles, where MJX cannot simulate the episode's scene (its flex
  cloth, say), naming the episode, the feature and the route that works instead."""
  from hydra0_jax.flow import command_spec  # noqa: PLC0415

  problem = command_spec.mjx_unsupported(mjx_compatible(scene.model)[0])
  if problem is not None:
    episode = f"{scene.root}:{scene.record['episode_id']}"
    raise ValueError(f"{episode}: scene: expected a scene MJX can simulate for --command, got {problem}; this "
                     f"episode works on the recorded-flow route (--episode {episode} without --command), and "
                     f"--command works on the corpus' rigid-object episodes")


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
