"""Rendering and tracking of a simulated episode of the built-in corpus (generate.py `simulate_episode` ->
`render_episode` -> a `layout.Episode`; paper §3 and §2.1's geometry-aware route). Every camera is rendered
with `mujoco.Renderer` at 16 fps (RGB, z-depth, geom segmentation: `render_camera`); query-grid pixels of
frame 0 are unprojected with the rendered depth and attached to the body the segmentation shows, cloth
pixels to the flex's triangles, then moved by recorded-state forward kinematics and depth-tested per frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hydra0_jax.data.synth import deformables
from hydra0_jax.data.synth import embodiments as emb_lib
from hydra0_jax.data.synth import flex_tracks
from hydra0_jax.data.synth.generate import EXTERNAL_CAMERAS, FPS, Simulated, episode_id
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT


def render_camera(renderer, model, qpos, mocap_pos, mocap_quat, camera: str, *, shadows: bool = True):
  """(rgb[T, H, W, 3] uint8, depth[T, H, W] float32 m, segmentation[T, H, W] int32 geom ids, -1 none)."""
  import mujoco

  from hydra0_jax.flow.states import iter_states

  cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
  renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
  rgb, depth, seg = [], [], []
  for _, data in iter_states(model, qpos, mocap_pos, mocap_quat):
    renderer.update_scene(data, camera=cid)
    renderer.disable_depth_rendering()
    renderer.disable_segmentation_rendering()
    rgb.append(renderer.render().copy())
    renderer.enable_depth_rendering()
    depth.append(renderer.render().astype(np.float32))
    renderer.disable_depth_rendering()
    renderer.enable_segmentation_rendering()
    raw = renderer.render()
    seg.append(np.where(raw[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), raw[..., 0], -1).astype(np.int32))
    renderer.disable_segmentation_rendering()
  return np.stack(rgb), np.stack(depth), np.stack(seg)


def render_episode(sim: Simulated, *, shadows: bool | None = None, wrist: bool | None = None):
  """Renders and tracks a simulated episode into a `layout.Episode` (every camera of the preset).
  shadows / wrist: None takes the preset's; wrist=False skips the wrist camera (a third of a small
  episode's rendering, for corpora trained on the external cameras only). The simulation and the external
  streams do not depend on either."""
  import mujoco

  from hydra0_jax.data import layout
  from hydra0_jax.flow import camera as camera_lib
  from hydra0_jax.flow import egomotion, kinematic, surface

  preset, model, emb, specs, plan, result = sim.preset, sim.model, sim.emb, sim.specs, sim.plan, sim.result
  xpos, xmat, success, name, task, seed, index = sim.xpos, sim.xmat, sim.success, sim.name, sim.task, sim.seed, sim.index
  shadows = preset.shadows if shadows is None else bool(shadows)
  deformable = task in deformables.TASKS
  mocap = (result["mocap_pos"], result["mocap_quat"]) if model.nmocap else (None, None)
  cameras = list(EXTERNAL_CAMERAS[:preset.external_cameras])
  if (preset.wrist if wrist is None else bool(wrist)) and emb.has_wrist_camera:
    cameras.append(emb_lib.WRIST_CAMERA)
  query = egomotion.query_grid(preset.height, preset.width, preset.grid, preset.grid)
  frame0 = mujoco.MjData(model)
  frame0.qpos[:] = result["qpos"][0]
  if model.nmocap:
    frame0.mocap_pos[:], frame0.mocap_quat[:] = mocap[0][0], mocap[1][0]
  mujoco.mj_forward(model, frame0)
  categories = {s.name: int(OBJECT) for s in specs}
  effector_bodies = emb_lib.end_effector_bodies(model, emb)  # the gripper EPE's bodies (paper §4 "Metrics")
  streams = {}
  renderer = mujoco.Renderer(model, preset.height, preset.width)
  try:
    for cam in cameras:
      rgb, depth, seg = render_camera(renderer, model, result["qpos"], *mocap, cam, shadows=shadows)
      points = surface.points_from_depth(model, frame0, cam, preset.width, preset.height, query, depth[0], seg[0],
                                         roots=list(emb.roots), body_category=categories)
      # Per track: on an end-effector body (flex tracks fill padding slots below: category object, False).
      end_effector = (np.asarray(points.category) == EMBODIMENT) & np.isin(np.asarray(points.body_id),
                                                                            effector_bodies)
      flow = kinematic.recorded_flow(model, result["qpos"], points, cam, preset.width, preset.height,
                                     backend="cpu", depth="render", mocap_pos=mocap[0], mocap_quat=mocap[1],
                                     depth_buffer=depth)
      K = camera_lib.intrinsics_from_mujoco(model, cam, preset.width, preset.height)
      T_CW = camera_lib.extrinsics_sequence(model, cam, result["qpos"], *mocap)
      if model.nflex:
        flex_map = flex_tracks.render_flex_map(renderer, model, frame0, cam)
        flex_points = flex_tracks.flex_points_from_depth(model, frame0, cam, preset.width, preset.height, query,
                                                         depth[0], flex_map)
        flow = flex_tracks.add_flex_tracks(flow, flex_points, xpos, xmat, K, T_CW, depth)
      moving = cam == emb_lib.WRIST_CAMERA
      streams[cam] = layout.CameraData(K=K, T_CW=T_CW if moving else T_CW[0], flow=flow, query_points=query,
                                       video=rgb, query_grid=(preset.grid, preset.grid), depth=depth,
                                       segmentation=seg, end_effector=end_effector)
  finally:
    renderer.close()
  states = layout.States(qpos=result["qpos"], joint_targets=result["ctrl"], ee_pose=result["ee_pose"],
                         gripper=result["gripper"], ee_names=tuple(e.site for e in emb.effectors))
  extra = {"preset": preset.name, "generator": "hydra0_jax.data.synth", "shadows": shadows, "index": int(index),
           "seed_pair": [int(seed), int(index)], "skill": round(plan.skill, 4), "direction": plan.direction,
           "objects": [dataclasses.asdict(s) for s in specs], "target_object": specs[plan.target].name,
           "goal": plan.goal.tolist(), "held_out": emb.held_out,
           "segmentation": "MuJoCo geom ids, -1 background"}
  if deformable:  # the grasped rope point / cloth vertex, and the far end / opposite corner (-1: none)
    extra.update(grasp_point=plan.point, other_point=plan.other,
                 segmentation="MuJoCo geom ids, -1 background or a flex (cloth) surface")
  if model.nmocap:  # mocap poses are not in qpos; kept so the tracks can be recomputed from the states
    extra["mocap_pos"] = np.round(result["mocap_pos"], 6).tolist()
    extra["mocap_quat"] = np.round(result["mocap_quat"], 6).tolist()
  return layout.Episode(episode_id=episode_id(index), embodiment_id=name, task_id=task, caption=plan.caption,
                        fps=FPS, states=states, cameras=streams, success=bool(success), seed=int(seed),
                        extra=extra)
