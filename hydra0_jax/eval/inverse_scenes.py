"""The simulator side of inverse control with the world action model (paper §2.4 "Inverse mode: world
action model"; docs/architecture.md "Inverse control"): paired scenes, the demonstration's desired object
flow, the joint-target executor and the baselines. eval/inverse.py runs the loop.

- **Pairing.** Episode `index` of seed `seed` is one object placement and goal for both embodiments: the
  demonstration (the handheld gripper or the hand, scripted at full skill) and the target robot. Both scenes
  are built by `generate.episode_scene` with the task fixed and the objects placed in the *target robot's*
  workspace (`workspace=`, so it can reach them); the scene's draws (objects, appearance, cameras) and the
  plan's (target object, direction, distance) then follow the same generator sequence, so objects, goal and
  cameras agree (tests/eval/test_inverse.py checks it). Only the embodiment and its start pose differ.
- **Desired object flow.** The demonstration is rendered and tracked like a corpus episode; its tracks of
  category object in the judged camera (the fixed camera that sees the most of the task's target at frame
  0, eval/policy.py's rule) are the condition: no embodiment or scene track.
- **Executor.** `execute` replays per-frame joint (actuator) targets `ctrl[T, nu]` through the corpus'
  physics exactly as `tasks.simulate` applies its own (the command of frame t acts over t -> t+1, 25
  substeps), from the target scene's frame-0 state, and scores the task's own success predicate. Arms only:
  a mocap effector is not driven by actuator targets.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from hydra0_jax.flow.tracks import OBJECT, PADDING

TASKS = ("push", "pick_place")  # rigid tasks whose outcome is object motion (reach moves no object)


@dataclasses.dataclass(frozen=True)
class Pair:
  task: str
  index: int  # the scene: task_number * 10_000 + k (as eval/policy.py numbers rollouts)
  episode_id: str


def plan_pairs(tasks, episodes: int) -> list[Pair]:
  if episodes < 1:
    raise ValueError(f"--episodes: expected >= 1, got {episodes}")
  for task in tasks:
    if task not in TASKS:
      raise ValueError(f"--tasks: expected names from {TASKS}, got {task!r}")
  if not tasks or len(set(tasks)) != len(tasks):
    raise ValueError(f"--tasks: expected distinct task names, got {list(tasks)}")
  return [Pair(task, t * 10_000 + k, f"{task}-e{k:03d}") for t, task in enumerate(tasks) for k in range(episodes)]


def check_embodiments(demo: str, robot: str, tasks) -> None:
  """The demonstrator and the robot can both do the tasks; the robot is driven by actuators alone."""
  from hydra0_jax.data.synth import embodiments as emb_lib

  if demo == robot:
    raise ValueError(f"--demo-embodiment: expected an embodiment other than the robot {robot!r}, got {demo!r}")
  for flag, name in (("--demo-embodiment", demo), ("--robot", robot)):
    emb = emb_lib.get(name)
    missing = [t for t in tasks if t not in emb.tasks]
    if missing:
      raise ValueError(f"{flag}: {name!r} cannot run tasks {missing} (its tasks: {list(emb.tasks)})")
    if len(emb.effectors) != 1:
      raise ValueError(f"{flag}: expected a single-effector embodiment (the pairing draws one start pose), got "
                       f"{name!r} with {len(emb.effectors)}")
  if any(e.mocap_body for e in emb_lib.get(robot).effectors):
    raise ValueError(f"--robot: expected an actuated arm (joint targets drive it), got {robot!r}, a mocap effector")


def workspace_of(robot: str):
  from hydra0_jax.data.synth import embodiments as emb_lib

  return emb_lib.get(robot).workspace


# -------------------------------------------------------------------------------------------- scenes


@dataclasses.dataclass
class Start:
  """The target robot's scene at frame 0: model, data, controller, the scripted plan (task, target, goal)
  and the object specs."""
  model: object
  data: object
  controller: object
  plan: object
  specs: list
  emb: object
  num_frames: int


def target_start(preset, seed: int, index: int, task: str, robot: str) -> Start:
  """The first half of `generate.simulate_episode` (scene, start pose, the full-skill plan) for the robot."""
  from hydra0_jax.data.synth import generate
  from hydra0_jax.data.synth import tasks as task_lib

  rng, _, task, emb, specs, model, data = generate.episode_scene(preset, seed, index, embodiment=robot, task=task,
                                                                 workspace=workspace_of(robot))
  controller = task_lib.Controller(model, emb)
  sites = generate.place_effectors(rng, controller, data)
  plan = task_lib.make_plan(task, rng, emb, sites, specs, (preset.num_frames - 1) / generate.FPS, skill=1.0)
  return Start(model=model, data=data, controller=controller, plan=plan, specs=specs, emb=emb,
               num_frames=preset.num_frames)


def simulate(preset, seed: int, index: int, task: str, embodiment: str, robot: str, policy=None):
  """A scripted (or `policy`) episode of `embodiment` in the pairing of `robot`: a `generate.Simulated`."""
  from hydra0_jax.data.synth import generate

  return generate.simulate_episode(preset, seed, index, embodiment=embodiment, task=task, skill=1.0, policy=policy,
                                   workspace=workspace_of(robot))


def execute(start: Start, ctrl) -> dict:
  """Replays joint targets `ctrl[T, >= nu]` (extra padded columns ignored; rows beyond the episode's frames
  ignored, missing ones hold the last) on a copy of the start state; returns {success, qpos [T, nq],
  object_xyz [T, M, 3]} (module docstring)."""
  import mujoco

  from hydra0_jax.data.synth import generate
  from hydra0_jax.data.synth import tasks as task_lib
  from hydra0_jax.flow import kinematic

  model, nu, t = start.model, start.model.nu, start.num_frames
  ctrl = np.asarray(ctrl, np.float64)
  if ctrl.ndim != 2 or ctrl.shape[1] < nu or ctrl.shape[0] < 1:
    raise ValueError(f"ctrl: expected [T, >= nu = {nu}] joint targets, got shape {ctrl.shape}")
  ctrl = ctrl[np.minimum(np.arange(t), ctrl.shape[0] - 1), :nu]
  low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
  limited = model.actuator_ctrllimited.astype(bool)
  data = copy.copy(start.data)  # the whole state (warm start included): a replay of the same commands is exact
  substeps = int(round(1.0 / (generate.FPS * model.opt.timestep)))
  qpos = []
  for k in range(t):
    mujoco.mj_forward(model, data)
    data.ctrl[:] = np.where(limited, np.clip(ctrl[k], low, high), ctrl[k])
    qpos.append(data.qpos.copy())
    if k < t - 1:
      for _ in range(substeps):
        mujoco.mj_step(model, data)
  qpos = np.asarray(qpos)
  xpos, _ = kinematic.body_poses_cpu(model, qpos)
  ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in start.specs]
  object_xyz = xpos[:, ids]
  success = task_lib.evaluate(start.plan, {"ee_pose": None}, object_xyz, start.specs)
  return dict(success=bool(success), qpos=qpos, object_xyz=object_xyz)


# ---------------------------------------------------------------------------------------------- flow


def judged_camera(sim, episode) -> str:
  """The fixed camera whose frame-0 segmentation shows the most pixels of the task's target."""
  import mujoco

  body = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, sim.specs[sim.plan.target].name)
  geoms = np.flatnonzero(np.asarray(sim.model.geom_bodyid) == body)
  seen = {name: int(np.isin(data.segmentation[0], geoms).sum()) for name, data in episode.cameras.items()
          if np.ndim(data.T_CW) == 2}
  if not seen:
    raise ValueError(f"episode {episode.episode_id}: expected a fixed camera, got only {list(episode.cameras)}")
  return max(sorted(seen), key=lambda n: seen[n])


