"""Rope and cloth of the built-in corpus (hydra0_jax.data.synth.deformables): stability under a dragging
gripper, success predicates, tracks against MuJoCo's own poses and the renderer, the generation mix."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from hydra0_jax.data import layout
from hydra0_jax.data.synth import deformable_plans as plans
from hydra0_jax.data.synth import deformables as dfm
from hydra0_jax.data.synth import embodiments as emb_lib
from hydra0_jax.data.synth import flex_tracks
from hydra0_jax.data.synth import generate as gen
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.flow import kinematic
from hydra0_jax.flow.tracks import ActionFlow

GRAVITY = 9.81
# 128 px and a 64 x 64 query grid (the rope is 2 px wide), one external camera plus the wrist camera (it
# moves: per-frame T_CW), 2 s: a longer drag than the 1 s tiny preset, more deformation to follow.
PRESET = dataclasses.replace(gen.get_preset("tiny"), name="test", width=128, height=128, grid=64, num_frames=33)
# The references recompute the points in float64 by another path: the float32 route agrees to < 1e-4 px
# (measured), far inside the ~1 px the corpus needs. Attachment bugs can hide inside 1 px (measured: the
# residual dropped, 0.29 px; the nearest vertex's weights, 0.02 px at the first failing point), hence 0.01.
ATOL_PX = 0.01


def _scene(task, embodiment, seed, index, preset="tiny"):
  rng, _, _, emb, specs, model, data = gen.episode_scene(preset, seed, index, embodiment=embodiment, task=task)
  controller = task_lib.Controller(model, emb)
  sites = gen.place_effectors(rng, controller, data)
  return rng, emb, specs, model, data, controller, sites


def _deformable_dofs_and_bodies(model, spec):
  """The deformable's dofs and bodies: the rope's chain, or the cloth's (static) parent and vertex bodies."""
  from hydra0_jax.flow.surface import body_subtree

  bodies = body_subtree(model, spec.name)
  return np.flatnonzero(np.isin(model.dof_bodyid, bodies)), bodies


@pytest.mark.parametrize("task", ["drag_rope", "drag_cloth"])
def test_deformable_stays_stable_while_a_gripper_drags_it(task, monkeypatch):
  """2 s at the corpus' 2.5 ms step, a noiseless plan: after every physics step the state is finite, no
  deformable body moves faster than 2 m/s, and its energy (kinetic + potential above the start) stays
  below lifting it 20 cm at 1 m/s; and the grasped point really was dragged (contact happened)."""
  rng, emb, specs, model, data, controller, sites = _scene(task, "handheld", 0, 1)
  spec = specs[0]
  plan = plans.make_plan(task, rng, emb, sites, specs, 2.0, plans.fingertip_reach(model, data, controller), skill=1.0)
  dofs, bodies = _deformable_dofs_and_bodies(model, spec)
  mass = model.body_mass[bodies].sum()
  z0 = data.xipos[bodies, 2].copy()
  worst = {"speed": 0.0, "energy": -np.inf}
  step = mujoco.mj_step

  def checked_step(m, d):
    step(m, d)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()
    velocity = np.zeros(6)
    for body in bodies:
      mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, velocity, 0)
      worst["speed"] = max(worst["speed"], float(np.linalg.norm(velocity[3:])))
    qvel = np.zeros(m.nv)
    qvel[dofs] = d.qvel[dofs]
    m_qvel = np.zeros(m.nv)
    mujoco.mj_mulM(m, d, m_qvel, qvel)
    energy = 0.5 * qvel @ m_qvel + GRAVITY * m.body_mass[bodies] @ (d.xipos[bodies, 2] - z0)
    worst["energy"] = max(worst["energy"], float(energy))

  monkeypatch.setattr(task_lib.mujoco, "mj_step", checked_step)
  result = task_lib.simulate(model, data, controller, plan, sites, 33, gen.FPS)
  assert worst["speed"] < 2.0, worst
  assert worst["energy"] < mass * (GRAVITY * 0.2 + 0.5 * 1.0 ** 2), (worst, mass)
  xpos, xmat = kinematic.body_poses_cpu(model, result["qpos"], result["mocap_pos"], result["mocap_quat"])
  if spec.kind == "rope":
    moved = dfm.rope_points(model, spec, xpos, xmat)[:, plan.point]
  else:
    moved = dfm.flex_vertices(model, dfm.flex_id(model, spec), xpos, xmat)[:, plan.point]
  assert np.linalg.norm(moved[-1, :2] - moved[0, :2]) > 0.03


