"""Resampling, window cutting, the static / frozen-gripper / caption filters and the window index,
against numpy float64 references written from the definitions and hand-computed statistics."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp
from test_layout import random_episode, random_quaternions

from hydra0_jax.data import actions, layout, windows
from hydra0_jax.flow.tracks import ActionFlow


def motion_episode(rng, episode_id, *, steps, category, visible=None, t=17, fps=16.0, caption="fold the towel",
                   embodiment="arm7", width=32, height=24) -> layout.Episode:
  """Tracks moving by `steps[n]` px per frame along u (so a window of L frames has path (L-1) * step)."""
  steps, category = np.asarray(steps, np.float64), np.asarray(category, np.int8)
  n = len(steps)
  start = np.stack([np.full(n, 2.0), rng.uniform(2, height - 2, n)], -1)
  tracks = start[None] + np.arange(t)[:, None, None] * np.stack([steps, np.zeros(n)], -1)[None]
  visible = np.ones((t, n), bool) if visible is None else visible
  flow = ActionFlow.create(tracks.astype(np.float32), visible, category, width=width, height=height)
  camera = layout.CameraData(K=np.array([[20.0, 0, width / 2], [0, 20.0, height / 2], [0, 0, 1]]), T_CW=np.eye(4),
                             flow=flow, query_points=tracks[0].astype(np.float32),
                             video=rng.integers(0, 256, (t, height, width, 3), dtype=np.uint8))
  pose = np.concatenate([rng.normal(size=(t, 1, 3)), random_quaternions(rng, (t, 1))], -1)
  states = layout.States(qpos=rng.normal(size=(t, 3)), joint_targets=rng.normal(size=(t, 2)), ee_pose=pose,
                         gripper=rng.uniform(size=(t, 1)), ee_names=("ee",))
  return layout.Episode(episode_id=episode_id, embodiment_id=embodiment, task_id="fold", caption=caption, fps=fps,
                        states=states, cameras={"front": camera})


def dataset(root, episodes, *, fps=16.0, embodiments=None):
  layout.write_manifest(root, layout.Manifest(
      name="toy", fps=fps, resolution=(32, 24), cameras=("front",), license="MIT",
      embodiments=embodiments or {"arm7": "single arm"},
      splits={"train": [e.episode_id for e in episodes[:-1]], "val": [episodes[-1].episode_id], "test": []}))
  for episode in episodes:
    layout.write_episode(root, episode, lossless=True)
  return root


def _nearest_reference(num_frames, src_fps, dst_fps):
  """Source frame nearest in time to each target frame j / dst_fps inside the source span (ties: later)."""
  count = sum(1 for j in range(10_000) if j / dst_fps <= (num_frames - 1) / src_fps + 1e-12)
  times = np.arange(num_frames) / src_fps
  return np.array([num_frames - 1 - np.argmin(np.abs(times - j / dst_fps)[::-1]) for j in range(count)])


# ----------------------------------------------------------------------------------------- resample


def test_window_starts_and_positions():
  assert windows.window_starts(170, 81) == [0, 81]  # 8 frames of remainder dropped
  assert windows.window_starts(162, 81) == [0, 81]
  assert windows.window_starts(80, 81) == []
  for t, src, dst in ((20, 30.0, 16.0), (81, 15.0, 16.0), (33, 16.0, 16.0), (100, 60.0, 16.0)):
    position = windows.resample_positions(t, src, dst)
    np.testing.assert_array_equal(np.floor(position + 0.5), _nearest_reference(t, src, dst))
  assert windows.target_size(640, 480, 240) == (320, 240)
  assert windows.target_size(480, 854, 240) == (240, 428)  # portrait; long side rounded to even
  assert windows.target_size(64, 48, (20, 10)) == (20, 10)
  with pytest.raises(ValueError, match="size: expected"):
    windows.target_size(64, 48, (20, 0))


def test_resample_episode_nearest_and_downscale():
  rng = np.random.default_rng(0)
  episode = random_episode(rng, t=20, width=32, height=24)
  episode.fps = 30.0
  out = windows.resample_episode(episode, fps=16.0, size=(16, 12))
  index = _nearest_reference(20, 30.0, 16.0)
  assert out.fps == 16.0 and out.num_frames == len(index) == 11
  for name, source in episode.cameras.items():
    got = out.cameras[name]
    blocks = source.video[index].reshape(len(index), 12, 2, 16, 2, 3).astype(np.float64).mean(axis=(2, 4))
    assert np.abs(got.video.astype(np.float64) - blocks).max() <= 0.5 + 1e-9  # INTER_AREA = 2x2 mean
    np.testing.assert_allclose(np.asarray(got.flow.tracks), np.asarray(source.flow.tracks)[index] * 0.5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(got.flow.visible), np.asarray(source.flow.visible)[index])
    assert (got.flow.width, got.flow.height) == (16, 12)
    K = source.K.copy()
    K[:2] *= 0.5
    np.testing.assert_allclose(got.K, K)
    np.testing.assert_array_equal(got.T_CW, source.T_CW[index])
    # Nearest pixel centre: target pixel i covers source rows 2i, 2i+1 and its centre lies in row 2i+1.
    np.testing.assert_array_equal(got.depth, source.depth[index][:, 1::2, 1::2])
    np.testing.assert_array_equal(got.segmentation, source.segmentation[index][:, 1::2, 1::2])
    np.testing.assert_allclose(got.query_points, source.query_points * 0.5)
    assert got.latents == {}  # latents cannot follow a resampling
  np.testing.assert_array_equal(out.states.qpos, episode.states.qpos[index])
  np.testing.assert_allclose(out.states.ee_action, actions.relative_ee_action(episode.states.ee_pose[index],
                                                                            episode.states.gripper[index]))
  same = windows.resample_episode(episode)
  np.testing.assert_array_equal(same.cameras["front"].video, episode.cameras["front"].video)
  assert list(same.cameras["front"].latents) == ["wan2.1_vae"]
  part = windows.resample_episode(episode, fps=16.0, start=3, length=5)
  np.testing.assert_array_equal(part.cameras["wrist"].video[:, :, :, 0],
                                windows.resample_episode(episode, fps=16.0).cameras["wrist"].video[3:8, :, :, 0])
  with pytest.raises(ValueError, match=r"expected inside \[0, 11\)"):
    windows.resample_episode(episode, fps=16.0, start=8, length=5)


def test_resample_states_linear():
  rng = np.random.default_rng(1)
  t = 25
  episode = random_episode(rng, t=t, cameras=("front",))
  episode.fps = 30.0
  # A smooth rotation, so that consecutive quaternions are close (nlerp ~ slerp).
  rotations = Rotation.from_rotvec(np.linspace(0, 1.5, t)[:, None] * np.array([0.3, -0.5, 0.8]))
  xyzw = rotations.as_quat()
  episode.states.ee_pose[:, 0, 3:] = xyzw[:, [3, 0, 1, 2]] * np.where(np.arange(t) % 3 == 0, -1, 1)[:, None]
  out = windows.resample_episode(episode, fps=16.0, states="linear")
  times, source = np.arange(out.num_frames) / 16.0, np.arange(t) / 30.0
  for column in range(9):
    np.testing.assert_allclose(out.states.qpos[:, column], np.interp(times, source, episode.states.qpos[:, column]))
  np.testing.assert_allclose(out.states.ee_pose[:, 1, :3], np.stack(
      [np.interp(times, source, episode.states.ee_pose[:, 1, k]) for k in range(3)], -1))
  slerp = Slerp(source, rotations)(times).as_quat()[:, [3, 0, 1, 2]]
  np.testing.assert_allclose(np.abs(np.sum(out.states.ee_pose[:, 0, 3:] * slerp, -1)), 1, atol=1e-5)
  tracks = np.asarray(episode.cameras["front"].flow.tracks, np.float64)
  want = np.stack([[np.interp(times, source, tracks[:, n, k]) for k in range(2)] for n in range(tracks.shape[1])])
  np.testing.assert_allclose(np.asarray(out.cameras["front"].flow.tracks), np.moveaxis(want, -1, 0), atol=1e-4)
  part = windows.resample_episode(episode, fps=16.0, states="linear", start=2, length=5)
  np.testing.assert_array_equal(np.asarray(part.cameras["front"].flow.tracks),
                                np.asarray(out.cameras["front"].flow.tracks)[2:7])
  np.testing.assert_array_equal(part.states.ee_pose, out.states.ee_pose[2:7])
  with pytest.raises(ValueError, match="states: expected 'nearest' or 'linear'"):
    windows.resample_episode(episode, fps=16.0, states="cubic")


# ------------------------------------------------------------------------------------------ filters


def _reference_statistics(tracks, visible, category, q=90.0, lowest_static_category=0):
  lengths, kept_all, kept_embodiment = [], [], []
  for n in range(tracks.shape[1]):
    pairs = [t for t in range(len(tracks) - 1) if visible[t, n] and visible[t + 1, n]]
    lengths.append(sum(np.linalg.norm(tracks[t + 1, n] - tracks[t, n]) for t in pairs))
    if pairs and category[n] >= lowest_static_category:
      kept_all.append(lengths[-1])
      if category[n] == 1:
        kept_embodiment.append(lengths[-1])
  pick = lambda v: np.percentile(v, q) if v else 0.0  # noqa: E731
  return pick(kept_all), pick(kept_embodiment), len(kept_all), len(kept_embodiment)


def test_motion_statistics_match_numpy():
  rng = np.random.default_rng(2)
  tracks = rng.uniform(0, 100, (5, 9, 40, 2)).astype(np.float32)
  visible = rng.random((5, 9, 40)) > 0.35
  category = rng.integers(-1, 3, 40).astype(np.int8)
  visible[1] = False  # a window with nothing observed
  visible[2, :, category == 1] = False  # a window whose embodiment tracks are all hidden
  stats = windows.motion_statistics(tracks, visible, category, 90.0)
  for w in range(5):
    want = _reference_statistics(tracks[w].astype(np.float64), visible[w], category)
    got = [stats[key][w] for key in ("static", "frozen_gripper", "static_tracks", "frozen_gripper_tracks")]
    np.testing.assert_allclose(got, want, rtol=2e-5)
  assert float(stats["static"][1]) == 0.0 and float(stats["frozen_gripper"][2]) == 0.0
  foreground = windows.motion_statistics(tracks, visible, category, 90.0, static_tracks="foreground")
  for w in range(5):
    want = _reference_statistics(tracks[w].astype(np.float64), visible[w], category, lowest_static_category=1)
    np.testing.assert_allclose([foreground["static"][w], foreground["static_tracks"][w]], [want[0], want[2]],
                               rtol=2e-5)


def test_static_filter_on_a_fixed_camera_scene(tmp_path):
  """A fixed camera over a static scene: the robot and the object are 3 of 40 tracks. Over all tracks the
  90th percentile is a scene track's 0 whether or not anything moves; over the foreground it tells the
  moving windows from the still one (and the frozen-gripper filter still catches a pushed-only object)."""
  rng = np.random.default_rng(5)
  category = [0] * 37 + [1, 1, 2]
  episodes = [
      motion_episode(rng, "robot_moves", steps=[0.0] * 37 + [1.0, 1.0, 0.0], category=category),
      motion_episode(rng, "object_moves", steps=[0.0] * 37 + [0.0, 0.0, 1.0], category=category),
      motion_episode(rng, "still", steps=[0.0] * 37 + [0.1, 0.1, 0.0], category=category),
  ]
  root = dataset(tmp_path, episodes)
  threshold = 50.0 * 24 / 480
  every = {r["episode_id"]: r["filters"] for r in windows.build_index(root, window=8, write=False)}
  assert all(f["static"]["statistic"] == 0.0 and not f["static"]["passed"] for f in every.values())
  records = windows.build_index(root, window=8, static_tracks="foreground")
  fore = {r["episode_id"]: r["filters"] for r in records}
  for name, want in (("robot_moves", np.percentile([7.0, 7.0, 0.0], 90)), ("object_moves", np.percentile(
      [0.0, 0.0, 7.0], 90)), ("still", np.percentile([0.7, 0.7, 0.0], 90))):
    assert fore[name]["static"]["statistic"] == pytest.approx(want, rel=1e-5)
    assert fore[name]["static"]["tracks"] == 3 and fore[name]["static"]["population"] == "foreground"
  assert [fore[n]["static"]["passed"] for n in ("robot_moves", "object_moves", "still")] == [True, True, False]
  assert fore["object_moves"]["static"]["threshold"] == threshold
  assert [r["episode_id"] for r in records if r["keep"]] == ["robot_moves", "robot_moves"]
  with open(os.path.join(root, windows.INDEX_META_FILE)) as f:
    assert json.load(f)["static_tracks"] == "foreground"
  with pytest.raises(ValueError, match="static_tracks: expected one of"):
    windows.build_index(root, static_tracks="moving")


def test_filters_in_the_index(tmp_path):
  rng = np.random.default_rng(3)
  n = 10
  scene_moving, embodiment = [1.0] * n, [1] * 3 + [0] * 7
  gaps = np.ones((17, n), bool)
  gaps[4, :] = False  # window 0 (frames 0-7) keeps pairs 0-1, 1-2, 2-3, 5-6, 6-7: 5 steps
  episodes = [
      motion_episode(rng, "moving", steps=[0.5] * n, category=embodiment, visible=gaps),  # 2.5 px: at the floor
      motion_episode(rng, "static", steps=[0.05] * n, category=embodiment),
      motion_episode(rng, "frozen", steps=[0.0] * 3 + [1.0] * 7, category=embodiment),
      motion_episode(rng, "scene_only", steps=scene_moving, category=[0] * n),
      motion_episode(rng, "no_caption", steps=scene_moving, category=embodiment, caption="  N/A "),
  ]
  records = windows.build_index(dataset(tmp_path, episodes), window=8, fps=16.0)
  # the episodes are read in threads: one thread gives the same records in the same order
  assert windows.build_index(tmp_path, window=8, fps=16.0, write=False, workers=1) == records
  by_id = {}
  for record in records:
    by_id.setdefault(record["episode_id"], []).append(record)
  assert {k: len(v) for k, v in by_id.items()} == {e.episode_id: 2 for e in episodes}  # 17 frames: 2 x 8
  threshold = 50.0 * 24 / 480  # 2.5 px at a 24 px short side
  moving = by_id["moving"]
  assert moving[0]["filters"]["static"]["statistic"] == pytest.approx(5 * 0.5)  # the gap removes 2 steps
  assert moving[1]["filters"]["static"]["statistic"] == pytest.approx(7 * 0.5)
  assert [r["keep"] for r in moving] == [True, True] and moving[0]["filters"]["static"]["threshold"] == threshold
  static = by_id["static"][0]["filters"]
  assert static["static"]["statistic"] == pytest.approx(7 * 0.05, rel=1e-5) and not static["static"]["passed"]
  frozen = by_id["frozen"][0]["filters"]
  # 90th percentile of (0, 0, 0, 7 x 7 px) passes the static filter; the embodiment tracks do not move.
  assert frozen["static"]["statistic"] == pytest.approx(np.percentile([0] * 3 + [7.0] * 7, 90), rel=1e-5)
  assert frozen["static"]["passed"] and not frozen["frozen_gripper"]["passed"]
  assert frozen["frozen_gripper"]["statistic"] == 0.0 and frozen["frozen_gripper"]["tracks"] == 3
  scene_only = by_id["scene_only"][0]["filters"]["frozen_gripper"]
  assert scene_only == dict(applicable=False, passed=True, statistic=None, threshold=threshold, tracks=0,
                            enabled=True)
  caption = by_id["no_caption"][0]["filters"]["caption"]
  assert not caption["passed"] and caption["matched"] == r"n/?a"
  assert [r["episode_id"] for r in records if r["keep"]] == ["moving", "moving", "scene_only", "scene_only"]
  # Only enabled filters decide; every verdict is still recorded.
  lenient = windows.build_index(tmp_path, window=8, fps=16.0, filters=("caption",), write=False)
  assert sum(r["keep"] for r in lenient) == 8
  assert all(not r["filters"]["static"]["enabled"] for r in lenient)
  assert not next(r for r in lenient if r["episode_id"] == "static")["filters"]["static"]["passed"]
  with pytest.raises(ValueError, match="filters: expected names from"):
    windows.build_index(tmp_path, filters=("blurry",))


def test_threshold_scales_with_resolution(tmp_path):
  rng = np.random.default_rng(4)
  assert windows.floor_threshold(832, 480) == 50.0 and windows.floor_threshold(1280, 720) == 75.0
  episodes = [motion_episode(rng, "slow", steps=[0.3] * 6, category=[1] * 6),  # 2.1 px per window
              motion_episode(rng, "quick", steps=[0.45] * 6, category=[1] * 6)]  # 3.15 px: above 2.5, below 50
  root = dataset(tmp_path, episodes)
  for size, scale in ((None, 1.0), ((640, 480), 20.0), (240, 10.0)):
    records = windows.build_index(root, window=8, fps=16.0, size=size, write=False)
    verdict = {r["episode_id"]: r["keep"] for r in records}
    assert verdict == {"slow": False, "quick": True}, size
    quick = next(r for r in records if r["episode_id"] == "quick")["filters"]
    assert quick["static"]["threshold"] == pytest.approx(2.5 * scale)
    assert quick["static"]["statistic"] == pytest.approx(3.15 * scale, rel=1e-5)
    assert quick["frozen_gripper"]["statistic"] == pytest.approx(3.15 * scale, rel=1e-5)


def test_contentless_captions():
  for caption in ("", "   ", "None", "n/a", "NA", "unknown", "...", "No task given"):
    assert windows.contentless_caption(caption) is not None, caption
  for caption in ("put the cloth in the basket", "none of the blocks move? push them", "unknown object: lift it"):
    assert windows.contentless_caption(caption) is None, caption
  assert windows.contentless_caption("idle", patterns=(r"idle|wait",)) == r"idle|wait"


# -------------------------------------------------------------------------------------------- index


def test_index_file_windows_and_load_window(tmp_path):
  rng = np.random.default_rng(5)
  episodes = [motion_episode(rng, "a", steps=[1.0] * 4, category=[1] * 4, t=40, fps=30.0),
              motion_episode(rng, "b", steps=[1.0] * 4, category=[1] * 4, t=12, fps=30.0)]  # 6 frames: no window
  root = dataset(tmp_path, episodes, fps=30.0)
  records = windows.build_index(root, window=8, fps=16.0)
  index = _nearest_reference(40, 30.0, 16.0)  # 21 frames at 16 fps: windows [0, 8), [8, 16); 5 dropped
  assert [(r["episode_id"], r["start"], r["length"]) for r in records] == [("a", 0, 8), ("a", 8, 8)]
  assert [(r["source_start"], r["source_stop"]) for r in records] == [(index[0], index[7] + 1),
                                                                     (index[8], index[15] + 1)]
  assert [r["split"] for r in records] == ["train", "train"] and records[1]["window_index"] == 1
  with open(os.path.join(root, windows.INDEX_FILE)) as handle:
    assert [json.loads(line) for line in handle] == records
  assert windows.read_index(root) == records
  meta = json.load(open(os.path.join(root, windows.INDEX_META_FILE)))
  assert (meta["window"], meta["windows"], meta["kept"]) == (8, 2, 2)
  short = windows.build_index(root, window=4, fps=16.0, index="short")  # e.g. 17-frame wrist windows
  assert [(r["episode_id"], r["start"]) for r in short] == [("a", 0), ("a", 4), ("a", 8), ("a", 12), ("a", 16),
                                                            ("b", 0)]
  assert windows.read_index(root, "short") == short
  assert windows.read_index(root) == records  # the main index is untouched
  window = windows.load_window(root, records[1])
  assert window.num_frames == 8 and window.fps == 16.0
  np.testing.assert_array_equal(window.cameras["front"].video, episodes[0].cameras["front"].video[index[8:16]])
  np.testing.assert_allclose(np.asarray(window.cameras["front"].flow.tracks),
                             np.asarray(episodes[0].cameras["front"].flow.tracks)[index[8:16]])
  np.testing.assert_allclose(window.states.ee_action, actions.relative_ee_action(
      episodes[0].states.ee_pose[index[8:16]], episodes[0].states.gripper[index[8:16]]))
