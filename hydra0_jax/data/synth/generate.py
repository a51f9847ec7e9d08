"""The built-in MuJoCo multi-embodiment corpus: scene assembly, rendering, exact tracks, episodes (paper §3).

One episode = one procedural scene (an embodiment from embodiments.py, a table, 1-3 objects or a rope or a
cloth, randomised lighting, table / floor / sky colours and external look-at cameras) and one scripted task
(tasks.py, deformables.py). Every camera is rendered (render.py) with `mujoco.Renderer` at 16 fps (RGB, z-depth, geom
segmentation). Ground-truth tracks follow the geometry-aware route of §2.1 applied to every body:
query-grid pixels of frame 0 are unprojected with the rendered depth and attached to the body the
segmentation shows (`surface.points_from_depth`; category robot 1, objects 2, scene 0; robot tracks on an
end effector's bodies are flagged `end_effector`, embodiments.end_effector_bodies), then moved by
recorded-state forward kinematics and depth-tested per frame (`kinematic.recorded_flow`, C API, depth
buffer). Cloth pixels show a flex, not a geom: they attach to its triangles instead
(`flex_tracks.flex_points_from_depth`).

Episode i of a run with seed S draws everything from `np.random.default_rng([S, i])`, so it is the same
whatever the worker count or order; `write_episode` is atomic, so a rerun skips finished episodes. Whether
a parallel-gripper episode becomes a rope / cloth episode (`Preset.deformable_share`) comes from
`[S, i, 11]`, so the rigid episodes of a seed are what they were before the deformables came.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import numpy as np

from hydra0_jax.data.synth import deformable_plans, deformables
from hydra0_jax.data.synth import embodiments as emb_lib
from hydra0_jax.data.synth import objects as obj_lib
from hydra0_jax.data.synth import real_robots
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.data.synth.arm import look_at_xyaxes

FPS = 16.0
TIMESTEP = 0.0025  # 25 physics steps per video frame
LICENSE = "CC-BY-4.0 (generated)"
EXTERNAL_CAMERAS = ("ext0", "ext1", "ext2")
CAMERAS = EXTERNAL_CAMERAS + (emb_lib.WRIST_CAMERA,)
POLICY_SALT = 13  # a policy's own generator, [seed, index, POLICY_SALT]: the scene and plan draws are the corpus'


@dataclasses.dataclass(frozen=True)
class Preset:
  name: str
  width: int
  height: int
  num_frames: int
  grid: int  # query grid rows = cols
  external_cameras: int
  shadows: bool = True  # shadow maps cost ~35 ms per RGB frame under CPU (software EGL) rendering
  wrist: bool = True
  lossless: bool = False
  # Share of the episodes of parallel-gripper embodiments that become rope / cloth episodes (drawn from a
  # generator of their own: the other episodes of a seed are unchanged). Deformables are the paper's focus.
  deformable_share: float = 0.5


PRESETS = {
    "tiny": Preset("tiny", 64, 64, 17, 16, 1, shadows=False, deformable_share=0.3),
    "small": Preset("small", 224, 128, 81, 64, 2),
    "paper": Preset("paper", 832, 480, 81, 128, 3),
}


def get_preset(name: str) -> Preset:
  if name not in PRESETS:
    raise ValueError(f"preset: expected one of {list(PRESETS)}, got {name!r}")
  return PRESETS[name]


def episode_id(index: int) -> str:
  return f"ep{index:06d}"


def episode_rng(seed: int, index: int) -> np.random.Generator:
  return np.random.default_rng([int(seed), int(index)])


# ------------------------------------------------------------------------------------------ scene


def _colour(rng, low, high) -> str:
  return " ".join(f"{v:.3f}" for v in rng.uniform(low, high, 3))


def random_cameras(rng: np.random.Generator, count: int, centre=(0.42, 0.0, 0.05)) -> str:
  """`count` fixed look-at cameras on random positions around the table (front half, so robots that
  stand at x = 0 face them), looking at a jittered workspace centre."""
  cams = []
  for k in range(count):
    azimuth = rng.uniform(-1.3, 1.3) + (0.0 if k % 2 == 0 else rng.choice([-0.4, 0.4]))
    distance, height = rng.uniform(0.75, 1.15), rng.uniform(0.4, 0.85)
    target = np.asarray(centre) + rng.uniform(-0.05, 0.05, 3)
    eye = target + np.array([distance * np.cos(azimuth), distance * np.sin(azimuth), height])
    fovy = rng.uniform(42, 58)
    cams.append(f'<camera name="{EXTERNAL_CAMERAS[k]}" pos="{eye[0]:.4f} {eye[1]:.4f} {eye[2]:.4f}" '
                f'xyaxes="{look_at_xyaxes(eye, target)}" fovy="{fovy:.2f}"/>')
  return "".join(cams)


def scene_xml(emb: emb_lib.Embodiment, specs: Sequence[obj_lib.ObjectSpec], rng: np.random.Generator,
              external_cameras: int, *, offsize: int = 1024) -> str:
  """The whole scene: embodiment + table + objects + lights + cameras, with randomised appearance."""
  obj_assets, obj_bodies = obj_lib.objects_xml(list(specs))
  # A rope is ~16 capsules: coarser primitive tessellation halves their cost under CPU (software) rendering.
  tessellation = ' numslices="16" numstacks="8"' if any(s.kind == "rope" for s in specs) else ""
  key = rng.uniform([-0.6, -0.8, 1.6], [1.2, 0.8, 2.4])
  fill = rng.uniform([-0.8, -1.0, 1.0], [0.8, 1.0, 1.8])
  return f"""<mujoco model="synth_{emb.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <visual><global offwidth="{offsize}" offheight="{offsize}"/><quality shadowsize="1024"{tessellation}/>
    <headlight ambient="{_colour(rng, 0.05, 0.25)}" diffuse="{_colour(rng, 0.2, 0.5)}"/></visual>
  <default>{emb.defaults}</default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="{_colour(rng, 0.3, 0.9)}" rgb2="{_colour(rng, 0.0, 0.3)}" width="64" height="64"/>
    <texture name="table_tex" type="2d" builtin="checker" rgb1="{_colour(rng, 0.3, 0.8)}" rgb2="{_colour(rng, 0.3, 0.8)}" width="128" height="128"/>
    <material name="table_mat" texture="table_tex" texrepeat="{rng.integers(2, 8)} {rng.integers(2, 8)}"/>
    <material name="floor_mat" rgba="{_colour(rng, 0.1, 0.6)} 1"/>
    {emb.assets}{obj_assets}
  </asset>
  <worldbody>
    <light name="key" pos="{key[0]:.3f} {key[1]:.3f} {key[2]:.3f}" dir="{-key[0] + 0.4:.3f} {-key[1]:.3f} {-key[2]:.3f}" diffuse="{_colour(rng, 0.5, 0.9)}"/>
    <light name="fill" pos="{fill[0]:.3f} {fill[1]:.3f} {fill[2]:.3f}" dir="{-fill[0] + 0.4:.3f} {-fill[1]:.3f} {-fill[2]:.3f}" diffuse="{_colour(rng, 0.1, 0.4)}"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor_mat"/>
    <geom name="table" type="box" size="0.8 0.7 0.02" pos="0.35 0 -0.02" material="table_mat" contype="1" conaffinity="3"/>
    {random_cameras(rng, external_cameras)}
    {emb.body}{obj_bodies}
  </worldbody>
  <equality>{emb.equality}</equality>
  <actuator>{emb.actuators}</actuator>