def test_rest_geometry_matches_the_compiled_model():
  """rope_rest_points / cloth_rest_vertices (used by the plans) against MuJoCo's compiled bodies and flex."""
  *_, rope, model, data, _, _ = _scene("straighten_rope", "arm7", 0, 0)
  points = dfm.rope_points(model, rope[0], data.xpos[None], data.xmat.reshape(1, -1, 3, 3))[0]
  np.testing.assert_allclose(points[:, :2], dfm.rope_rest_points(rope[0])[:, :2], atol=1e-9)
  chord = np.linalg.norm(points[-1] - points[0]) / rope[0].length
  assert 0.45 - 0.02 < chord < 0.65 + 0.02  # an S-curve for straightening
  *_, cloth, model, data, _, _ = _scene("fold_cloth", "arm7", 0, 0)
  mujoco.mj_forward(model, data)
  rest = dfm.cloth_rest_vertices(cloth[0])
  np.testing.assert_allclose(data.flexvert_xpos[:, :2], rest[:, :2], atol=1e-9)
  for corner, opposite in dfm.cloth_corners(cloth[0]):
    assert np.linalg.norm(rest[corner] - rest[opposite]) == pytest.approx(np.sqrt(2) * cloth[0].length)


def test_success_predicates_on_constructed_and_simulator_states():
  rope = np.zeros((3, 5, 3))
  rope[:, :, 0] = np.linspace(0.0, 0.2, 5)
  rope[:, :, 2] = 0.006
  moved = rope.copy()
  moved[-1, :, 1] += 0.1
  assert dfm.drag_rope_success(moved, 0, [0.0, 0.09]) and not dfm.drag_rope_success(rope, 0, [0.0, 0.09])
  assert dfm.straighten_rope_success(rope, 0.2)  # already straight and resting
  bent = rope.copy()
  bent[-1, -1, :2] = [0.05, 0.05]
  assert not dfm.straighten_rope_success(bent, 0.2)
  held = rope.copy()
  held[-1, -1, 2] = 0.1  # straight, but one end still held up
  assert not dfm.straighten_rope_success(held, 0.2)
  n, side = 3, 0.1
  cloth = np.zeros((2, n * n, 3))
  cloth[:, :, :2] = np.stack(np.meshgrid(*[np.linspace(0, side, n)] * 2, indexing="ij"), -1).reshape(-1, 2)
  assert dfm.drag_cloth_success(cloth + [0.08, 0, 0], [side / 2 + 0.08, side / 2])
  assert not dfm.drag_cloth_success(cloth, [side / 2 + 0.08, side / 2])
  folded = cloth.copy()
  folded[-1, 0] = folded[-1, n * n - 1] + [0, 0, 0.01]
  assert dfm.fold_cloth_success(folded, 0, n * n - 1, side) and not dfm.fold_cloth_success(cloth, 0, n * n - 1, side)
  lifted = folded.copy()
  lifted[-1, 0, 2] = 0.08
  assert not dfm.fold_cloth_success(lifted, 0, n * n - 1, side)
  # On simulator states: the cloth's corner moved onto its opposite through the vertex's slide joints.
  rng, emb, specs, model, data, controller, sites = _scene("fold_cloth", "arm7", 0, 0)
  plan = plans.make_plan("fold_cloth", rng, emb, sites, specs, 1.0, plans.fingertip_reach(model, data, controller))
  rest = dfm.cloth_rest_vertices(specs[0])
  body = model.flex_vertbodyid[plan.point]
  joints = model.body_jntadr[body] + np.arange(3)  # three slide joints along the cloth frame's axes
  qpos = np.stack([data.qpos, data.qpos])
  onto = rest[plan.other] - rest[plan.point] + [0, 0, 2 * specs[0].radius]
  qpos[1, model.jnt_qposadr[joints]] = data.xaxis[joints] @ onto
  xpos, xmat = kinematic.body_poses_cpu(model, qpos)
  assert plans.evaluate(model, plan, specs, xpos, xmat)
  assert not plans.evaluate(model, plan, specs, xpos[[1, 0]], xmat[[1, 0]])


