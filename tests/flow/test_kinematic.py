"""flow/kinematic.py: MJX poses vs the C API, projection + visibility vs numpy, and the recorded flow on
the arm scene checked against MuJoCo's segmentation renders."""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hydra0_jax.data.synth.arm import arm_scene
from hydra0_jax.flow import camera, kinematic, surface, visibility


def _random_qpos(model, rng, count):
  """Random arm joints, finger openings and free-joint poses (unit quaternions) for the blocks."""
  qpos = np.tile(model.key_qpos[0], (count, 1))
  qpos[:, :7] += rng.normal(scale=0.5, size=(count, 7))
  qpos[:, 7:9] = rng.uniform(0, 0.04, (count, 2))
  for block in range(2):
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"block{block}_free")]
    qpos[:, adr:adr + 3] = rng.uniform(-0.5, 0.5, (count, 3))
    quat = rng.normal(size=(count, 4))
    qpos[:, adr + 3:adr + 7] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
  return qpos


def test_mjx_body_and_camera_poses_match_the_c_api():
  model, _ = arm_scene()
  qpos = _random_qpos(model, np.random.default_rng(0), 3)
  mx = mjx.put_model(model)
  xpos, xmat = jax.jit(kinematic.body_poses_mjx)(mx, qpos)
  ref_xpos, ref_xmat = kinematic.body_poses_cpu(model, qpos)
  # body_poses_cpu itself against a full mj_forward per frame.
  data = mujoco.MjData(model)
  for t in range(3):
    data.qpos[:] = qpos[t]
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(ref_xpos[t], data.xpos, atol=1e-12)
    np.testing.assert_allclose(ref_xmat[t], data.xmat.reshape(-1, 3, 3), atol=1e-12)
  np.testing.assert_allclose(np.asarray(xpos), ref_xpos, atol=1e-5)
  np.testing.assert_allclose(np.asarray(xmat), ref_xmat, atol=1e-5)
  wrist = camera.camera_id(model, "wrist")
  T_CW = jax.jit(kinematic.camera_poses_mjx, static_argnums=2)(mx, qpos, wrist)
  np.testing.assert_allclose(np.asarray(T_CW), kinematic.camera_poses_cpu(model, qpos, "wrist"), atol=1e-5)


def test_points_world_matches_numpy():
  rng = np.random.default_rng(1)
  nbody, count = 5, 40
  xpos = rng.normal(size=(2, 3, nbody, 3))
  xmat = np.linalg.qr(rng.normal(size=(2, 3, nbody, 3, 3)))[0]
  points = surface.SurfacePoints.create(rng.integers(0, nbody, count), rng.normal(size=(count, 3)),
                                        np.zeros(count, int), np.ones(count, np.int8))
  got = np.asarray(kinematic.points_world(xpos, xmat, points))
  body, local = np.asarray(points.body_id), np.asarray(points.local, np.float64)
  expected = np.zeros((2, 3, count, 3))
  for a in range(2):
    for t in range(3):
      for n in range(count):
        expected[a, t, n] = xpos[a, t, body[n]] + xmat[a, t, body[n]] @ local[n]
  np.testing.assert_allclose(got, expected, atol=1e-5)


