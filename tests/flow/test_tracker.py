"""The weight-free fallback tracker (flow/tracker.py): Lucas-Kanade against a known affine drift and an
occluder, the coordinate convention, bad inputs, and the grid tracker on a rendered MuJoCo arm."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from hydra0_jax.data.synth.arm import ROBOT_ROOT, arm_scene
from hydra0_jax.flow import tracker
from hydra0_jax.flow import video as vd


# ------------------------------------------------------------------------------------ Lucas-Kanade


def _textured_video(rng, t, height, width, occluder=None, t_occ=None):
  """Smooth noise under a small per-frame affine drift; returns the video and the texture -> frame maps."""
  margin = 24
  texture = gaussian_filter(rng.standard_normal((height + 2 * margin, width + 2 * margin)), 2.0)
  texture = ((texture - texture.min()) / np.ptp(texture) * 255).astype(np.float32)
  maps, frames = [], []
  angle, scale, shift = 0.0, 1.0, np.array([-margin, -margin], np.float64)
  for step in range(t):
    if step:
      angle += rng.uniform(-0.01, 0.01)
      scale *= 1 + rng.uniform(-0.01, 0.01)
      shift += rng.uniform(-1.2, 1.2, 2)
    a = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    m = np.concatenate([a, shift[:, None]], 1)  # OpenCV (integer-centred) texture -> frame
    frame = cv2.warpAffine(texture, m.astype(np.float32), (width, height), flags=cv2.INTER_LINEAR)
    frames.append(np.repeat(np.clip(frame + 0.5, 0, 255).astype(np.uint8)[..., None], 3, -1))
    maps.append(m)
  video = np.stack(frames)
  if occluder is not None:
    r0, r1, c0, c1 = occluder
    video[t_occ:, r0:r1, c0:c1] = 128  # a flat grey square
  return video, maps


def _ground_truth(query, maps):
  """Our pixels: into OpenCV's frame (-0.5), back to texture coordinates, forward with each map."""
  a0, b0 = maps[0][:, :2], maps[0][:, 2]
  texture_pts = np.linalg.solve(a0, (query - 0.5 - b0).T).T
  return np.stack([texture_pts @ m[:, :2].T + m[:, 2] + 0.5 for m in maps])


def test_lucas_kanade_recovers_affine_drift_and_occlusion():
  rng = np.random.default_rng(10)
  t, height, width, t_occ = 6, 80, 112, 3
  r0, r1, c0, c1 = 16, 64, 24, 72
  video, maps = _textured_video(rng, t, height, width, (r0, r1, c0, c1), t_occ)
  query = vd.grid_points(height, width, 16, 20) + rng.uniform(-1, 1, (320, 2))
  flow = tracker.track_lucas_kanade(video, query)
  assert (flow.width, flow.height) == (width, height)
  truth = _ground_truth(query, maps)
  tracks, visible = np.asarray(flow.tracks, np.float64), np.asarray(flow.visible)
  np.testing.assert_allclose(tracks[0], query, atol=1e-4)
  u, v = truth[..., 0], truth[..., 1]
  depth = np.minimum.reduce([u - c0, c1 - u, v - r0, r1 - v])  # > 0 inside the square
  # Far from the square (beyond the coarse pyramid levels' reach) and from the image border.
  far = (depth < -20).all(0) & (u > 8).all(0) & (u < width - 8).all(0) & (v > 8).all(0) & (v < height - 8).all(0)
  assert far.sum() >= 10 and visible[:, far].all()
  error = np.linalg.norm(tracks - truth, axis=-1)
  assert np.median(error[1:, far]) < 0.3 and np.percentile(error[1:, far], 90) < 0.6
  # Covered at t_occ with the whole 21 px window inside the square: lost then, and never seen again.
  # FB can be fooled when a drifting point settles on the square's edge, so allow a few misses.
  covered = depth[t_occ] > 11
  assert covered.sum() >= 15
  lost = ~visible[t_occ:, covered].any(0)
  assert lost.mean() >= 0.9
  assert visible[:t_occ - 1, covered].all()  # before the square, they were tracked
  # Lost tracks hold their last visible position.
  for k in np.flatnonzero(~visible[-1]):
    last = np.flatnonzero(visible[:, k]).max()
    np.testing.assert_array_equal(tracks[last:, k], np.broadcast_to(tracks[last, k], tracks[last:, k].shape))


