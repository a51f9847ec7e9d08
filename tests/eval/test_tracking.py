"""Tests for hydra0_jax.eval.tracking: a synthetic video of textured squares moving on a static textured
background, rendered in numpy with known exact (integer) trajectories, tracked by the Lucas-Kanade
fallback; the EPE of a copy whose object or gripper square jumps by a known offset must be that offset."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from hydra0_jax.eval import tracking
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, SCENE

T, H, W, SIDE = 10, 128, 160, 36
# name: (category, top-left corner (x, y) at frame 0, per-frame step) in pixels (kept apart, inside the
# image). The robot is two squares: its arm and its gripper (flagged end_effector).
SQUARES = {"arm": (EMBODIMENT, (8, 8), (2, 1)), "gripper": (EMBODIMENT, (8, 80), (1, 1)),
           "object": (OBJECT, (100, 70), (-1, 2))}
INTERIOR = (12, 18, 24)  # query offsets inside a square: its texture fills the 21-pixel LK window
N_PER = len(INTERIOR) ** 2  # tracks per square, in SQUARES order, then two scene points


def _texture(rng, h, w):
  """Smooth random texture with strong gradients (what LK needs), uint8."""
  tex = gaussian_filter(rng.normal(size=(h, w, 3)), sigma=(1.2, 1.2, 0))
  tex = (tex - tex.min()) / (tex.max() - tex.min())
  return np.rint(tex * 255).astype(np.uint8)


def _corners(name, offset=(0, 0)):
  """[T, 2] integer top-left corners; `offset` is added from frame 1 on (a jump after the query frame)."""
  _, start, step = SQUARES[name]
  corners = np.asarray(start)[None] + np.arange(T)[:, None] * np.asarray(step)[None]
  corners[1:] += np.asarray(offset)
  return corners


def render(offsets=None, seed=0):
  rng = np.random.default_rng(seed)
  background = _texture(rng, H, W)
  textures = {name: _texture(rng, SIDE, SIDE) for name in SQUARES}
  video = np.repeat(background[None], T, axis=0)
  for name in SQUARES:
    for t, (x, y) in enumerate(_corners(name, (offsets or {}).get(name, (0, 0)))):
      video[t, y:y + SIDE, x:x + SIDE] = textures[name]
  return video


def ground_truth():
  """Reference flow: a 3x3 grid inside each square (exact pixel-centre trajectories) plus scene points;
  (tracks, visible, category, end_effector: the gripper square's tracks)."""
  tracks, category, end_effector = [], [], []
  for name, (c, _, _) in SQUARES.items():
    corners = _corners(name)
    for dy in INTERIOR:
      for dx in INTERIOR:
        tracks.append(corners + np.asarray([dx + 0.5, dy + 0.5]))
        category.append(c)
        end_effector.append(name == "gripper")
  for u, v in ((140.5, 10.5), (70.5, 110.5)):  # static background points
    tracks.append(np.tile([u, v], (T, 1)))
    category.append(SCENE)
    end_effector.append(False)
  tracks = np.stack(tracks, axis=1).astype(np.float32)  # [T, N, 2]
  return tracks, np.ones(tracks.shape[:2], bool), np.asarray(category, np.int8), np.asarray(end_effector)


def test_track_video_follows_known_trajectories():
  video = render()
  gt_tracks, *_ = ground_truth()
  tracks, visible = tracking.track_video(video, gt_tracks[0])
  assert tracks.shape == gt_tracks.shape and tracks.dtype == np.float32
  assert visible.shape == gt_tracks.shape[:2]
  assert visible.all()
  np.testing.assert_allclose(tracks, gt_tracks, atol=0.1)
  np.testing.assert_array_equal(tracks[0], gt_tracks[0])  # the query frame is the query


def test_tracker_floor_is_small_and_counts_exclude_invisible():
  video = render()
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  first_object = 2 * N_PER
  # Point 0 (the arm) is invisible at frame 0: not tracked, not scored, even with absurd positions.
  # The first object point is occluded in the reference from frame 5 on: those point-frames do not count.
  gt_visible[0, 0] = False
  gt_tracks[1:, 0] += 50.0
  gt_visible[5:, first_object] = False
  gt_tracks[5:, first_object] += 50.0
  floor = tracking.tracker_floor(video, gt_tracks, gt_visible, category, end_effector=end_effector)
  assert list(floor.scores) == ["gripper", "robot", "object"]
  grip, robot, obj = floor.scores["gripper"], floor.scores["robot"], floor.scores["object"]
  assert max(float(grip.epe), float(robot.epe), float(obj.epe)) < 0.1  # LK is near exact on integer motion
  assert int(grip.count) == N_PER * (T - 1) and int(grip.points) == N_PER
  assert int(robot.count) == (2 * N_PER - 1) * (T - 1) and int(robot.points) == 2 * N_PER - 1
  assert int(obj.count) == N_PER * (T - 1) - (T - 5) and int(obj.points) == N_PER
  np.testing.assert_allclose(float(robot.epe_480p), float(robot.epe) * 480 / H, rtol=1e-6)
  expected_queried = category != SCENE
  expected_queried[0] = False
  np.testing.assert_array_equal(floor.queried, expected_queried)
  assert not floor.visible[:, ~expected_queried].any()
  # The tracked positions are reported: the occluded point's are real, not the reference's +50.
  np.testing.assert_allclose(floor.tracks[5:, first_object], gt_tracks[5:, first_object] - 50.0, atol=0.1)


def test_flow_epe_measures_a_known_offset():
  offset, jump = np.asarray([3, -2]), np.asarray([2, 2])
  gt_video = render()
  # Same frame 0; from frame 1 the object and the gripper jump, the arm moves as commanded.
  generated = render(offsets={"object": tuple(offset), "gripper": tuple(jump)})
  np.testing.assert_array_equal(generated[0], gt_video[0])
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  result = tracking.flow_epe(generated, gt_tracks, gt_visible, category, end_effector=end_effector)
  assert float(result.scores["gripper"].epe) == pytest.approx(np.hypot(*jump), abs=0.1)
  # The robot pools the arm (exact) and the gripper: half its points, so half the gripper's error.
  assert float(result.scores["robot"].epe) == pytest.approx(np.hypot(*jump) / 2, abs=0.1)
  assert float(result.scores["object"].epe) == pytest.approx(np.hypot(*offset), abs=0.1)
  # Without flags (data written before them): robot and object only, the same values.
  unflagged = tracking.flow_epe(generated, gt_tracks, gt_visible, category)
  assert list(unflagged.scores) == ["robot", "object"]
  for pool in ("robot", "object"):
    np.testing.assert_allclose(float(unflagged.scores[pool].epe), float(result.scores[pool].epe), rtol=1e-6)
  # The tracker did follow the generated object: its tracks are the reference plus the offset.
  obj = np.flatnonzero(category == OBJECT)
  np.testing.assert_allclose(result.tracks[1:, obj], gt_tracks[1:, obj] + offset, atol=0.1)
  # A custom pool over every category: scene points are tracked too and sit still.
  everything = tracking.flow_epe(generated, gt_tracks, gt_visible, category,
                                 categories={"scene": SCENE, "all": (SCENE, EMBODIMENT, OBJECT)})
  assert everything.queried.all() and float(everything.scores["scene"].epe) < 0.1
  n_all = len(category)
  mean_all = float(everything.scores["all"].epe)
  assert mean_all == pytest.approx(N_PER / n_all * (np.hypot(*offset) + np.hypot(*jump)), abs=0.1)


def test_window_epe_flat_keys_and_references():
  offset = np.asarray([3, -2])
  gt_video = render()
  generated = render(offsets={"object": tuple(offset)})
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  gt_visible[:, N_PER:2 * N_PER] = False  # the gripper is never visible: an empty pool, None
  record = tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, end_effector=end_effector)
  pools = ("gripper", "robot", "object")
  assert set(record) == {f"{tag}{kind}_{pool}" for tag in ("", "floor_", "static_") for kind in ("epe", "epe480")
                         for pool in pools}
  assert all(record[f"{tag}epe{kind}_gripper"] is None for tag in ("", "floor_", "static_") for kind in ("", "480"))
  assert record["epe_object"] == pytest.approx(np.hypot(*offset), abs=0.1)
  assert record["epe480_object"] == pytest.approx(record["epe_object"] * 480 / H, rel=1e-6)
  assert record["floor_epe_object"] < 0.1 and record["floor_epe_robot"] < 0.1 and record["epe_robot"] < 0.1
  # The static reference: every visible point-frame's distance from its frame-0 position, in a loop.
  for pool, members in (("robot", np.flatnonzero(category == EMBODIMENT)[:N_PER]), ("object", np.flatnonzero(
      category == OBJECT))):
    distances = [np.hypot(*(gt_tracks[t, n] - gt_tracks[0, n])) for t in range(1, T) for n in members]
    assert record[f"static_epe_{pool}"] == pytest.approx(np.mean(distances), rel=1e-5)
  with pytest.raises(ValueError, match=r"window_epe: gt_video: expected the generated video's shape"):
    tracking.window_epe(generated, gt_video[:, :64], gt_tracks, gt_visible, category)