def _pinhole(model, data, camera, points):
  """uv[..., 2], depth[...] of world points, from MuJoCo's camera pose and fovy in numpy float64."""
  cid = model.camera(camera).id
  f = 0.5 * PRESET.height / np.tan(np.radians(model.cam_fovy[cid]) / 2)
  local = (points - data.cam_xpos[cid]) @ data.cam_xmat[cid].reshape(3, 3)
  x, y, z = local[..., 0], -local[..., 1], -local[..., 2]
  return np.stack([f * x / z + PRESET.width / 2, f * y / z + PRESET.height / 2], -1), z


def _visible_reference(uv, z, depth):
  """architecture.md §1.1's rule in numpy: depth > 0, inside, within 1.2 cm of the buffer in the 3x3 window."""
  height, width = depth.shape
  inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
  col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
  seen = np.zeros(len(z), bool)
  for dr in (-1, 0, 1):
    for dc in (-1, 0, 1):
      r, c = row + dr, col + dc
      ok = inside & (r >= 0) & (r < height) & (c >= 0) & (c < width)
      seen |= ok & (np.abs(depth[np.clip(r, 0, height - 1), np.clip(c, 0, width - 1)] - z) <= 0.012)
  return inside & seen


def _mocap(episode):
  return np.asarray(episode.extra["mocap_pos"]), np.asarray(episode.extra["mocap_quat"])


def _frames(model, episode):
  """One MjData per frame of the episode's recorded states, evaluated by `mj_forward` (MuJoCo's own
  geom poses, flex vertices and camera poses)."""
  out = []
  for t, (mocap_pos, mocap_quat) in enumerate(zip(*_mocap(episode))):
    data = mujoco.MjData(model)
    data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = episode.states.qpos[t], mocap_pos, mocap_quat
    mujoco.mj_forward(model, data)
    out.append(data)
  return out


@pytest.fixture(scope="module")
def episodes():
  return {task: gen.make_episode(PRESET, 4, 1, embodiment="handheld", task=task)
          for task in ("drag_rope", "fold_cloth")}