</mujoco>
"""


def build(emb: emb_lib.Embodiment, specs, rng, external_cameras: int):
  """(model, data at the embodiment's home pose, forward-evaluated)."""
  import mujoco

  xml = scene_xml(emb, specs, rng, external_cameras)  # MJCF robots (real_robots.py) attach to its spec
  model = emb.compile_scene(xml) if emb.compile_scene else mujoco.MjModel.from_xml_string(xml)
  data = mujoco.MjData(model)
  for joint, value in emb.home_qpos:
    data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)]] = value
  for body, pos, quat, joint in emb.mocap_home:
    mocap = model.body_mocapid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)]
    data.mocap_pos[mocap], data.mocap_quat[mocap] = pos, quat
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)]
    data.qpos[adr:adr + 7] = (*pos, *quat)
  for a in range(model.nu):  # servos start on their joints' home values
    if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
      data.ctrl[a] = data.qpos[model.jnt_qposadr[model.actuator_trnid[a, 0]]]
  mujoco.mj_forward(model, data)
  return model, data


# ---------------------------------------------------------------------------------------- episodes


def choose(rng: np.random.Generator, embodiment: str | None, task: str | None) -> tuple[str, str]:
  """The episode's embodiment (uniform over all, the held-out one included) and task."""
  name = embodiment or str(rng.choice(list(emb_lib.EMBODIMENTS)))
  emb = emb_lib.get(name)
  return name, task or str(rng.choice(list(emb.tasks)))


