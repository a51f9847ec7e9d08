"""Tests for hydra0_jax.eval.tracking: a synthetic video of textured squares moving on a static textured
background, rendered in numpy with known exact (integer) trajectories, tracked by the Lucas-Kanade
fallback; the EPE of a copy whose object square jumps by a known offset must be that offset."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from hydra0_jax.eval import tracking
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, SCENE

T, H, W, SIDE = 10, 128, 160, 36
# Top-left corners (x, y) at frame 0 and the per-frame step, in pixels (kept apart, inside the image).
SQUARES = {EMBODIMENT: ((8, 8), (2, 1)), OBJECT: ((100, 70), (-1, 2))}
INTERIOR = (12, 18, 24)  # query offsets inside a square: its texture fills the 21-pixel LK window


def _texture(rng, h, w):
  """Smooth random texture with strong gradients (what LK needs), uint8."""
  tex = gaussian_filter(rng.normal(size=(h, w, 3)), sigma=(1.2, 1.2, 0))
  tex = (tex - tex.min()) / (tex.max() - tex.min())
  return np.rint(tex * 255).astype(np.uint8)


def _corners(category, offset=(0, 0)):
  """[T, 2] integer top-left corners; `offset` is added from frame 1 on (a jump after the query frame)."""
  start, step = (np.asarray(v) for v in SQUARES[category])
  corners = start[None] + np.arange(T)[:, None] * step[None]
  corners[1:] += np.asarray(offset)
  return corners


def render(offsets=None, seed=0):
  rng = np.random.default_rng(seed)
  background = _texture(rng, H, W)
  textures = {c: _texture(rng, SIDE, SIDE) for c in SQUARES}
  video = np.repeat(background[None], T, axis=0)
  for c in SQUARES:
    for t, (x, y) in enumerate(_corners(c, (offsets or {}).get(c, (0, 0)))):
      video[t, y:y + SIDE, x:x + SIDE] = textures[c]
  return video


def ground_truth():
  """Reference flow: a 3x3 grid inside each square (exact pixel-centre trajectories) plus scene points."""
  tracks, category = [], []
  for c in SQUARES:
    corners = _corners(c)
    for dy in INTERIOR:
      for dx in INTERIOR:
        tracks.append(corners + np.asarray([dx + 0.5, dy + 0.5]))
        category.append(c)
  for u, v in ((140.5, 10.5), (20.5, 110.5)):  # static background points
    tracks.append(np.tile([u, v], (T, 1)))
    category.append(SCENE)
  tracks = np.stack(tracks, axis=1).astype(np.float32)  # [T, N, 2]
  return tracks, np.ones(tracks.shape[:2], bool), np.asarray(category, np.int8)


def test_track_video_follows_known_trajectories():
  video = render()
  gt_tracks, _, _ = ground_truth()
  tracks, visible = tracking.track_video(video, gt_tracks[0])
  assert tracks.shape == gt_tracks.shape and tracks.dtype == np.float32
  assert visible.shape == gt_tracks.shape[:2]
  assert visible.all()
  np.testing.assert_allclose(tracks, gt_tracks, atol=0.1)
  np.testing.assert_array_equal(tracks[0], gt_tracks[0])  # the query frame is the query


def test_tracker_floor_is_small_and_counts_exclude_invisible():
  video = render()
  gt_tracks, gt_visible, category = ground_truth()
  n_per = len(INTERIOR) ** 2
  # Point 0 (embodiment) is invisible at frame 0: not tracked, not scored, even with absurd positions.
  # Point n_per (object) is occluded in the reference from frame 5 on: those point-frames do not count.
  gt_visible[0, 0] = False
  gt_tracks[1:, 0] += 50.0
  gt_visible[5:, n_per] = False
  gt_tracks[5:, n_per] += 50.0
  floor = tracking.tracker_floor(video, gt_tracks, gt_visible, category)
  emb, obj = floor.scores["embodiment"], floor.scores["object"]
  assert float(emb.epe) < 0.1 and float(obj.epe) < 0.1  # the floor: LK is near exact on integer motion
  assert int(emb.count) == (n_per - 1) * (T - 1) and int(emb.points) == n_per - 1
  assert int(obj.count) == n_per * (T - 1) - (T - 5) and int(obj.points) == n_per
  np.testing.assert_allclose(float(emb.epe_480p), float(emb.epe) * 480 / H, rtol=1e-6)
  expected_queried = category != SCENE
  expected_queried[0] = False
  np.testing.assert_array_equal(floor.queried, expected_queried)
  assert not floor.visible[:, ~expected_queried].any()
  # The tracked positions are reported: the occluded point's are real, not the reference's +50.
  np.testing.assert_allclose(floor.tracks[5:, n_per], gt_tracks[5:, n_per] - 50.0, atol=0.1)


def test_flow_epe_measures_a_known_offset():
  offset = np.asarray([3, -2])
  gt_video = render()
  generated = render(offsets={OBJECT: tuple(offset)})  # same frame 0; the object jumps at frame 1
  np.testing.assert_array_equal(generated[0], gt_video[0])
  gt_tracks, gt_visible, category = ground_truth()
  result = tracking.flow_epe(generated, gt_tracks, gt_visible, category)
  assert float(result.scores["embodiment"].epe) < 0.1  # this square moved as commanded
  assert float(result.scores["object"].epe) == pytest.approx(np.hypot(*offset), abs=0.1)
  # The tracker did follow the generated object: its tracks are the reference plus the offset.
  obj = np.flatnonzero(category == OBJECT)
  np.testing.assert_allclose(result.tracks[1:, obj], gt_tracks[1:, obj] + offset, atol=0.1)
  # A custom pool over every category: scene points are tracked too and sit still.
  everything = tracking.flow_epe(generated, gt_tracks, gt_visible, category,
                                 categories={"scene": SCENE, "all": (SCENE, EMBODIMENT, OBJECT)})
  assert everything.queried.all() and float(everything.scores["scene"].epe) < 0.1
  n_obj, n_all = len(obj), len(category)
  mean_all = float(everything.scores["all"].epe)
  assert float(everything.scores["scene"].epe) < mean_all < float(result.scores["object"].epe)
  assert mean_all == pytest.approx(n_obj / n_all * np.hypot(*offset), abs=0.1)


def test_flow_epe_bad_inputs():
  video = render()
  gt_tracks, gt_visible, category = ground_truth()
  with pytest.raises(ValueError, match=r"flow_epe: video: expected uint8 \[T, H, W, 3\], got float32"):
    tracking.flow_epe(video.astype(np.float32), gt_tracks, gt_visible, category)
  with pytest.raises(ValueError, match=r"flow_epe: gt_tracks: expected \[T, N, 2\] with the video's T = 10"):
    tracking.flow_epe(video, gt_tracks[:4], gt_visible[:4], category)
  with pytest.raises(ValueError, match=r"flow_epe: category: expected integers of shape \(20,\)"):
    tracking.flow_epe(video, gt_tracks, gt_visible, category[:3])
  with pytest.raises(ValueError, match="flow_epe: visible: expected bool"):
    tracking.flow_epe(video, gt_tracks, gt_visible.astype(np.uint8), category)
  bad = gt_tracks.copy()
  bad[2, 3, 0] = np.nan
  with pytest.raises(ValueError, match="flow_epe: gt_tracks: expected finite coordinates, got 1 non-finite"):
    tracking.flow_epe(video, bad, gt_visible, category)
  with pytest.raises(ValueError, match="flow_epe: video: expected T >= 2 frames"):
    tracking.flow_epe(video[:1], gt_tracks[:1], gt_visible[:1], category)