def test_rope_tracks_follow_the_simulated_and_rendered_rope(episodes):
  """Rope tracks against an independent route: the query pixel unprojected (float64) onto the capsule the
  segmentation shows, moved with MuJoCo's geom poses, projected with a numpy pinhole: within 1 px. Visible
  tracks land on rope pixels of the renderer's segmentation, and visibility is the depth-buffer rule."""
  episode = episodes["drag_rope"]
  *_, specs, model, _ = gen.episode_scene(PRESET, 4, 1, embodiment="handheld", task="drag_rope")
  frames = _frames(model, episode)
  rope_geoms = np.flatnonzero(np.isin(model.geom_bodyid, dfm.rope_bodies(model, specs[0])))
  points = dfm.rope_points(model, specs[0], *kinematic.body_poses_cpu(model, episode.states.qpos, *_mocap(episode)))
  assert np.linalg.norm(points[-1] - points[0], axis=-1).max() > 0.01  # the rope did move
  for cam, stream in episode.cameras.items():
    tracks, visible = np.asarray(stream.flow.tracks), np.asarray(stream.flow.visible)
    category = np.asarray(stream.flow.category)
    query = stream.query_points
    row, col = np.floor(query[:, 1]).astype(int), np.floor(query[:, 0]).astype(int)
    geom0 = stream.segmentation[0, row, col]
    on_rope = np.isin(geom0, rope_geoms)
    assert on_rope.sum() >= 5, cam
    np.testing.assert_array_equal(category[on_rope], 2)
    # Attach: unproject with the rendered depth, express in the geom frame of frame 0.
    cid, first = model.camera(cam).id, frames[0]
    f = 0.5 * PRESET.height / np.tan(np.radians(model.cam_fovy[cid]) / 2)
    z = stream.depth[0, row, col][on_rope]
    u, v = query[on_rope, 0] - PRESET.width / 2, query[on_rope, 1] - PRESET.height / 2
    cam_local = np.stack([u * z / f, -v * z / f, -z], -1)  # MuJoCo's camera frame looks along -z, y up
    world = first.cam_xpos[cid] + cam_local @ first.cam_xmat[cid].reshape(3, 3).T
    geoms = geom0[on_rope]
    local = np.einsum("nji,nj->ni", first.geom_xmat[geoms].reshape(-1, 3, 3), world - first.geom_xpos[geoms])
    agree = hits = seen = 0
    for t, data in enumerate(frames):
      moved = data.geom_xpos[geoms] + np.einsum("nij,nj->ni", data.geom_xmat[geoms].reshape(-1, 3, 3), local)
      uv, depth = _pinhole(model, data, cam, moved)
      np.testing.assert_allclose(tracks[t, on_rope], uv, atol=ATOL_PX)
      agree += int((visible[t, on_rope] == _visible_reference(uv, depth, stream.depth[t])).sum())
      sel = visible[t, on_rope]
      pix = stream.segmentation[t, np.floor(uv[sel, 1]).astype(int), np.floor(uv[sel, 0]).astype(int)]
      hits, seen = hits + int(np.isin(pix, rope_geoms).sum()), seen + int(sel.sum())
    # float32 route vs float64 reference: a point exactly on a pixel or tolerance edge may differ.
    assert agree >= 0.98 * len(frames) * on_rope.sum(), cam
    assert seen > 0 and hits >= 0.8 * seen, (cam, hits, seen)