def test_evaluator_epe_means_and_per_window_values():
  """train/evaluate.py's `_flow_epe`: per window `window_epe`, the mean over the windows that have a pool,
  the per-window lists (None where a window lacks it: here a window of a corpus without flags)."""
  from hydra0_jax.train import evaluate

  gt_video = render()
  generated = np.stack([render(offsets={"object": (3, -2), "gripper": (2, 2)}), render(offsets={"object": (1, 1)})])
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  flows = [dict(tracks=gt_tracks, visible=gt_visible, category=category, end_effector=end_effector),
           dict(tracks=gt_tracks, visible=gt_visible, category=category, end_effector=None)]
  out = evaluate._flow_epe("val", generated, np.stack([gt_video, gt_video]), flows)
  first = tracking.window_epe(generated[0], gt_video, gt_tracks, gt_visible, category, end_effector=end_effector)
  second = tracking.window_epe(generated[1], gt_video, gt_tracks, gt_visible, category)
  assert "gripper" not in "".join(second) and set(second) < set(first)
  assert set(out) == {f"val/{k}" for k in first} | {f"val/{k}_windows" for k in first}
  for key in first:
    assert out[f"val/{key}_windows"] == [first[key], second.get(key)]
    expected = first[key] if key not in second else (first[key] + second[key]) / 2
    assert out[f"val/{key}"] == pytest.approx(expected, rel=1e-12)
  assert out["val/epe480_gripper"] == pytest.approx(np.hypot(2, 2) * 480 / H, abs=0.5)
  assert out["val/epe480_object"] == pytest.approx((np.hypot(3, -2) + np.hypot(1, 1)) / 2 * 480 / H, abs=0.5)