def test_kinematic_flow_matches_numpy_rule():
  rng = np.random.default_rng(2)
  frames, count, width, height, tol = 3, 200, 40, 30, 0.05
  K = camera.intrinsics_from_calibration(35.0, 33.0, 20.5, 14.0)
  T_CW = np.tile(np.eye(4), (frames, 1, 1))
  T_CW[:, :3, 3] = rng.normal(scale=0.1, size=(frames, 3))
  world = np.stack([rng.uniform(-1.5, 1.5, (frames, count)), rng.uniform(-1.2, 1.2, (frames, count)),
                    rng.uniform(-0.5, 2.5, (frames, count))], -1)
  p_cam = world + T_CW[:, None, :3, 3]
  uv_ref = np.stack([K[0, 0] * p_cam[..., 0] / p_cam[..., 2] + K[0, 2],
                     K[1, 1] * p_cam[..., 1] / p_cam[..., 2] + K[1, 2]], -1)
  buffer = rng.uniform(0.5, 2.5, (frames, height, width))
  row, col = _pixels(uv_ref, width, height)
  agree = rng.random((frames, count)) < 0.5  # half the points sit on the buffer at their own pixel
  buffer[np.arange(frames)[:, None].repeat(count, 1)[agree], row[agree], col[agree]] = p_cam[..., 2][agree]
  category = rng.integers(-1, 3, count).astype(np.int8)
  rays = rng.random((frames, count)) < 0.8
  flow = kinematic.kinematic_flow(K, T_CW, world, category, width=width, height=height, depth_buffer=buffer,
                                  tol=tol, window=3, ray_visible=rays)
  u, v = uv_ref[..., 0], uv_ref[..., 1]
  inside = (p_cam[..., 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
  near = np.zeros((frames, count), bool)
  for t in range(frames):
    for n in range(count):
      if not inside[t, n]:
        continue
      i, j = int(np.floor(v[t, n])), int(np.floor(u[t, n]))
      window = buffer[t, max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
      near[t, n] = np.any(np.abs(window - p_cam[t, n, 2]) <= tol)
  expected = near & rays & (category >= 0)[None]
  assert 0.1 < expected.mean() < 0.6
  np.testing.assert_array_equal(np.asarray(flow.visible), expected)
  front = p_cam[..., 2] > 0.2
  np.testing.assert_allclose(np.asarray(flow.tracks)[front], uv_ref[front], rtol=1e-5, atol=1e-3)
  # A fixed camera [4, 4] broadcasts over frames.
  fixed = kinematic.kinematic_flow(K, T_CW[0], world, category, width=width, height=height)
  np.testing.assert_allclose(np.asarray(fixed.tracks)[0][front[0]], uv_ref[0][front[0]], rtol=1e-5, atol=1e-3)


def _pixels(uv, width, height):
  uv = np.asarray(uv)
  rows = np.clip(np.floor(uv[..., 1]).astype(int), 0, height - 1)
  return rows, np.clip(np.floor(uv[..., 0]).astype(int), 0, width - 1)


def _window(mask, radius, reduce):
  """reduce (np.all / np.any) of a boolean image over each pixel's (2r+1)^2 window, off-image = False."""
  height, width = mask.shape
  padded = np.pad(mask, radius)
  return reduce([padded[radius + di:radius + di + height, radius + dj:radius + dj + width]
                 for di in range(-radius, radius + 1) for dj in range(-radius, radius + 1)], axis=0)


def test_recorded_flow_on_the_arm_scene():
  model, data = arm_scene()
  width, height, cam = 128, 96, "front"
  robot_geoms = surface.geoms_of_bodies(model, surface.body_subtree(model, "arm_base"))
  points = surface.sample_visible_points(model, data, cam, width, height, "arm_base", 160, seed=3)
  assert np.asarray(points.valid).all()
  # Frames: home; arm moved; arm as in frame 1 with block0 right in front of the camera, on the arm.
  qpos = np.tile(data.qpos, (3, 1))
  qpos[1:, :7] += np.array([0.5, -0.3, 0.4, 0.3, -0.4, 0.5, 0.3])
  moved = np.asarray(kinematic.recorded_flow(model, qpos[1:2], points, cam, width, height, depth=None).tracks)[0]
  visible_moved = np.asarray(moved[(moved[:, 0] >= 0) & (moved[:, 1] >= 0)])
  K, T_CW = camera.from_mujoco(model, data, cam, width, height)
  target = camera.unproject(K, T_CW, np.median(visible_moved, axis=0), 1.0)
  cam_pos = data.cam_xpos[camera.camera_id(model, cam)]
  block = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "block0_free")]
  direction = np.asarray(target) - cam_pos
  qpos[2, block:block + 3] = cam_pos + 0.35 * direction / np.linalg.norm(direction)
  flow = kinematic.recorded_flow(model, qpos, points, cam, width, height)
  tracks, visible = np.asarray(flow.tracks), np.asarray(flow.visible)
  # A depth stream rendered beforehand (the corpus generator's) gives the same visibility.
  given = kinematic.recorded_flow(model, qpos, points, cam, width, height,
                                  depth_buffer=visibility.render_depth(model, qpos, cam, width, height))
  assert (np.asarray(given.visible) == visible).all()
  seg = visibility.render_segmentation(model, qpos, cam, width, height)
  on_robot = [np.isin(seg[t][_pixels(tracks[t], width, height)], robot_geoms) for t in range(3)]
  assert visible[0].all() and on_robot[0].mean() > 0.9
  assert 0.3 < visible[1].mean() and on_robot[1][visible[1]].mean() > 0.9
  block_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "block0_geom")
  # Pixels whose whole 3x3 window shows the block: the window cannot reach past its silhouette there.
  block_mask = seg[2] == block_geom
  behind_block = _window(block_mask, 1, np.all)[_pixels(tracks[2], width, height)]
  np.testing.assert_allclose(tracks[2], tracks[1], atol=1e-4)  # same arm pose
  assert (behind_block & visible[1]).sum() >= 5
  assert not visible[2][behind_block].any()
  outside = ~_window(block_mask, 2, np.any)[_pixels(tracks[2], width, height)]
  assert visible[2][outside & visible[1]].mean() > 0.9  # points away from the block keep their visibility
  # The jit-compiled MJX backend with ray visibility agrees with the C-API backend.
  ray_cpu = kinematic.recorded_flow(model, qpos, points, cam, width, height, depth="ray")
  ray_mjx = kinematic.recorded_flow(model, qpos, points, cam, width, height, backend="mjx", depth="ray")
  np.testing.assert_allclose(np.asarray(ray_mjx.tracks), np.asarray(ray_cpu.tracks), atol=2e-3)
  assert (np.asarray(ray_mjx.visible) == np.asarray(ray_cpu.visible)).mean() > 0.99
  assert not np.asarray(ray_cpu.visible)[2][behind_block].any()
  assert (np.asarray(ray_cpu.visible) == visible).mean() > 0.8