def episode_scene(preset: Preset | str, seed: int, index: int, *, embodiment: str | None = None,
                  task: str | None = None, workspace=None):
  """The scene of episode `index`: (rng after the scene draws, embodiment name, task, Embodiment,
  object specs, model, data at home). The first draws of the episode's generator; tests rebuild the
  model with it to interpret stored segmentation (geom ids). workspace: ((x0, x1), (y0, y1)) the objects
  are placed in (None: the embodiment's). With the embodiment and task given, the same (seed, index,
  workspace) gives every single-effector embodiment the same objects, appearance and cameras (the
  inverse-control pairing, eval/inverse_scenes.py)."""
  preset = get_preset(preset) if isinstance(preset, str) else preset
  rng = episode_rng(seed, index)
  name, drawn = choose(rng, embodiment, task)
  emb = emb_lib.get(name)
  # Whether a rope / cloth replaces the drawn task comes from a generator of its own, so the other
  # episodes keep every draw (objects, scene, plan) and so their content for a given seed.
  deformable = deformables.draw_task(seed, index, emb, preset.deformable_share) if emb.deformables else None
  task = task or deformable or drawn
  if task in deformables.TASKS:
    if not deformables.supports(emb):
      raise ValueError(f"task: {task!r} needs parallel grippers; embodiment {name!r} has none")
    specs = deformables.random_deformable(rng, task, emb.workspace if workspace is None else workspace)
  else:
    specs = obj_lib.random_objects(rng, int(rng.integers(1, 4)), emb.workspace if workspace is None else workspace)
  model, data = build(emb, specs, rng, preset.external_cameras)
  return rng, name, task, emb, specs, model, data


def place_effectors(rng: np.random.Generator, controller: task_lib.Controller, data) -> np.ndarray:
  """Randomised frame-0 pose: each effector near its home xy, at a random height above the objects.
  Returns the sites' positions [E, 3] reached."""
  sites = np.array([data.site_xpos[e["site"]] for e in controller.effectors])
  start = sites + rng.uniform(-0.04, 0.04, sites.shape)
  start[:, 2] = rng.uniform(0.12, 0.22, len(sites))
  controller.place_start(data, start)
  return np.array([data.site_xpos[e["site"]] for e in controller.effectors])


@dataclasses.dataclass
class Simulated:
  """One simulated (not yet rendered) episode: the scene, the executed plan and its recorded states;
  xpos / xmat [T, nbody, 3(, 3)] the recorded body poses."""

  preset: Preset
  seed: int
  index: int
  name: str  # embodiment
  task: str
  emb: emb_lib.Embodiment
  specs: list
  model: object  # mujoco.MjModel
  plan: task_lib.Plan
  result: dict
  xpos: np.ndarray
  xmat: np.ndarray
  success: bool