def test_cloth_tracks_follow_the_flex_vertices_and_the_renderer(episodes):
  """Cloth (flex) tracks against MuJoCo's own flex vertices (`flexvert_xpos`): interior query points get
  barycentric weights and a normal offset from a brute-force search, move with the vertices, and project
  with a numpy pinhole to within 1 px of the tracks; visibility is the depth-buffer rule; visible tracks
  land on pixels the renderer's segmentation labels as the flex."""
  episode = episodes["fold_cloth"]
  *_, specs, model, _ = gen.episode_scene(PRESET, 4, 1, embodiment="handheld", task="fold_cloth")
  frames = _frames(model, episode)
  elements = model.flex_elem.reshape(-1, 3)
  moved = np.linalg.norm(frames[-1].flexvert_xpos - frames[0].flexvert_xpos, axis=-1)
  assert moved.max() > 0.03  # the cloth deformed
  renderer = mujoco.Renderer(model, PRESET.height, PRESET.width)
  checked = agree = 0
  try:
    for cam, stream in episode.cameras.items():
      tracks, visible = np.asarray(stream.flow.tracks), np.asarray(stream.flow.visible)
      category = np.asarray(stream.flow.category)
      flex_pixels = np.stack([flex_tracks.render_flex_map(renderer, model, data, cam) for data in frames])
      query = stream.query_points
      row, col = np.floor(query[:, 1]).astype(int), np.floor(query[:, 0]).astype(int)
      on_cloth = flex_pixels[0, row, col] >= 0
      assert on_cloth.sum() >= 5, cam
      np.testing.assert_array_equal(category[on_cloth], 2)
      cid, first = model.camera(cam).id, frames[0]
      f = 0.5 * PRESET.height / np.tan(np.radians(model.cam_fovy[cid]) / 2)
      for n in np.flatnonzero(on_cloth):
        z = stream.depth[0, row[n], col[n]]
        cam_local = np.array([(query[n, 0] - PRESET.width / 2) * z / f, -(query[n, 1] - PRESET.height / 2) * z / f, -z])
        x = first.cam_xpos[cid] + first.cam_xmat[cid].reshape(3, 3) @ cam_local
        found = None
        for element in elements:
          a, b, c = first.flexvert_xpos[element]
          normal = np.cross(b - a, c - a)
          normal /= np.linalg.norm(normal)
          offset = (x - a) @ normal
          weights = np.linalg.lstsq(np.stack([b - a, c - a], 1), x - offset * normal - a, rcond=None)[0]
          weights = np.array([1 - weights.sum(), *weights])
          if (weights >= 0).all() and abs(offset) < 0.01 and (found is None or abs(offset) < abs(found[2])):
            found = (element, weights, offset)
        if found is None:  # the rounded rim: not interior, skipped
          continue
        element, weights, offset = found
        for t, data in enumerate(frames):
          a, b, c = data.flexvert_xpos[element]
          normal = np.cross(b - a, c - a)
          point = weights @ data.flexvert_xpos[element] + offset * normal / np.linalg.norm(normal)
          uv, depth = _pinhole(model, data, cam, point[None])
          np.testing.assert_allclose(tracks[t, n], uv[0], atol=ATOL_PX)
          agree += int(visible[t, n] == _visible_reference(uv, depth, stream.depth[t])[0])
        checked += 1
      # Over all frames (a rim track may pass the 3x3 depth window from a table pixel beside the cloth).
      sel = visible & (category == 2)[None]
      times = np.nonzero(sel)[0]
      pix = flex_pixels[times, np.floor(tracks[sel][:, 1]).astype(int), np.floor(tracks[sel][:, 0]).astype(int)]
      assert sel.sum() > 0 and (pix >= 0).mean() > 0.85, (cam, (pix >= 0).mean())
  finally:
    renderer.close()
  assert checked >= 10 and agree >= 0.98 * checked * len(frames), (checked, agree)


def test_generation_mix_keeps_rigid_episodes_and_writes_deformable_ones(tmp_path):
  no_deformables = dataclasses.replace(gen.get_preset("tiny"), deformable_share=0.0)
  kinds, capable = [], 0
  for index in range(40):
    rng_a, name, task, _, specs, _, _ = gen.episode_scene("tiny", 3, index)
    rng_b, name_b, task_b, _, specs_b, _, _ = gen.episode_scene(no_deformables, 3, index)
    assert name == name_b and task_b in task_lib.RIGID_TASKS
    capable += dfm.supports(emb_lib.get(name))
    if task in dfm.TASKS:
      assert dfm.supports(emb_lib.get(name)) and specs[0].kind == dfm.TASK_KIND[task]
      kinds.append(specs[0].kind)
    else:  # untouched: the same objects and the same generator state afterwards
      assert task == task_b and specs == specs_b and rng_a.uniform() == rng_b.uniform()
  assert 0 < len(kinds) < capable and set(kinds) == {"rope", "cloth"}  # a share of 0.3 of the capable ones
  # A deformable task on the command line cycles over the parallel-gripper embodiments.
  written = gen.generate(tmp_path, "tiny", 2, seed=1, task="straighten_rope", progress=False)
  assert len(written) == 2
  for episode_id in written:
    episode = layout.read_episode(tmp_path, episode_id)
    emb, rope = emb_lib.get(episode.embodiment_id), episode.extra["objects"][0]
    assert episode.task_id == "straighten_rope" and dfm.supports(emb) and rope["kind"] == "rope"
    assert episode.caption == f"{emb.noun} straighten{'' if emb.plural else 's'} the {rope['colour']} rope"
    assert isinstance(episode.success, bool) and episode.extra["grasp_point"] in (0, rope["segments"])
    assert any((np.asarray(c.flow.category) == 2).any() for c in episode.cameras.values())