def test_bad_inputs():
  model, data = arm_scene()
  points = surface.sample_surface(model, [2, 3], 8)
  qpos = np.tile(data.qpos, (2, 1))
  with pytest.raises(ValueError, match=r"front.*side.*wrist"):
    kinematic.recorded_flow(model, qpos, points, "nope", 32, 24)
  with pytest.raises(ValueError, match=r"qpos: expected shape \[T, nq=23\], got \(2, 24\)"):
    kinematic.recorded_flow(model, np.zeros((2, 24)), points, "front", 32, 24)
  bad = qpos.copy()
  bad[1, 4] = np.nan
  with pytest.raises(ValueError, match="qpos: expected finite values, got nan at frame 1, index 4"):
    kinematic.body_poses_cpu(model, bad)
  with pytest.raises(ValueError, match="backend"):
    kinematic.recorded_flow(model, qpos, points, "front", 32, 24, backend="gpu")
  with pytest.raises(ValueError, match="depth"):
    kinematic.recorded_flow(model, qpos, points, "front", 32, 24, depth="zbuffer")
  with pytest.raises(ValueError, match=r"depth_buffer: expected shape \(2, 24, 32\).*got \(2, 32, 24\)"):
    kinematic.recorded_flow(model, qpos, points, "front", 32, 24, depth_buffer=np.ones((2, 32, 24)))
  K = camera.intrinsics_from_fovy(60, 32, 24)
  world = np.zeros((2, 8, 3))
  with pytest.raises(ValueError, match=r"world_points: expected shape \[T, N, 3\]"):
    kinematic.kinematic_flow(K, np.eye(4), world[..., :2], points.category, width=32, height=24)
  with pytest.raises(ValueError, match=r"category: expected shape \[N\]"):
    kinematic.kinematic_flow(K, np.eye(4), world, np.zeros(7, np.int8), width=32, height=24)
  with pytest.raises(ValueError, match=r"depth_buffer: expected shape \[T, H, W\] = \(2, 24, 32\)"):
    kinematic.kinematic_flow(K, np.eye(4), world, points.category, width=32, height=24,
                             depth_buffer=np.zeros((2, 32, 24)))
  with pytest.raises(ValueError, match="T_CW"):
    kinematic.kinematic_flow(K, np.eye(4)[None].repeat(3, 0), world, points.category, width=32, height=24)
  world[1, 2, 0] = np.inf
  with pytest.raises(ValueError, match="world_points: expected finite values.*frame 1, point 2"):
    kinematic.kinematic_flow(K, np.eye(4), world, points.category, width=32, height=24)
  with pytest.raises(ValueError, match="batching"):
    kinematic.body_poses_mjx(mjx.put_model(model), qpos, batching="pmap")