def test_lucas_kanade_coordinate_convention_and_bad_inputs(monkeypatch):
  rng = np.random.default_rng(11)
  video, _ = _textured_video(rng, 3, 40, 48)
  query = rng.uniform(10, 30, (6, 2))
  calls = []
  real = cv2.calcOpticalFlowPyrLK
  def spy(prev, nxt, pts, *args, **kwargs):
    out = real(prev, nxt, pts, *args, **kwargs)
    calls.append((pts.reshape(-1, 2).copy(), out[0].reshape(-1, 2).copy()))
    return out
  monkeypatch.setattr(cv2, "calcOpticalFlowPyrLK", spy)
  flow = tracker.track_lucas_kanade(video, query)
  # OpenCV sees our points - 0.5 and its answers come back + 0.5.
  np.testing.assert_allclose(calls[0][0], query - 0.5, atol=1e-5)
  assert np.asarray(flow.visible)[1].all()
  np.testing.assert_allclose(np.asarray(flow.tracks)[1], calls[0][1] + 0.5, atol=1e-5)
  outside = tracker.track_lucas_kanade(video, np.array([[-1.0, 5.0], [5.0, 40.0], [20.0, 20.0]]))
  np.testing.assert_array_equal(np.asarray(outside.visible)[0], [False, False, True])
  with pytest.raises(ValueError, match="video: expected uint8"):
    tracker.track_lucas_kanade(video.astype(np.float32), query)
  with pytest.raises(ValueError, match=r"query_uv: expected shape \[N, 2\]"):
    tracker.track_lucas_kanade(video, query[:, :1])
  with pytest.raises(ValueError, match="query_uv: expected finite"):
    tracker.track_lucas_kanade(video, np.array([[np.nan, 1.0]]))
  with pytest.raises(ValueError, match="masks: expected keys"):
    tracker.track_video(video, grid=(2, 2), masks={"robot": None})


# ------------------------------------------------------------------------------------ end to end


def test_track_video_on_rendered_arm():
  model, data = arm_scene()
  height, width, t = 64, 96, 6
  j1 = model.joint("j1").qposadr[0]
  renderer = mujoco.Renderer(model, height, width)
  try:
    frames = []
    for step in range(t):
      data.qpos[j1] = 0.05 * step  # swing the arm about its base
      mujoco.mj_forward(model, data)
      renderer.update_scene(data, camera="front")
      frames.append(renderer.render().copy())
      if step == 0:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="front")
        segmentation = renderer.render().copy()
        renderer.disable_segmentation_rendering()
  finally:
    renderer.close()
  is_geom = segmentation[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
  geom = np.where(is_geom, segmentation[..., 0], 0)
  robot = is_geom & (model.body_rootid[model.geom_bodyid[geom]] == model.body(ROBOT_ROOT).id)
  assert robot.any()
  flow = tracker.track_video(np.stack(frames), grid=(16, 24), masks={"embodiment": robot})
  category = np.asarray(flow.category)
  tracks = np.asarray(flow.tracks)
  assert (category == 1).sum() >= 5 and (category == 0).sum() >= 100 and not (category == 2).any()
  moved = np.linalg.norm(tracks[-1] - tracks[0], axis=-1)  # lost tracks hold their last position
  assert np.median(moved[category == 1]) > 1.0
  assert np.median(moved[category == 1]) > 10 * np.median(moved[category == 0])