def simulate_episode(preset: Preset | str, seed: int, index: int, *, embodiment: str | None = None,
                     task: str | None = None, skill: float | None = None, policy=None, workspace=None) -> Simulated:
  """Builds episode `index`'s scene, plans its task and simulates it (no rendering).

  skill: the plan's skill in [0, 1] (1: no waypoint noise); None draws it (the corpus). policy: None (the
  scripted plan), or a callable `policy(plan, context) -> plan-like` (eval/policies.py) that returns what
  the robot executes instead, anything with the plan's fields and `at(time) -> (position, grip)`; context
  is a dict (rng of its own, embodiment, start sites, objects, duration, fps, frames). The success
  predicate judges the executed episode against the scripted plan's task and goal. workspace: where the
  objects are placed (`episode_scene`)."""
  import mujoco

  from hydra0_jax.flow import kinematic

  preset = get_preset(preset) if isinstance(preset, str) else preset
  rng, name, task, emb, specs, model, data = episode_scene(preset, seed, index, embodiment=embodiment, task=task,
                                                          workspace=workspace)
  controller = task_lib.Controller(model, emb)
  sites = place_effectors(rng, controller, data)
  duration = (preset.num_frames - 1) / FPS
  deformable = task in deformables.TASKS
  if deformable:
    reach = deformable_plans.fingertip_reach(model, data, controller)
    plan = deformable_plans.make_plan(task, rng, emb, sites, specs, duration, reach, skill=skill)
  else:
    plan = task_lib.make_plan(task, rng, emb, sites, specs, duration, skill=skill)
  if policy is not None:
    context = dict(rng=np.random.default_rng([int(seed), int(index), POLICY_SALT]), embodiment=emb,
                   sites=sites, objects=specs, duration=duration, fps=FPS, frames=preset.num_frames)
    plan = policy(plan, context)
  result = task_lib.simulate(model, data, controller, plan, sites, preset.num_frames, FPS)
  xpos, xmat = kinematic.body_poses_cpu(model, result["qpos"], result["mocap_pos"], result["mocap_quat"])
  if deformable:
    success = deformable_plans.evaluate(model, plan, specs, xpos, xmat)
  else:
    object_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in specs]
    success = task_lib.evaluate(plan, result, xpos[:, object_ids], specs)
  return Simulated(preset=preset, seed=int(seed), index=int(index), name=name, task=task, emb=emb, specs=specs,
                   model=model, plan=plan, result=result, xpos=xpos, xmat=xmat,
                   success=bool(success))


def make_episode(preset: Preset | str, seed: int, index: int, *, embodiment: str | None = None,
                 task: str | None = None, shadows: bool | None = None, skill: float | None = None, policy=None,
                 wrist: bool | None = None):
  """Simulates, renders and tracks episode `index` of seed `seed`; returns a `layout.Episode`.
  shadows, wrist: None takes the preset's (render.render_episode); skill, policy: as for `simulate_episode`."""
  from hydra0_jax.data.synth.render import render_episode  # noqa: PLC0415 (render.py imports this module)

  sim = simulate_episode(preset, seed, index, embodiment=embodiment, task=task, skill=skill, policy=policy)
  return render_episode(sim, shadows=shadows, wrist=wrist)


# -------------------------------------------------------------------------------------- the corpus


def split_of(seed: int, index: int, embodiment: str) -> str:
  """Held-out embodiments go to test; the rest 80/10/10 train/val/test by a hash of (seed, index)."""
  if emb_lib.get(embodiment).held_out:
    return "test"
  u = np.random.default_rng([int(seed), int(index), 7]).uniform()
  return "train" if u < 0.8 else ("val" if u < 0.9 else "test")


def manifest_for(preset: Preset, seed: int, plan: dict[int, str]):
  from hydra0_jax.data import layout

  embodiments = {}
  names = list(emb_lib.EMBODIMENTS) + sorted(set(plan.values()) - set(emb_lib.EMBODIMENTS))
  for name in names:
    emb = emb_lib.get(name)
    embodiments[name] = ("held_out: " if emb.held_out else "") + emb.description
  splits = {s: [] for s in layout.SPLITS}
  for index, name in sorted(plan.items()):
    splits[split_of(seed, index, name)].append(episode_id(index))
  held = [n for n in names if emb_lib.get(n).held_out]
  return layout.Manifest(
      name=f"hydra0_synth_{preset.name}", fps=FPS, resolution=(preset.width, preset.height),
      embodiments=embodiments, cameras=CAMERAS, splits=splits, license=LICENSE,
      description=(f"Built-in MuJoCo multi-embodiment corpus, preset {preset.name}, seed {seed}. "
                   f"held_out embodiments (zero-shot tests only): {', '.join(held)}."))