def test_flow_epe_bad_inputs():
  video = render()
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  with pytest.raises(ValueError, match=r"flow_epe: video: expected uint8 \[T, H, W, 3\], got float32"):
    tracking.flow_epe(video.astype(np.float32), gt_tracks, gt_visible, category)
  with pytest.raises(ValueError, match=r"flow_epe: gt_tracks: expected \[T, N, 2\] with the video's T = 10"):
    tracking.flow_epe(video, gt_tracks[:4], gt_visible[:4], category)
  with pytest.raises(ValueError, match=r"flow_epe: category: expected integers of shape \(29,\)"):
    tracking.flow_epe(video, gt_tracks, gt_visible, category[:3])
  with pytest.raises(ValueError, match="flow_epe: visible: expected bool"):
    tracking.flow_epe(video, gt_tracks, gt_visible.astype(np.uint8), category)
  bad = gt_tracks.copy()
  bad[2, 3, 0] = np.nan
  with pytest.raises(ValueError, match="flow_epe: gt_tracks: expected finite coordinates, got 1 non-finite"):
    tracking.flow_epe(video, bad, gt_visible, category)
  with pytest.raises(ValueError, match="flow_epe: video: expected T >= 2 frames"):
    tracking.flow_epe(video[:1], gt_tracks[:1], gt_visible[:1], category)
  with pytest.raises(ValueError, match=r"flow_epe: end_effector: expected bool of shape \(29,\)"):
    tracking.flow_epe(video, gt_tracks, gt_visible, category, end_effector=end_effector[:3])


