"""LeRobot reader: tiny v2.1 and v3.0 datasets written here (MP4s through video_io, parquet through
pyarrow, meta files as lerobot lays them out), converted and read back with layout.read_episode. The
decoded frames are identified against every frame written (so v3's row ranges and clip timestamps must
pick the right ones), tracks are checked against the known image motion, labels against a numpy
reference, Euler poses against scipy, and bad input must raise errors naming file and field."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from hydra0_jax.data import layout, lerobot, video_io

FPS, W, H, SHIFT = 10, 48, 32, 1  # the camera pans SHIFT px to the right per frame
LENGTHS = (5, 7, 6)
TASKS = ("pick up the red cube", "push the block left", "pick up the red cube")
CAMERAS = ("front", "wrist")


def pan(rng, t) -> np.ndarray:
  """[t, H, W, 3]: a window sliding right over a smooth random texture, so content moves -SHIFT px in u."""
  big = cv2.resize(rng.random((H // 4, (W + SHIFT * t) // 4 + 1)).astype(np.float32),
                   (W + SHIFT * t + 4, H), interpolation=cv2.INTER_CUBIC)
  # Texture in luminance (H.264 subsamples chroma), a tint per stream to tell streams apart.
  big = np.clip(60 + 140 * big[..., None] + rng.uniform(-30, 30, 3), 0, 255).astype(np.uint8)
  return np.stack([big[:, k * SHIFT:k * SHIFT + W] for k in range(t)])


def make_dataset(root, version, seed=0):
  """Writes a LeRobot dataset of 3 episodes and 2 cameras; returns {(episode, camera): frames}, rows."""
  rng = np.random.default_rng(seed)
  frames = {(e, c): pan(rng, t) for e, t in enumerate(LENGTHS) for c in CAMERAS}
  starts = np.concatenate([[0], np.cumsum(LENGTHS)])
  rows = []
  for e, t in enumerate(LENGTHS):
    rows.append({"observation.state": rng.normal(size=(t, 4)).astype(np.float32),
                 "action": rng.normal(size=(t, 3)).astype(np.float32),
                 "pose": np.concatenate([rng.normal(size=(t, 3)), rng.uniform(-3, 3, (t, 3))], 1).astype(np.float32),
                 "timestamp": (np.arange(t) / FPS).astype(np.float32), "frame_index": np.arange(t),
                 "episode_index": np.full(t, e), "index": starts[e] + np.arange(t),
                 "task_index": np.full(t, TASKS.index(TASKS[e]))})
  features = {f"observation.images.{c}": {"dtype": "video", "shape": [H, W, 3],
                                          "names": ["height", "width", "channels"],
                                          "info": {"video.fps": FPS, "video.codec": "h264"}} for c in CAMERAS}
  features.update({"observation.state": {"dtype": "float32", "shape": [4]},
                   "action": {"dtype": "float32", "shape": [3]}})
  v2 = version == "v2.1"
  info = dict(codebase_version=version, robot_type="Koch Arm", fps=FPS, total_episodes=3, chunks_size=1000,
              splits={"train": "0:2", "test": "2:3"}, features=features,
              data_path=("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet" if v2
                         else "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
              video_path=("videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4" if v2
                          else "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"))
  os.makedirs(os.path.join(root, "meta"), exist_ok=True)
  with open(os.path.join(root, "meta", "info.json"), "w") as handle:
    json.dump(info, handle)
  if v2:
    with open(os.path.join(root, "meta", "episodes.jsonl"), "w") as handle:
      handle.writelines(json.dumps({"episode_index": e, "tasks": [TASKS[e]], "length": t}) + "\n"
                        for e, t in enumerate(LENGTHS))
    with open(os.path.join(root, "meta", "tasks.jsonl"), "w") as handle:
      handle.writelines(json.dumps({"task_index": i, "task": s}) + "\n" for i, s in enumerate(TASKS[:2]))
    for e in range(3):
      write_parquet(os.path.join(root, f"data/chunk-000/episode_{e:06d}.parquet"), [rows[e]])
      for c in CAMERAS:
        video_io.write_mp4(os.path.join(root, f"videos/chunk-000/observation.images.{c}/episode_{e:06d}.mp4"),
                           frames[e, c], FPS)
    return frames, rows
  # v3: data rows of episodes 0, 1 share file-000 and episode 2 is in file-001; the front camera's
  # file-000 holds the clips of episodes 1 then 0 (reverse order), the wrist camera one file of all three.
  write_parquet(os.path.join(root, "data/chunk-000/file-000.parquet"), rows[:2])
  write_parquet(os.path.join(root, "data/chunk-000/file-001.parquet"), rows[2:])
  placement = {"front": [(0, [1, 0]), (1, [2])], "wrist": [(0, [0, 1, 2])]}
  clips = {}
  for c, files in placement.items():
    for file_index, order in files:
      video_io.write_mp4(os.path.join(root, f"videos/observation.images.{c}/chunk-000/file-{file_index:03d}.mp4"),
                         np.concatenate([frames[e, c] for e in order]), FPS)
      offset = 0
      for e in order:
        clips[e, c] = (file_index, offset / FPS, (offset + LENGTHS[e]) / FPS)
        offset += LENGTHS[e]
  meta = {"episode_index": [0, 1, 2], "tasks": [[TASKS[e]] for e in range(3)], "length": list(LENGTHS),
          "data/chunk_index": [0, 0, 0], "data/file_index": [0, 0, 1],
          "dataset_from_index": starts[:3].tolist(), "dataset_to_index": starts[1:].tolist(),
          "stats/observation.state/mean": [[0.0] * 4] * 3}
  for c in CAMERAS:
    meta[f"videos/observation.images.{c}/chunk_index"] = [0, 0, 0]
    meta[f"videos/observation.images.{c}/file_index"] = [clips[e, c][0] for e in range(3)]
    meta[f"videos/observation.images.{c}/from_timestamp"] = [clips[e, c][1] for e in range(3)]
    meta[f"videos/observation.images.{c}/to_timestamp"] = [clips[e, c][2] for e in range(3)]
  os.makedirs(os.path.join(root, "meta/episodes/chunk-000"))
  pq.write_table(pa.table(meta), os.path.join(root, "meta/episodes/chunk-000/file-000.parquet"))
  pq.write_table(pa.table({"task_index": [0, 1], "task": list(TASKS[:2])}), os.path.join(root, "meta/tasks.parquet"))
  return frames, rows


def write_parquet(path, parts):
  merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
  columns = {k: (pa.array(list(v), pa.list_(pa.float32())) if v.ndim == 2 else pa.array(v)) for k, v in merged.items()}
  columns["action"] = pa.FixedSizeListArray.from_arrays(pa.array(merged["action"].ravel()), 3)  # both list kinds
  os.makedirs(os.path.dirname(path), exist_ok=True)
  pq.write_table(pa.table(columns), path)


def identify(decoded, frames):
  """(episode, camera, frame) of the written frame closest to each decoded one."""
  keys = [(e, c, k) for (e, c), clip in frames.items() for k in range(len(clip))]
  candidates = np.stack([frames[e, c][k] for e, c, k in keys]).astype(np.float32)
  errors = ((decoded[:, None].astype(np.float32) - candidates[None]) ** 2).mean((2, 3, 4))
  return [keys[i] for i in errors.argmin(1)], errors.min(1)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_convert_and_read_back(tmp_path, version):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  frames, rows = make_dataset(src, version)
  result = lerobot.convert(src, out, options=lerobot.Options(grid=(6, 8)))
  assert result == {"converted": ["ep000000", "ep000001", "ep000002"], "skipped": []}
  manifest = layout.read_manifest(out)
  assert manifest.fps == FPS and tuple(manifest.resolution) == (W, H) and manifest.cameras == CAMERAS
  assert manifest.splits["train"] == ["ep000000", "ep000001"] and manifest.splits["test"] == ["ep000002"]
  assert list(manifest.embodiments) == ["koch_arm"]
  for e, t in enumerate(LENGTHS):
    episode = layout.read_episode(out, f"ep{e:06d}")
    assert episode.num_frames == t and episode.fps == FPS and episode.caption == TASKS[e]
    assert episode.task_id == TASKS[e].replace(" ", "_") and episode.extra["episode_index"] == e
    np.testing.assert_array_equal(episode.states.qpos, rows[e]["observation.state"].astype(np.float64))
    np.testing.assert_array_equal(episode.states.joint_targets, rows[e]["action"].astype(np.float64))
    assert episode.states.ee_pose.shape == (t, 0, 7)
    for c in CAMERAS:
      data = episode.cameras[c]
      found, error = identify(data.video, frames)
      assert found == [(e, c, k) for k in range(t)], (c, found)  # v3: the right clip of the shared file
      assert error.max() < 30.0  # two H.264 encodes; neighbouring frames differ by ~200
      # The fallback tracker follows the pan: interior points move -SHIFT px per frame in u.
      tracks, visible = np.asarray(data.flow.tracks), np.asarray(data.flow.visible)
      interior = (tracks[0, :, 0] > 10) & (tracks[0, :, 0] < W - 10)
      step = np.diff(tracks[:, interior], axis=0)
      both = visible[1:, interior] & visible[:-1, interior]
      assert both.mean() > 0.8
      np.testing.assert_allclose(np.median(step[both][:, 0]), -SHIFT, atol=0.1)
      np.testing.assert_allclose(np.median(step[both][:, 1]), 0, atol=0.1)
      assert data.query_grid == (6, 8) and data.flow.num_points == 48
      np.testing.assert_allclose(data.K[0, 2], W / 2)


def test_v3_reads_rows_and_frames_directly(tmp_path):
  src = str(tmp_path / "src")
  frames, rows = make_dataset(src, "v3.0", seed=1)
  source = lerobot.open_dataset(src)
  assert source.version == "v3" and sorted(source.episodes) == [0, 1, 2]
  assert all(not k.startswith("stats/") for k in source.episodes[0])
  for e in (2, 0, 1):
    columns, path = lerobot.read_columns(source, e, ["observation.state", "action"])
    assert path.endswith(f"file-{int(e == 2):03d}.parquet")
    np.testing.assert_array_equal(columns["observation.state"], rows[e]["observation.state"])
    np.testing.assert_array_equal(columns["action"], rows[e]["action"])
  # Without the episodes' task lists the caption comes from the rows' task_index and meta/tasks.parquet.
  meta = os.path.join(src, "meta/episodes/chunk-000/file-000.parquet")
  pq.write_table(pq.read_table(meta).drop_columns(["tasks"]), meta)
  episode = lerobot.convert_episode(lerobot.open_dataset(src), 1, ["wrist"], lerobot.Options(grid=(2, 2)))
  assert episode.caption == TASKS[1] and episode.task_id == "push_the_block_left"
  assert episode.cameras["wrist"].video.shape == (LENGTHS[1], H, W, 3)


def test_tracker_files_masks_and_ee_pose(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  frames, rows = make_dataset(src, "v2.1", seed=2)
  rng = np.random.default_rng(3)
  files = {}
  for e, t in enumerate(LENGTHS):  # CoTracker layout: integer pixel centres, one file per episode
    tracks = rng.uniform(0, [W - 1, H - 1], (t, 20, 2)).astype(np.float32)
    visible = rng.random((t, 20)) > 0.3
    os.makedirs(tmp_path / "tracks", exist_ok=True)
    np.savez(tmp_path / "tracks" / f"front_{e}.npz", tracks=tracks, visibility=visible)
    embodiment, objects = rng.random((H, W)) > 0.5, rng.random((H, W)) > 0.5
    np.savez(tmp_path / "tracks" / f"mask_{e}.npz", embodiment=embodiment, object=objects)
    files[e] = tracks, visible, embodiment, objects
  options = lerobot.Options(tracker=str(tmp_path / "tracks" / "{camera}_{episode_index}.npz"),
                            masks=str(tmp_path / "tracks" / "mask_{episode_index}.npz"), ee_key="pose",
                            gripper_key="action", embodiment_id="koch", size=(24, 16))
  with pytest.raises(ValueError, match=r"action: expected \[T\] or \[T, 1\]"):
    lerobot.convert(src, out, cameras=["front"], options=options)
  options.gripper_key = None
  lerobot.convert(src, out, cameras=["front"], options=options)
  for e in range(3):
    episode = layout.read_episode(out, f"ep{e:06d}")
    tracks, visible, embodiment, objects = files[e]
    data = episode.cameras["front"]
    assert data.video.shape[1:3] == (16, 24)
    np.testing.assert_allclose(data.flow.tracks, (tracks + 0.5) * 0.5, atol=1e-5)  # +0.5 shift, then 48 -> 24
    np.testing.assert_array_equal(data.flow.visible, visible)
    col, row = np.floor(tracks[0, :, 0] + 0.5).astype(int), np.floor(tracks[0, :, 1] + 0.5).astype(int)
    expected = np.where(visible[0] & embodiment[row, col], 1, np.where(visible[0] & objects[row, col], 2, 0))
    np.testing.assert_array_equal(data.flow.category, expected)
    pose = rows[e]["pose"].astype(np.float64)
    reference = Rotation.from_euler("xyz", pose[:, 3:]).as_quat()[:, [3, 0, 1, 2]]  # scipy: extrinsic, (x, y, z, w)
    got = episode.states.ee_pose[:, 0]
    np.testing.assert_allclose(got[:, :3], pose[:, :3])
    np.testing.assert_allclose(np.abs(np.sum(got[:, 3:] * reference, -1)), 1, atol=1e-6)
  # A tracker output with the wrong number of frames names its file.
  np.savez(tmp_path / "tracks" / "front_1.npz", tracks=np.zeros((3, 4, 2), np.float32),
           visibility=np.ones((3, 4), bool))
  with pytest.raises(ValueError, match=r"front_1\.npz: tracks: expected 7 frames"):
    lerobot.convert(src, str(tmp_path / "out2"), cameras=["front"], episodes=[1], options=options)


def test_cli_resume(tmp_path, capsys):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  make_dataset(src, "v3.0", seed=4)
  first = lerobot.main(["--src", src, "--out", out, "--cameras", "wrist", "--episodes", "0:2", "--grid", "4", "4"])
  assert first["converted"] == ["ep000000", "ep000001"]
  stamp = os.path.getmtime(os.path.join(out, "episodes", "ep000000", "episode.json"))
  second = lerobot.main(["--src", src, "--out", out, "--cameras", "wrist", "--episodes", "0:3", "--grid", "4", "4"])
  assert second == {"converted": ["ep000002"], "skipped": ["ep000000", "ep000001"]}
  assert os.path.getmtime(os.path.join(out, "episodes", "ep000000", "episode.json")) == stamp
  assert layout.list_episodes(out) == ["ep000000", "ep000001", "ep000002"]
  assert layout.read_manifest(out).splits["train"] == ["ep000000", "ep000001"]
  assert '"skipped": 2' in capsys.readouterr().out


def _truncate(path):
  size = os.path.getsize(path)
  with open(path, "r+b") as handle:
    handle.truncate(size - 50)


def _short_video(path):
  video_io.write_mp4(path, video_io.read_video(path)[0][:-2], FPS)


@pytest.mark.parametrize("version,break_it,options,expected", [
    ("v2.1", None, dict(state_key="observation.nope"),
     r"episode_000000\.parquet: observation\.nope: expected a parquet column"),
    ("v3.0", None, dict(action_key="joint_velocity"), r"file-000\.parquet: joint_velocity: expected a parquet column"),
    ("v2.1", None, dict(cameras=["top"]), r"info\.json: cameras: expected names from .*\['front', 'wrist'\]"),
    ("v2.1", None, dict(episodes=[7]), r"episodes\.jsonl: episode_index: expected episodes"),
    ("v2.1", ("videos/chunk-000/observation.images.wrist/episode_000001.mp4", _short_video), {},
     r"episode_000001\.mp4: frames: expected 7 frames in the file \(the parquet rows\), got 5"),
    ("v3.0", ("videos/observation.images.front/chunk-000/file-001.mp4", _short_video), {},
     r"file-001\.mp4: frames: expected 6 frames in \[0\.0, 0\.6\) s"),
    ("v2.1", ("videos/chunk-000/observation.images.front/episode_000002.mp4", _truncate), {},
     r"episode_000002\.mp4: file: expected complete MP4 boxes"),
    ("v2.1", ("data/chunk-000/episode_000001.parquet", _truncate), {},
     r"episode_000001\.parquet: file: expected a readable"),
])
def test_bad_input_names_file_and_field(tmp_path, version, break_it, options, expected):
  src = str(tmp_path / "src")
  make_dataset(src, version, seed=5)
  if break_it is not None:
    break_it[1](os.path.join(src, break_it[0]))
  kwargs = {k: options.pop(k) for k in ("cameras", "episodes") if k in options}
  with pytest.raises(ValueError, match=expected):
    lerobot.convert(src, str(tmp_path / "out"), options=lerobot.Options(grid=(2, 2), **options), **kwargs)


def test_bad_metadata(tmp_path):
  src = str(tmp_path / "src")
  make_dataset(src, "v3.0", seed=6)
  meta = os.path.join(src, "meta/episodes/chunk-000/file-000.parquet")
  table = pq.read_table(meta)
  pq.write_table(table.set_column(table.column_names.index("length"), "length", pa.array([5, 8, 6])), meta)
  with pytest.raises(ValueError, match=r"file-000\.parquet: rows: expected 8 rows for episode 1"):
    lerobot.convert(src, str(tmp_path / "out"), episodes=[1])
  info_path = os.path.join(src, "meta/info.json")
  info = json.load(open(info_path))
  info["codebase_version"] = "v1.6"
  json.dump(info, open(info_path, "w"))
  with pytest.raises(ValueError, match=r"info\.json: codebase_version: expected 'v2.0', 'v2.1' or 'v3.0'"):
    lerobot.open_dataset(src)