def _work(args) -> str:
  root, preset, seed, index, embodiment, task, shadows, wrist = args
  from hydra0_jax.data import layout

  episode = make_episode(preset, seed, index, embodiment=embodiment, task=task, shadows=shadows, wrist=wrist)
  layout.write_episode(root, episode, lossless=get_preset(preset).lossless)
  return episode_id(index)


def _init_worker(user_mjcfs: dict | None = None):
  real_robots.register_all(user_mjcfs or {})  # user MJCFs registered in the parent process
  os.environ.setdefault("MUJOCO_GL", "egl")
  os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
  os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _init_pool_worker(user_mjcfs: dict | None = None):
  """The initializer of a spawned worker process (here, `eval.policy`, `eval.inverse`): it simulates and renders
  on the CPU whatever the parent runs on. A parent holding a GPU must not have every worker open the card: a
  spawned worker has imported jax (to unpickle this function) before this runs, and jax read JAX_PLATFORMS at
  that import, so the platform is set in jax's config as well (no backend is initialised yet)."""
  os.environ["JAX_PLATFORMS"] = "cpu"
  import jax  # noqa: PLC0415

  jax.config.update("jax_platforms", "cpu")
  _init_worker(user_mjcfs)


def generate(root, preset: str, episodes: int, *, seed: int = 0, workers: int = 1,
             embodiments: Sequence[str] | None = None, task: str | None = None, shadows: bool | None = None,
             wrist: bool | None = None, progress: bool = True) -> list[str]:
  """Writes episodes 0..episodes-1 under `root` (skipping finished ones) and the manifest; returns the
  ids written by this call. `embodiments` restricts the mix (episode i then uses embodiments[i % len])."""
  from hydra0_jax.data import layout

  preset_obj = get_preset(preset)
  if episodes < 0 or workers < 1:
    raise ValueError(f"episodes/workers: expected episodes >= 0 and workers >= 1, got {episodes} and {workers}")
  for name in embodiments or ():
    emb_lib.get(name)
  if task in deformables.TASKS and not embodiments:  # rope / cloth tasks cycle over the parallel grippers
    embodiments = [n for n in emb_lib.EMBODIMENTS if deformables.supports(emb_lib.get(n))]
  fixed = {i: (embodiments[i % len(embodiments)] if embodiments else None) for i in range(episodes)}
  # The embodiment of every episode is known up front (its first draw), so the manifest's splits are too.
  plan = {i: fixed[i] or choose(episode_rng(seed, i), None, None)[0] for i in range(episodes)}
  layout.write_manifest(root, manifest_for(preset_obj, seed, plan))
  done = set(layout.list_episodes(root))
  todo = [(os.fspath(root), preset, seed, i, fixed[i], task, shadows, wrist) for i in range(episodes)
          if episode_id(i) not in done]
  written = []
  from tqdm import tqdm

  bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"synth {preset}", unit="ep", disable=not progress)
  if workers == 1:
    _init_worker()
    for args in todo:
      written.append(_work(args))
      bar.update(1)
  else:
    import multiprocessing

    # spawn, not fork: each worker gets a fresh EGL context and no inherited JAX threads.
    used_user_mjcfs = {n: a for n, a in real_robots.registered().items() if n in (embodiments or ())}
    with multiprocessing.get_context("spawn").Pool(workers, initializer=_init_pool_worker,
                                                   initargs=(used_user_mjcfs,)) as pool:
      for done_id in pool.imap_unordered(_work, todo):
        written.append(done_id)
        bar.update(1)
  bar.close()
  return sorted(written)