def _dense_flows(offsets=None):
  """AllTracker-style flows from frame 0 `[T, 2, H, W]` of `render(offsets)`: each square's frame-0 pixels
  move with its corner, the background stays."""
  flows = np.zeros((T, 2, H, W), np.float32)
  for name in SQUARES:
    corners = _corners(name, (offsets or {}).get(name, (0, 0)))
    x0, y0 = corners[0]
    flows[:, :, y0:y0 + SIDE, x0:x0 + SIDE] = (corners - corners[0]).astype(np.float32)[:, :, None, None]
  return flows


def test_imported_tracks_cotracker_and_alltracker_files(tmp_path):
  """`ImportedTracks`: the generated video's CoTracker tracks of the queried points (CoTracker's pixel
  convention, half a pixel off ours) and the ground truth's AllTracker flows sampled at the queries give the
  EPE of what the files say, exactly: no tracker noise is left between a file and the score."""
  offset = np.asarray([3.0, -2.0])
  gt_video, generated = render(), render(offsets={"object": (3, -2)})
  gt_tracks, gt_visible, category, end_effector = ground_truth()
  moved = gt_tracks.copy()
  moved[1:, category == OBJECT] += offset
  queried = category != SCENE  # the points in a pool (all visible at frame 0): the file tracks those only
  moved = moved[:, queried]
  np.savez(tmp_path / "w0.generated.npz", tracks=moved[None] - 0.5, visibility=np.ones((1,) + moved.shape[:2], bool))
  np.savez(tmp_path / "w0.gt.npz", flows=_dense_flows(), visconf=np.ones((T, 2, H, W), np.float32))
  tracker = tracking.make_tracker(str(tmp_path))
  record = tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, end_effector=end_effector,
                               tracker=tracker, name="w0.")
  assert record["epe_object"] == pytest.approx(np.hypot(*offset), abs=1e-5)
  assert record["epe_gripper"] == pytest.approx(0.0, abs=1e-5) and record["epe_robot"] == pytest.approx(0.0, abs=1e-5)
  for pool in ("gripper", "robot", "object"):  # the dense flows are the exact motion of the squares
    assert record[f"floor_epe_{pool}"] == pytest.approx(0.0, abs=1e-4)
  # The fallback tracker on the same pair agrees to its own error.
  lk = tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, end_effector=end_effector)
  assert lk["epe_object"] == pytest.approx(record["epe_object"], abs=0.1)
  assert isinstance(tracking.make_tracker(""), tracking.LucasKanade)
  # Bad input names the file and what it expected.
  with pytest.raises(ValueError, match=r"w1.generated.npz: expected the tracks of video 'w1.generated'"):
    tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, tracker=tracker, name="w1.")
  np.savez(tmp_path / "w2.generated.npz", tracks=moved[:, :5] - 0.5, visibility=np.ones((T, 5), bool))
  with pytest.raises(ValueError, match=r"w2.generated.npz: tracks: expected \[T, N, 2\] = \[10, 27, 2\]"):
    tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, tracker=tracker, name="w2.")
  np.savez(tmp_path / "w3.generated.npz", tracks=moved + 5.0, visibility=np.ones(moved.shape[:2], bool))
  with pytest.raises(ValueError, match=r"w3.generated.npz: tracks\[0\]: expected the queried points"):
    tracking.window_epe(generated, gt_video, gt_tracks, gt_visible, category, tracker=tracker, name="w3.")
  with pytest.raises(ValueError, match="tracks folder .*nowhere: expected a folder"):
    tracking.make_tracker(str(tmp_path / "nowhere"))