def object_flow(flow, num_tracks: int, rng: np.random.Generator):
  """(tracks [T, n, 2], visible [T, n], category [n]) of `flow`'s object tracks only (a uniform subset of at
  most `num_tracks` of those visible at frame 0, in index order), padded to n = num_tracks."""
  category = np.asarray(flow.category)
  pool = np.flatnonzero((category == OBJECT) & np.asarray(flow.visible)[0])
  if len(pool) > num_tracks:
    pool = np.sort(rng.choice(pool, num_tracks, replace=False))
  t = np.shape(flow.tracks)[0]
  tracks = np.zeros((t, num_tracks, 2), np.float32)
  visible = np.zeros((t, num_tracks), bool)
  out_category = np.full(num_tracks, PADDING, np.int8)
  tracks[:, :len(pool)] = np.asarray(flow.tracks)[:, pool]
  visible[:, :len(pool)] = np.asarray(flow.visible)[:, pool]
  out_category[:len(pool)] = OBJECT
  return tracks, visible, out_category


# ----------------------------------------------------------------------------------------- rendering


def render(model, qpos, camera: str, preset, mocap=None) -> np.ndarray:
  """uint8 [T, H, W, 3] of recorded states `qpos[T, nq]` (mocap: (pos, quat) per frame) in `camera`."""
  import mujoco

  from hydra0_jax.data.synth.render import render_camera

  qpos = np.asarray(qpos)
  if mocap is None and model.nmocap:
    raise ValueError("mocap: the scene has mocap bodies: expected their per-frame (pos, quat), got None")
  renderer = mujoco.Renderer(model, preset.height, preset.width)
  try:
    rgb, _, _ = render_camera(renderer, model, qpos, *(mocap or (None, None)), camera, shadows=preset.shadows)
  finally:
    renderer.close()
  return rgb


def first_frame(start: Start, camera: str, preset) -> np.ndarray:
  """uint8 [H, W, 3]: the robot's scene at frame 0 in `camera`."""
  mocap = (start.data.mocap_pos[None], start.data.mocap_quat[None]) if start.model.nmocap else None
  return render(start.model, start.data.qpos[None], camera, preset, mocap)[0]