def test_captions():
  rope = dfm.DeformableSpec("obj0", "rope", "blue", (0.1, 0.006, 0.006), (0.4, 0.0), 0.0, 12, (0.0,) * 11)
  cloth = dataclasses.replace(rope, kind="cloth", colour="red")
  for emb, task, spec, direction, caption in [
      ("bimanual", "drag_rope", rope, "left", "the bimanual arms drag the blue rope to the left"),
      ("arm7", "straighten_rope", rope, "left", "the robot arm straightens the blue rope"),
      ("arm7", "fold_cloth", cloth, "left", "the robot arm folds the red cloth corner to corner"),
      ("handheld", "drag_cloth", cloth, "forward", "the handheld gripper drags the red cloth forward")]:
    assert plans._caption(emb_lib.get(emb), task, spec, direction) == caption


def test_bad_input():
  rng, emb, specs, model, data, controller, sites = _scene("drag_cloth", "arm7", 0, 0)
  reach = plans.fingertip_reach(model, data, controller)
  with pytest.raises(ValueError, match="task"):
    plans.make_plan("fold_rope", rng, emb, sites, specs, 1.0, reach)
  with pytest.raises(ValueError, match="task"):
    plans.make_plan("drag_cloth", rng, emb_lib.get("hand"), sites, specs, 1.0, reach)
  with pytest.raises(ValueError, match="kind"):
    plans.make_plan("drag_rope", rng, emb, sites, specs, 1.0, reach)  # the scene holds a cloth
  with pytest.raises(ValueError, match="skill"):
    plans.make_plan("drag_cloth", rng, emb, sites, specs, 1.0, reach, skill=1.5)
  with pytest.raises(ValueError, match="task"):
    dfm.random_deformable(rng, "reach", emb.workspace)
  with pytest.raises(ValueError, match="kind"):
    dfm.deformable_xml(dataclasses.replace(specs[0], kind="bag"))
  with pytest.raises(ValueError, match="parallel grippers"):
    gen.episode_scene("tiny", 0, 0, embodiment="scara", task="drag_rope")
  with pytest.raises(ValueError, match="rope"):
    dfm.rope_bodies(model, dataclasses.replace(specs[0], kind="rope", name="obj7"))
  with pytest.raises(ValueError, match="depth"):
    flex_tracks.flex_points_from_depth(model, data, "ext0", 64, 64, np.zeros((3, 2)), np.zeros((32, 32)), np.zeros((64, 64)))
  with pytest.raises(ValueError, match="query_uv"):
    flex_tracks.flex_points_from_depth(model, data, "ext0", 64, 64, np.zeros((3, 3)), np.zeros((64, 64)), np.zeros((64, 64)))
  flow = ActionFlow.create(np.zeros((2, 4, 2), np.float32), np.ones((2, 4), bool), np.zeros(4, np.int8),
                           width=64, height=64)
  occupied = flex_tracks.FlexPoints(np.array([1]), np.zeros((1, 3), int), np.zeros((1, 3, 3)), np.full((1, 3), 1 / 3),
                            np.zeros((1, 3)))
  with pytest.raises(ValueError, match="padding"):
    flex_tracks.add_flex_tracks(flow, occupied, np.zeros((2, model.nbody, 3)), np.zeros((2, model.nbody, 3, 3)),
                        np.eye(3), np.eye(4), np.ones((2, 64, 64), np.float32))
