"""Egomotion flow (architecture.md §1.1): against a numpy float64 pinhole implementation written here on random
poses, against MuJoCo's renderer for the arm's wrist camera, identity motion, and bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hydra0_jax.data.synth.arm import arm_scene
from hydra0_jax.flow import camera, egomotion
from hydra0_jax.flow.tracks import ActionFlow

H, W, T = 48, 64, 4


def _random_poses(rng, num_frames, step_deg=4.0, step_m=0.05):
  """T_CW[T,4,4] float64: a random start pose and small random steps (so most points stay in view)."""
  poses = np.empty((num_frames, 4, 4))
  R = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
  t = rng.normal(size=3)
  for i in range(num_frames):
    poses[i] = np.eye(4)
    poses[i, :3, :3], poses[i, :3, 3] = R, t
    R = Rotation.from_rotvec(np.deg2rad(step_deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix() @ R
    t = t + step_m * rng.normal(size=3)
  return poses


def _random_K(rng):
  f = rng.uniform(50, 90)
  return np.array([[f, rng.uniform(-0.5, 0.5), W / 2 + rng.uniform(-3, 3)],
                   [0.0, f * rng.uniform(0.9, 1.1), H / 2 + rng.uniform(-3, 3)], [0.0, 0.0, 1.0]])


def _reference(depth0, K, T_CW, uv):
  """Pinhole in float64 with general matrix inverses: X = T0^-1 [z K0^-1 (u, v, 1)], x_t = pi(K_t T_t X)."""
  K = np.broadcast_to(K, (T_CW.shape[0], 3, 3))
  col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
  inside = (col >= 0) & (col < depth0.shape[1]) & (row >= 0) & (row < depth0.shape[0])
  z = np.where(inside, depth0[np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)], np.nan)
  ok = inside & np.isfinite(z) & (z > 0)
  rays = np.linalg.inv(K[0]) @ np.concatenate([uv, np.ones((len(uv), 1))], 1).T  # [3, N]
  p_cam0 = np.concatenate([rays * np.where(ok, z, 1.0), np.ones((1, len(uv)))], 0)
  X = np.linalg.inv(T_CW[0]) @ p_cam0  # [4, N]
  p_cam = np.einsum("tij,jn->tin", T_CW, X)[:, :3]  # [T, 3, N]
  pix = np.einsum("tij,tjn->tin", K, p_cam)
  uv_t = np.transpose(pix[:, :2] / pix[:, 2:3], (0, 2, 1))
  depth_t = p_cam[:, 2]
  visible = ok[None] & (depth_t > 0) & (uv_t[..., 0] >= 0) & (uv_t[..., 0] < W) & (uv_t[..., 1] >= 0) & (
      uv_t[..., 1] < H)
  return uv_t, depth_t, ok, visible


def _reference_agrees(uv, depth, buffers, tol=0.012):
  """3x3 rule from the definition: any in-image neighbour of (floor(v), floor(u)) within tol."""
  out = np.zeros(depth.shape, bool)
  for t, n in np.ndindex(depth.shape):
    i, j = int(np.floor(uv[t, n, 1])), int(np.floor(uv[t, n, 0]))
    for di in (-1, 0, 1):
      for dj in (-1, 0, 1):
        if 0 <= i + di < buffers.shape[1] and 0 <= j + dj < buffers.shape[2]:
          out[t, n] |= abs(depth[t, n] - buffers[t, i + di, j + dj]) <= tol
  return out


def _near_border(uv, width=W, height=H, eps=1e-2):
  """Points whose inside-image or pixel-index test float32 rounding could flip."""
  frac = uv - np.floor(uv)
  return (np.minimum(frac, 1 - frac) < eps).any(-1) | (np.abs(uv[..., 0] - width) < eps) | (
      np.abs(uv[..., 1] - height) < eps)


@pytest.mark.parametrize("seed, per_frame_K", [(0, False), (1, True)])
def test_matches_numpy_reference(seed, per_frame_K):
  rng = np.random.default_rng(seed)
  T_CW = _random_poses(rng, T)
  K = np.stack([_random_K(rng) for _ in range(T)]) if per_frame_K else _random_K(rng)
  depth0 = rng.uniform(0.5, 3.0, (H, W))
  bad = rng.random((H, W))
  depth0[bad < 0.05] = 0.0
  depth0[(bad >= 0.05) & (bad < 0.08)] = np.nan
  depth0[(bad >= 0.08) & (bad < 0.10)] = np.inf
  depth0[(bad >= 0.10) & (bad < 0.12)] = -1.0
  static_mask = rng.random((H, W)) < 0.8
  query = np.concatenate([egomotion.query_grid(H, W, 12, 16),
                          rng.uniform([-4, -4], [W + 4, H + 4], (60, 2)).astype(np.float32)])

  flow = egomotion.egomotion_flow(depth0.astype(np.float32), K, T_CW, query_uv=query, static_mask=static_mask)
  uv_ref, depth_ref, ok_ref, vis_ref = _reference(depth0, K, T_CW, query.astype(np.float64))
  col, row = np.floor(query[:, 0]).astype(int), np.floor(query[:, 1]).astype(int)
  in_mask = np.zeros(len(query), bool)
  inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
  in_mask[inside] = static_mask[row[inside], col[inside]]
  keep_ref = ok_ref & in_mask

  assert isinstance(flow, ActionFlow) and (flow.width, flow.height) == (W, H)
  assert flow.tracks.shape == (T, len(query), 2)
  category = np.asarray(flow.category)
  np.testing.assert_array_equal(category, np.where(keep_ref, 0, -1))
  assert 0.5 * len(query) < keep_ref.sum() < len(query)  # both kinds present
  tracks = np.asarray(flow.tracks)
  front = keep_ref[None] & (depth_ref > 0.05)
  assert front.sum() > 0.5 * front.size
  np.testing.assert_allclose(tracks[front], uv_ref[front], atol=2e-3)
  np.testing.assert_allclose(tracks[0][keep_ref], query[keep_ref], atol=1e-3)  # frame 0 reprojects
  compare = ~_near_border(uv_ref)
  visible = np.asarray(flow.visible)
  vis_expected = vis_ref & keep_ref[None]
  assert 0.2 * vis_expected.size < vis_expected.sum()
  np.testing.assert_array_equal(visible[compare], vis_expected[compare])
  assert not visible[:, ~keep_ref].any()

  uv_core, depth_core = egomotion.egomotion_tracks(depth0.astype(np.float32), np.asarray(K, np.float32),
                                                   T_CW.astype(np.float32), query)
  np.testing.assert_allclose(np.asarray(depth_core)[front], depth_ref[front], rtol=1e-4, atol=1e-4)
  # Queries without valid depth stay at their query pixel with depth 0 (finite, masked by depth > 0).
  np.testing.assert_array_equal(np.asarray(depth_core)[:, ~ok_ref], 0.0)
  no_depth = query[~ok_ref]
  np.testing.assert_array_equal(np.asarray(uv_core)[:, ~ok_ref], np.broadcast_to(no_depth, (T,) + no_depth.shape))


def test_depth_buffer_test_matches_rule():
  rng = np.random.default_rng(2)
  T_CW, K = _random_poses(rng, T), _random_K(rng)
  depth0 = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
  query = egomotion.query_grid(H, W, 16, 16)
  uv_ref, depth_ref, ok_ref, vis_ref = _reference(depth0.astype(np.float64), K, T_CW, query.astype(np.float64))
  # Buffers far from every point, then for half the tracks the predicted depth (+ noise < tol) written at
  # a random neighbour of the predicted pixel (centre, 3x3 ring, or 2 px away, which must not count).
  buffers = rng.uniform(5.0, 6.0, (T, H, W))
  for t, n in zip(*np.nonzero(vis_ref & (rng.random(vis_ref.shape) < 0.5))):
    di, dj = rng.integers(-2, 3, 2)
    i, j = int(np.floor(uv_ref[t, n, 1])) + di, int(np.floor(uv_ref[t, n, 0])) + dj
    if 0 <= i < H and 0 <= j < W:
      buffers[t, i, j] = depth_ref[t, n] + rng.uniform(-0.008, 0.008)
  flow = egomotion.egomotion_flow(depth0, K, T_CW, query_uv=query, depth_buffers=buffers.astype(np.float32))
  expected = vis_ref & _reference_agrees(uv_ref, depth_ref, buffers)
  compare = ~_near_border(uv_ref)
  assert 0.1 * expected.size < expected[compare].sum() < vis_ref[compare].sum()
  np.testing.assert_array_equal(np.asarray(flow.visible)[compare], expected[compare])


def test_identity_motion_gives_zero_flow():
  rng = np.random.default_rng(3)
  T_CW = np.repeat(_random_poses(rng, 1), T, axis=0)
  depth0 = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
  flow = egomotion.egomotion_flow(depth0, _random_K(rng), T_CW)  # default query grid
  tracks = np.asarray(flow.tracks)
  np.testing.assert_allclose(tracks - tracks[:1], 0.0, atol=1e-3)
  assert np.asarray(flow.visible).all() and (np.asarray(flow.category) == 0).all()
  rel = np.asarray(egomotion.relative_pose(T_CW[0], T_CW[1:]))
  np.testing.assert_allclose(rel, np.broadcast_to(np.eye(4), rel.shape), atol=1e-5)


def test_query_grid_and_relative_pose():
  for height, width, rows, cols in [(48, 64, 12, 16), (96, 128, 7, 9), (5, 3, 5, 3), (480, 832, 30, 52)]:
    uv = egomotion.query_grid(height, width, rows, cols)
    assert uv.shape == (rows * cols, 2) and uv.dtype == np.float32
    centre_u = (np.arange(cols) + 0.5) * width / cols
    centre_v = (np.arange(rows) + 0.5) * height / rows
    grid = uv.reshape(rows, cols, 2)
    np.testing.assert_array_equal(grid[..., 0], np.broadcast_to(np.floor(centre_u) + 0.5, (rows, cols)))
    np.testing.assert_array_equal(grid[..., 1], np.broadcast_to((np.floor(centre_v) + 0.5)[:, None], (rows, cols)))
    assert np.abs(grid[0, :, 0] - centre_u).max() <= 0.5 and np.abs(grid[:, 0, 1] - centre_v).max() <= 0.5
  rng = np.random.default_rng(4)
  a, b = _random_poses(rng, 2, step_deg=30, step_m=0.5)
  X = np.concatenate([rng.normal(size=(10, 3)), np.ones((10, 1))], 1).T
  rel = np.asarray(egomotion.relative_pose(a, b), np.float64)
  np.testing.assert_allclose(rel @ (a @ X), b @ X, atol=1e-5)
  np.testing.assert_allclose(rel, b @ np.linalg.inv(a), atol=1e-5)


def _render_wrist(model, data, renderer):
  renderer.update_scene(data, camera="wrist")
  renderer.enable_depth_rendering()
  depth = renderer.render().copy()
  renderer.disable_depth_rendering()
  renderer.enable_segmentation_rendering()
  seg = renderer.render().copy()
  renderer.disable_segmentation_rendering()
  return depth, seg


def _static_pixels(model, seg):
  """Pixels of geoms on the world body (table, floor): not in the arm's subtree, not a block."""
  geom_ids, obj_types = seg[..., 0], seg[..., 1]
  is_geom = (obj_types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (geom_ids >= 0)
  root_of_geom = model.body_rootid[model.geom_bodyid[np.clip(geom_ids, 0, model.ngeom - 1)]]
  return is_geom & (root_of_geom == 0)


def test_against_mujoco_renderer():
  height, width = 96, 128
  model, data = arm_scene()
  home = data.qpos.copy()
  deltas = [np.zeros(7), np.array([0.06, 0.04, 0.0, -0.05, 0.05, 0.06, 0.1]),
            np.array([0.12, 0.08, 0.05, -0.12, 0.1, 0.12, 0.2])]
  renderer = mujoco.Renderer(model, height, width)
  try:
    depths, statics, poses = [], [], []
    for dq in deltas:
      data.qpos[:] = home
      data.qpos[:7] += dq
      mujoco.mj_forward(model, data)
      depth, seg = _render_wrist(model, data, renderer)
      depths.append(depth)
      statics.append(_static_pixels(model, seg))
      K, T_CW = camera.from_mujoco(model, data, "wrist", width, height)
      poses.append(T_CW)
  finally:
    renderer.close()
  static_mask = statics[0]
  assert 0.3 < static_mask.mean() < 0.95  # the fingers and blocks are in view and excluded

  depths, T_CW = np.stack(depths), np.stack(poses)
  query = egomotion.query_grid(height, width, 24, 32)
  flow = egomotion.egomotion_flow(depths[0], K, T_CW, query_uv=query, static_mask=static_mask)
  _, predicted_depth = egomotion.egomotion_tracks(depths[0], K.astype(np.float32), T_CW.astype(np.float32), query)
  tracks, visible = np.asarray(flow.tracks), np.asarray(flow.visible)
  predicted_depth = np.asarray(predicted_depth)
  kept = np.asarray(flow.category) == 0
  assert kept.sum() > 0.3 * len(query)
  for t in (1, 2):
    vis = visible[t]
    assert vis.sum() > 0.5 * kept.sum()
    motion = np.linalg.norm(tracks[t, vis] - tracks[0, vis], axis=-1)
    assert np.median(motion) > 3.0 * t  # the wrist camera really moved
    col, row = np.floor(tracks[t, vis]).astype(int).T
    err = np.abs(depths[t][row, col] - predicted_depth[t, vis])
    # Points that land on the fingers or a block in frame t are occluded by them: without depth buffers
    # the flow cannot know, so judge the agreement where frame t still shows the static scene.
    on_static = statics[t][row, col]
    assert on_static.mean() > 0.7
    assert np.median(err[on_static]) < 0.002, np.median(err[on_static])
    assert np.mean(err[on_static] < 0.012) > 0.97, np.mean(err[on_static] < 0.012)
    assert np.median(err) < 0.005
    # The unmoved pixel is a much worse prediction (the table's depth varies slowly, so compare medians):
    # the check can tell the flow from no flow.
    row0, col0 = np.floor(query[vis, 1]).astype(int), np.floor(query[vis, 0]).astype(int)
    still = np.abs(depths[t][row0, col0] - predicted_depth[t, vis])
    assert np.median(still[on_static]) > 5 * np.median(err[on_static])

  # With the rendered buffers the occlusion test keeps a subset, and most of it.
  occluded = egomotion.egomotion_flow(depths[0], K, T_CW, query_uv=query, static_mask=static_mask,
                                      depth_buffers=depths)
  vis_b = np.asarray(occluded.visible)
  assert not (vis_b & ~visible).any()
  assert vis_b[1:].sum() > 0.85 * visible[1:].sum()


def test_combine_with_interaction():
  rng = np.random.default_rng(5)
  ego = egomotion.egomotion_flow(rng.uniform(1, 2, (H, W)).astype(np.float32), _random_K(rng),
                                 _random_poses(rng, T), query_uv=egomotion.query_grid(H, W, 4, 4))
  inter = ActionFlow.create(rng.uniform(0, 40, (T, 5, 2)).astype(np.float32), np.ones((T, 5), bool),
                            np.array([1, 1, 2, 2, -1], np.int8), width=W, height=H)
  both = egomotion.combine_with_interaction(ego, inter)
  assert both.tracks.shape == (T, 21, 2) and (both.width, both.height) == (W, H)
  np.testing.assert_array_equal(np.asarray(both.category),
                                np.concatenate([np.asarray(ego.category), [1, 1, 2, 2, -1]]))
  np.testing.assert_array_equal(np.asarray(both.tracks[:, 16:]), np.asarray(inter.tracks))
  with pytest.raises(ValueError, match=r"combine_with_interaction: interaction T expected 4"):
    egomotion.combine_with_interaction(ego, inter.replace(tracks=inter.tracks[:2], visible=inter.visible[:2]))
  with pytest.raises(ValueError, match=r"combine_with_interaction: interaction image size expected 64 x 48"):
    egomotion.combine_with_interaction(ego, inter.replace(width=32))


def test_bad_inputs():
  rng = np.random.default_rng(6)
  depth0 = rng.uniform(1, 2, (H, W)).astype(np.float32)
  K, T_CW = _random_K(rng), _random_poses(rng, T)
  call = egomotion.egomotion_flow
  with pytest.raises(ValueError, match=r"depth0 expected shape \[H, W\], got \(1, 48, 64\)"):
    call(depth0[None], K, T_CW)
  with pytest.raises(ValueError, match=r"depth0 expected a floating dtype"):
    call(depth0.astype(np.int32), K, T_CW)
  with pytest.raises(ValueError, match=r"T_CW expected shape \[T, 4, 4\], got \(4, 4\)"):
    call(depth0, K, T_CW[0])
  with pytest.raises(ValueError, match=r"K expected shape \[3, 3\] or \[T=4, 3, 3\], got \(3, 3, 3\)"):
    call(depth0, np.stack([K] * 3), T_CW)  # T mismatch between K and T_CW
  bad_pose = T_CW.copy()
  bad_pose[2, 0, 3] = np.nan
  with pytest.raises(ValueError, match=r"T_CW: expected finite values"):
    call(depth0, K, bad_pose)
  bad_pose = T_CW.copy()
  bad_pose[1, :3, :3] *= 1.1
  with pytest.raises(ValueError, match=r"T_CW: expected a rotation block"):
    call(depth0, K, bad_pose)
  with pytest.raises(ValueError, match=r"query_uv expected shape \[N, 2\]"):
    call(depth0, K, T_CW, query_uv=np.zeros((5, 3), np.float32))
  with pytest.raises(ValueError, match=r"query_uv expected finite pixels"):
    call(depth0, K, T_CW, query_uv=np.full((5, 2), np.nan, np.float32))
  with pytest.raises(ValueError, match=r"static_mask expected bool shape \(48, 64\)"):
    call(depth0, K, T_CW, static_mask=np.ones((H, W - 1), bool))
  with pytest.raises(ValueError, match=r"static_mask expected bool"):
    call(depth0, K, T_CW, static_mask=np.ones((H, W), np.float32))
  with pytest.raises(ValueError, match=r"depth_buffers expected floating shape \[T, H, W\] = \(4, 48, 64\)"):
    call(depth0, K, T_CW, depth_buffers=np.ones((T - 1, H, W), np.float32))
  with pytest.raises(ValueError, match=r"width x height expected to match depth0's 64 x 48, got 128 x 48"):
    call(depth0, K, T_CW, width=128)
  with pytest.raises(ValueError, match=r"window expected an odd positive integer"):
    call(depth0, K, T_CW, window=2)
  with pytest.raises(ValueError, match=r"tol expected"):
    call(depth0, K, T_CW, tol=-1.0)
  for args, match in [((0, 4, 2, 2), "height expected a positive integer"), ((4, 4, 5, 2), "rows <= height"),
                      ((4, 4.0, 2, 2), "width expected a positive integer")]:
    with pytest.raises(ValueError, match=match):
      egomotion.query_grid(*args)
