"""Reader for the public LeRobot dataset format, converted to our layout (paper §3 "Datasets",
"Preprocessing and annotation"; architecture.md §1.10; docs/data_format.md).

Reads LeRobot v2.x (one parquet and one MP4 per camera per episode, `meta/episodes.jsonl`,
`meta/tasks.jsonl`) and v3.0 (many episodes per file: `meta/episodes/*.parquet` gives each episode's
global row range [dataset_from_index, dataset_to_index) in a data file and its clip
[from_timestamp, to_timestamp) in each camera's shared MP4) with pyarrow and PyAV only, no `lerobot`.
Frames are selected as lerobot does: row i of an episode is the video frame presented at
`from_timestamp + timestamp[i]` (0 for v2), within a tolerance.

Conversion follows the paper's video-only route (§2.1 "Video-only construction"): tracks come from a
supplied tracker output (`flow.video.load_tracks`) or the weight-free fallback tracker
(`flow.video.track_video`), are labelled by embodiment/object masks when supplied, and states and
actions are mapped from parquet columns (`observation.state` -> qpos, `action` -> joint targets;
optionally an end-effector pose and gripper column). The caption is the episode's task string; fps and
resolution come from info.json. LeRobot carries no camera calibration, so K is a placeholder from a
vertical field of view and T_CW the identity (recorded in the episode's `extra`).

  python -m hydra0_jax.data.lerobot --src DIR --out DIR [--cameras ...] [--episodes ...] [--tracker lk|FILES]

Episodes already converted are skipped, so a killed run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import re
import sys
from typing import Sequence

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from hydra0_jax.data import layout, video_io
from hydra0_jax.files import fail, is_real, load_npz, read_json, require_keys
from hydra0_jax.flow import video as flow_video
from hydra0_jax.flow.camera import intrinsics_from_fovy

IMAGE_PREFIX = "observation.images."
# lerobot's default `tolerance_s` when matching parquet timestamps to video frames.
TOLERANCE_S = 1e-4


@dataclasses.dataclass(frozen=True)
class Source:
  """An opened LeRobot dataset: info.json plus the per-episode metadata."""

  root: str
  version: str  # "v2" (v2.0 / v2.1) or "v3" (v3.0)
  info: dict
  fps: float
  cameras: dict[str, str]  # camera name -> video feature key (observation.images.<camera>)
  sizes: dict[str, tuple[int, int]]  # camera -> (W, H) from info.json
  episodes: dict[int, dict]  # episode_index -> its record (episodes.jsonl line / meta/episodes row)
  episodes_path: str  # where the records came from (for error messages)
  tasks: dict[int, str]  # task_index -> task string


@dataclasses.dataclass
class Options:
  """How columns, tracks and cameras map onto our layout."""

  state_key: str = "observation.state"  # -> qpos
  action_key: str | None = "action"  # -> joint_targets ([T, 0] when None)
  ee_key: str | None = None  # [T, 7] xyz + quaternion (w, x, y, z) or [T, 6] xyz + extrinsic xyz Euler (rad)
  gripper_key: str | None = None  # [T] or [T, 1]; needs ee_key
  embodiment_id: str | None = None  # default: robot_type from info.json
  tracker: str = "lk"  # "lk" or a path template of tracker outputs
  masks: str | None = None  # path template of .npz files with frame-0 `embodiment` / `object` masks
  grid: tuple[int, int] = (32, 32)  # fallback tracker's query grid (rows, cols)
  fovy: float = 60.0  # placeholder intrinsics (LeRobot has no calibration)
  size: tuple[int, int] | None = None  # (W, H) to resize every camera to; None keeps info.json's
  lossless: bool = False
  episode_prefix: str = "ep"
  license: str = "unknown"
  tolerance_s: float = TOLERANCE_S


# --------------------------------------------------------------------------------------- metadata


def _slug(text: str, fallback: str, *, lower: bool = False) -> str:
  """A layout name (file-name safe) from free text such as a task string or robot type."""
  name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(text)).strip("_.-")[:64].strip("_.-")
  name = name.lower() if lower else name
  return name if layout.NAME_PATTERN.match(name) else fallback


def _read_jsonl(path: str) -> list[dict]:
  if not os.path.isfile(path):
    fail(path, "file", "a JSON-lines file", "no such file")
  records = []
  with open(path) as handle:
    for number, line in enumerate(handle, 1):
      if line.strip():
        try:
          records.append(json.loads(line))
        except json.JSONDecodeError as err:
          fail(path, f"line {number}", "one JSON object", f"{type(err).__name__}: {err}")
  return records


def _read_parquet(path: str, columns: Sequence[str] | None = None, filters=None) -> pa.Table:
  """Reads `columns` of a parquet file; a missing file, column or corrupt file names file and field."""
  if not os.path.isfile(path):
    fail(path, "file", "a parquet file", "no such file")
  try:
    names = pq.read_schema(path).names
    missing = [c for c in columns or () if c not in names]
    if missing:
      fail(path, missing[0], "a parquet column of this name", f"columns {names}")
    return pq.read_table(path, columns=list(columns) if columns is not None else None, filters=filters)
  except (pa.ArrowException, OSError) as err:
    fail(path, "file", "a readable parquet file", f"{type(err).__name__}: {err}")


def _to_numpy(table: pa.Table, name: str, path: str) -> np.ndarray:
  """A column as numpy: scalars -> [T], fixed-length lists -> [T, D]."""
  column = table.column(name).combine_chunks()
  if column.null_count:
    fail(path, name, "no null values", f"{column.null_count} nulls")
  if pa.types.is_list(column.type) or pa.types.is_large_list(column.type) or pa.types.is_fixed_size_list(column.type):
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths != lengths[0]).any():
      fail(path, name, "lists of one length", f"lengths {sorted(set(lengths.tolist()))}")
    values = column.flatten().to_numpy(zero_copy_only=False)
    return values.reshape(len(column), int(lengths[0]) if len(lengths) else 0)
  return column.to_numpy(zero_copy_only=False)


def open_dataset(root) -> Source:
  """Reads meta/info.json and the episode and task metadata of a LeRobot v2.x or v3.0 dataset."""
  root = os.fspath(root)
  info_path = os.path.join(root, "meta", "info.json")
  info = read_json(info_path)
  require_keys(info_path, info, ("codebase_version", "fps", "features"))
  version = str(info["codebase_version"])
  if not re.match(r"^v[23]\.", version):
    fail(info_path, "codebase_version", "'v2.0', 'v2.1' or 'v3.0'", repr(version))
  version = version[:2]
  require_keys(info_path, info, ("data_path", "video_path") + (("chunks_size",) if version == "v2" else ()))
  fps = info["fps"]
  if not is_real(fps) or not fps > 0:
    fail(info_path, "fps", "a positive frame rate", repr(fps))
  cameras, sizes = {}, {}
  for key, feature in info["features"].items():
    if isinstance(feature, dict) and feature.get("dtype") == "video":
      name = _slug(key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key, f"camera{len(cameras)}")
      shape, names = feature.get("shape"), feature.get("names") or ["height", "width", "channels"]
      if not (isinstance(shape, list) and len(shape) == 3 and 3 in shape):
        fail(info_path, f"features.{key}.shape", "[H, W, 3] (or [3, H, W])", repr(shape))
      height, width = (shape[names.index("height")], shape[names.index("width")]) if "height" in names else shape[:2]
      cameras[name], sizes[name] = key, (int(width), int(height))
  if not cameras:
    fail(info_path, "features", "at least one feature of dtype 'video'", sorted(info["features"]))
  if version == "v2":
    episodes_path = os.path.join(root, "meta", "episodes.jsonl")
    records = _read_jsonl(episodes_path)
    tasks = {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(os.path.join(root, "meta", "tasks.jsonl"))}
  else:
    episodes_path = os.path.join(root, "meta", "episodes")
    files = sorted(glob.glob(os.path.join(episodes_path, "**", "*.parquet"), recursive=True))
    if not files:
      fail(episodes_path, "file", "meta/episodes/chunk-XXX/file-XXX.parquet files", "none")
    records = []
    for path in files:  # the per-episode stats/* columns are not needed
      names = [c for c in pq.read_schema(path).names if not c.startswith("stats/")]
      records += _read_parquet(path, names).to_pylist()
    tasks = _v3_tasks(os.path.join(root, "meta", "tasks.parquet"))
  episodes = {}
  for record in records:
    require_keys(episodes_path, record, ("episode_index", "length"))
    episodes[int(record["episode_index"])] = record
  return Source(root=root, version=version, info=info, fps=float(fps), cameras=cameras, sizes=sizes,
                episodes=episodes, episodes_path=episodes_path, tasks=tasks)


def _v3_tasks(path: str) -> dict[int, str]:
  """meta/tasks.parquet: pandas writes the task string as the index (`__index_level_0__` or `task`)."""
  if not os.path.isfile(path):
    return {}
  table = _read_parquet(path)
  text = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
  if text is None or "task_index" not in table.column_names:
    fail(path, "task/task_index", "columns task_index and task", f"columns {table.column_names}")
  return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(), table.column(text).to_pylist())}


# ---------------------------------------------------------------------------------------- episodes


def _field(record: dict, key: str, where: str):
  if key not in record or record[key] is None:
    fail(where, key, "a field of this name", f"fields {sorted(record)}")
  return record[key]


def _episode_files(source: Source, index: int, cameras: Sequence[str]):
  """(data parquet, row filter or None, {camera: (mp4, from_timestamp, to_timestamp)}) of one episode."""
  record, info = source.episodes[index], source.info
  if source.version == "v2":
    chunk = index // int(info["chunks_size"])
    data = info["data_path"].format(episode_chunk=chunk, episode_index=index)
    videos = {c: (os.path.join(source.root, info["video_path"].format(
        episode_chunk=chunk, episode_index=index, video_key=source.cameras[c])), 0.0, np.inf) for c in cameras}
    return os.path.join(source.root, data), None, videos  # each episode's MP4 starts at t = 0
  where = f"{source.episodes_path}: episode {index}"
  data = info["data_path"].format(chunk_index=int(_field(record, "data/chunk_index", where)),
                                  file_index=int(_field(record, "data/file_index", where)))
  rows = (int(_field(record, "dataset_from_index", where)), int(_field(record, "dataset_to_index", where)))
  videos = {}
  for camera in cameras:
    key = f"videos/{source.cameras[camera]}"
    path = info["video_path"].format(video_key=source.cameras[camera],
                                     chunk_index=int(_field(record, f"{key}/chunk_index", where)),
                                     file_index=int(_field(record, f"{key}/file_index", where)))
    videos[camera] = (os.path.join(source.root, path), float(_field(record, f"{key}/from_timestamp", where)),
                      float(_field(record, f"{key}/to_timestamp", where)))
  return os.path.join(source.root, data), rows, videos


def read_columns(source: Source, index: int, keys: Sequence[str]) -> tuple[dict[str, np.ndarray], str]:
  """The episode's parquet rows of `keys` (plus `timestamp`), in frame order; and the parquet path."""
  if index not in source.episodes:
    fail(source.episodes_path, "episode_index", f"one of {sorted(source.episodes)[:20]}", index)
  path, rows, _ = _episode_files(source, index, ())
  wanted = list(dict.fromkeys([*keys, "timestamp"]))
  if rows is None:
    table = _read_parquet(path, wanted)
  else:  # v3: the global row range selects this episode's rows out of the shared file
    table = _read_parquet(path, wanted + ["index", "episode_index"],
                          filters=[("index", ">=", rows[0]), ("index", "<", rows[1])]).sort_by("index")
    others = set(table.column("episode_index").to_pylist()) - {index}
    if others:
      fail(path, "episode_index", f"{index} in rows [{rows[0]}, {rows[1]})", sorted(others))
  columns = {key: _to_numpy(table, key, path) for key in wanted}
  length = int(source.episodes[index]["length"])
  if table.num_rows != length:
    fail(path, "rows", f"{length} rows for episode {index} (length in {source.episodes_path})", table.num_rows)
  return columns, path


def read_frames(path: str, times, from_timestamp: float, to_timestamp: float, *,
                tolerance_s: float = TOLERANCE_S) -> np.ndarray:
  """[T, H, W, 3] uint8: for each time in `times` (seconds from the clip start), the frame presented at
  `from_timestamp + time`. The clip [from_timestamp, to_timestamp) must hold exactly T frames, so a video
  longer or shorter than the parquet is an error, as is a corrupt or truncated file."""
  times = from_timestamp + np.asarray(times, np.float64).reshape(-1)  # scalar or [1]-list column
  if not os.path.isfile(path):
    fail(path, "file", "an MP4 file", "no such file")
  video_io.check_mp4_complete(path)
  presented, frames = [], []
  try:
    with av.open(path) as container:
      stream = container.streams.video[0]
      if from_timestamp > 0:  # to the keyframe at or before the clip, then decode forward
        container.seek(int(from_timestamp / stream.time_base), stream=stream, backward=True)
      for frame in container.decode(stream):
        if frame.time is None or frame.time < from_timestamp - tolerance_s:
          continue
        if frame.time >= to_timestamp - tolerance_s:
          break
        presented.append(float(frame.time))
        frames.append(frame.to_ndarray(format="rgb24"))
  except (av.FFmpegError, ValueError, OSError, EOFError) as err:
    fail(path, "video", "a decodable MP4", f"{type(err).__name__}: {err}")
  if len(frames) != len(times):
    clip = "the file" if np.isinf(to_timestamp) else f"[{from_timestamp}, {to_timestamp}) s"
    fail(path, "frames", f"{len(times)} frames in {clip} (the parquet rows)", len(frames))
  presented = np.asarray(presented)
  nearest = np.abs(presented[None, :] - times[:, None]).argmin(1)
  miss = np.abs(presented[nearest] - times)
  if miss.max() > tolerance_s:
    row = int(miss.argmax())
    fail(path, "timestamp", f"a frame within {tolerance_s} s of {times[row]:.6f} s (row {row})",
          f"nearest at {presented[nearest[row]]:.6f} s")
  return np.stack(frames)[nearest]


# -------------------------------------------------------------------------------------- conversion


def _euler_xyz_to_quaternion(rpy: np.ndarray) -> np.ndarray:
  """(w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll): extrinsic x-y-z angles (DROID's cartesian pose)."""
  cr, cp, cy = (np.cos(rpy[..., i] / 2) for i in range(3))
  sr, sp, sy = (np.sin(rpy[..., i] / 2) for i in range(3))
  return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                   cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def _states(columns: dict, options: Options, path: str) -> layout.States:
  t = len(columns["timestamp"])  # rows
  as_2d = lambda key: np.asarray(columns[key], np.float64).reshape(t, -1)  # noqa: E731
  qpos = as_2d(options.state_key)
  targets = as_2d(options.action_key) if options.action_key else np.zeros((t, 0))
  if options.ee_key is None:
    if options.gripper_key is not None:
      fail(path, options.gripper_key, "an end-effector pose column (ee_key) to pair the gripper with", None)
    return layout.States(qpos=qpos, joint_targets=targets, ee_pose=np.zeros((t, 0, 7)), gripper=np.zeros((t, 0)))
  pose = as_2d(options.ee_key)
  if pose.shape[1] == 6:
    pose = np.concatenate([pose[:, :3], _euler_xyz_to_quaternion(pose[:, 3:])], -1)
  elif pose.shape[1] == 7:
    pose = np.concatenate([pose[:, :3], pose[:, 3:] / np.linalg.norm(pose[:, 3:], axis=-1, keepdims=True)], -1)
  else:
    fail(path, options.ee_key, "[T, 7] xyz + quaternion (w, x, y, z) or [T, 6] xyz + Euler xyz", pose.shape)
  gripper = as_2d(options.gripper_key) if options.gripper_key else np.zeros((t, 1))
  if gripper.shape[1] != 1:
    fail(path, options.gripper_key, "[T] or [T, 1]", gripper.shape)
  return layout.States(qpos=qpos, joint_targets=targets, ee_pose=pose[:, None], gripper=gripper,
                       ee_names=(options.ee_key,))


def _tracks(frames: np.ndarray, options: Options, fields: dict) -> tuple:
  """(flow, query_grid) at the video's native size, labelled by masks when a template is given."""
  t, h, w, _ = frames.shape
  if options.tracker == "lk":
    flow, grid = flow_video.track_video(frames, grid=options.grid), tuple(options.grid)
  else:
    path = options.tracker.format(**fields)
    if not os.path.isfile(path):
      fail(path, "file", f"a tracker output for episode {fields['episode_index']} camera {fields['camera']}",
            "no such file")
    flow, grid = flow_video.load_tracks(path, width=w, height=h), None
    if flow.num_frames != t:
      fail(path, "tracks", f"{t} frames (the episode's parquet rows and video frames)", flow.num_frames)
  if options.masks is not None:
    path = options.masks.format(**fields)
    arrays = load_npz(path, (), ("embodiment", "object"))
    try:
      flow = flow_video.label_by_masks(flow, arrays.get("embodiment"), arrays.get("object"))
    except ValueError as err:
      raise ValueError(f"{path}: {err}") from None
  return flow, grid


def convert_episode(source: Source, index: int, cameras: Sequence[str], options: Options) -> layout.Episode:
  """One LeRobot episode as a `layout.Episode` (not written)."""
  keys = [k for k in (options.state_key, options.action_key, options.ee_key, options.gripper_key) if k]
  columns, parquet = read_columns(source, index, keys)
  states = _states(columns, options, parquet)
  _, _, videos = _episode_files(source, index, cameras)
  record, streams = source.episodes[index], {}
  for camera in cameras:
    path, start, stop = videos[camera]
    frames = read_frames(path, columns["timestamp"], start, stop, tolerance_s=options.tolerance_s)
    if (frames.shape[2], frames.shape[1]) != source.sizes[camera]:
      fail(path, "size", f"{source.sizes[camera][0]}x{source.sizes[camera][1]} (features in info.json)",
            f"{frames.shape[2]}x{frames.shape[1]}")
    fields = dict(episode_index=index, camera=camera, video_key=source.cameras[camera])
    flow, grid = _tracks(frames, options, fields)
    if options.size is not None and tuple(options.size) != source.sizes[camera]:
      width, height = options.size
      shrink = width * height < frames.shape[1] * frames.shape[2]
      frames = np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
                         for f in frames])
      flow = flow_video.resize(flow, width, height)
    width, height = flow.width, flow.height
    streams[camera] = layout.CameraData(K=intrinsics_from_fovy(options.fovy, width, height), T_CW=np.eye(4),
                                        flow=flow, query_points=np.asarray(flow.tracks[0]), video=frames,
                                        query_frames=np.zeros(flow.num_points, np.int64), query_grid=grid)
  tasks = [str(task) for task in record.get("tasks") or []]
  if not tasks and "task_index" in pq.read_schema(parquet).names:  # no task list: per-frame task_index
    task_index = read_columns(source, index, ["task_index"])[0]["task_index"]
    tasks = [source.tasks.get(int(i), "") for i in dict.fromkeys(task_index.tolist())]
  caption = "; ".join(t for t in tasks if t)
  return layout.Episode(
      episode_id=f"{options.episode_prefix}{index:06d}",
      embodiment_id=_embodiment(source, options), task_id=_slug(caption, "unknown", lower=True), caption=caption,
      fps=source.fps, states=states, cameras=streams,
      extra=dict(source="lerobot", codebase_version=str(source.info["codebase_version"]), episode_index=index,
                 robot_type=source.info.get("robot_type"), tasks=tasks,
                 video_keys={c: source.cameras[c] for c in cameras}, tracker=options.tracker,
                 state_key=options.state_key, action_key=options.action_key, ee_key=options.ee_key,
                 calibration=f"placeholder: K from fovy {options.fovy} deg, T_CW identity"))


def _embodiment(source: Source, options: Options) -> str:
  return options.embodiment_id or _slug(source.info.get("robot_type") or "", "unknown", lower=True)


def _split_of(source: Source, index: int) -> str | None:
  """info.json splits are "start:stop" episode ranges, e.g. {"train": "0:95658"}."""
  for split, span in (source.info.get("splits") or {}).items():
    start, _, stop = str(span).partition(":")
    if split in layout.SPLITS and start.isdigit() and stop.isdigit() and int(start) <= index < int(stop):
      return split
  return None


def convert(src, out, *, cameras: Sequence[str] | None = None, episodes: Sequence[int] | None = None,
            options: Options | None = None, log=None) -> dict[str, list[str]]:
  """Converts episodes of the LeRobot dataset `src` into our layout at `out`; returns
  {"converted": ids, "skipped": ids}. Episodes already in `out` are skipped (resume). The manifest
  (fps and resolution from info.json, cameras, embodiment, splits from info.json) is written first
  and its splits updated at the end."""
  options = options or Options()
  source, out = open_dataset(src), os.fspath(out)
  info_path = os.path.join(source.root, "meta", "info.json")
  cameras = list(source.cameras) if cameras is None else list(cameras)
  unknown = [c for c in cameras if c not in source.cameras]
  if unknown or not cameras:
    fail(info_path, "cameras", f"names from the dataset's video features {list(source.cameras)}", unknown or cameras)
  indices = sorted(source.episodes) if episodes is None else [int(e) for e in episodes]
  missing = [e for e in indices if e not in source.episodes]
  if missing:
    fail(source.episodes_path, "episode_index", f"episodes of the dataset ({len(source.episodes)} listed)", missing)
  sizes = {tuple(options.size) if options.size else source.sizes[c] for c in cameras}
  if len(sizes) != 1:
    fail(info_path, "features shape", "one video size for the chosen cameras (or a size option)",
          {c: source.sizes[c] for c in cameras})
  embodiment = _embodiment(source, options)
  manifest = layout.Manifest(name=_slug(os.path.basename(source.root.rstrip(os.sep)), "lerobot"), fps=source.fps,
                             resolution=sizes.pop(), embodiments={embodiment: str(source.info.get("robot_type") or "")},
                             cameras=tuple(cameras), license=options.license,
                             description=f"converted from LeRobot {source.info['codebase_version']}")
  if os.path.exists(os.path.join(out, "manifest.json")):  # resume: keep what is there, add ours
    old = layout.read_manifest(out)
    if not np.isclose(old.fps, manifest.fps) or tuple(old.resolution) != manifest.resolution:
      fail(os.path.join(out, "manifest.json"), "fps/resolution", f"{manifest.fps} fps {manifest.resolution}",
            f"{old.fps} fps {tuple(old.resolution)}")
    manifest.embodiments = {**old.embodiments, **manifest.embodiments}
    manifest.cameras = tuple(dict.fromkeys((*old.cameras, *cameras)))
    manifest.splits, manifest.license, manifest.description = old.splits, old.license, old.description
  layout.write_manifest(out, manifest)
  done, result = set(layout.list_episodes(out)), {"converted": [], "skipped": []}
  for count, index in enumerate(indices, 1):
    episode_id = f"{options.episode_prefix}{index:06d}"
    if episode_id in done:
      result["skipped"].append(episode_id)
    else:
      layout.write_episode(out, convert_episode(source, index, cameras, options), lossless=options.lossless)
      result["converted"].append(episode_id)
    if log is not None:
      print(f"[{count}/{len(indices)}] {episode_id} {'skipped' if episode_id in done else 'converted'}", file=log)
  for episode_id, index in ((f"{options.episode_prefix}{i:06d}", i) for i in indices):
    split = _split_of(source, index)
    if split and not any(episode_id in ids for ids in manifest.splits.values()):
      manifest.splits[split].append(episode_id)
  layout.write_manifest(out, manifest)
  return result


def _episode_list(items: Sequence[str]) -> list[int]:
  """"3", "0:10" (a half-open range) -> episode indices."""
  indices = []
  for item in items:
    start, colon, stop = item.partition(":")
    if not (start.isdigit() and (not colon or stop.isdigit())):
      raise ValueError(f"--episodes: expected indices or ranges START:STOP, got {item!r}")
    indices += list(range(int(start), int(stop))) if colon else [int(start)]
  return indices


def main(argv: Sequence[str] | None = None) -> dict[str, list[str]]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.data.lerobot", description=__doc__.split("\n\n")[0])
  parser.add_argument("--src", required=True, help="LeRobot dataset root (with meta/info.json)")
  parser.add_argument("--out", required=True, help="output dataset root (our layout)")
  parser.add_argument("--cameras", nargs="+", help="camera names (observation.images.<name>); default all")
  parser.add_argument("--episodes", nargs="+", help="episode indices or START:STOP ranges; default all")
  parser.add_argument("--tracker", default="lk", help="'lk' (fallback tracker) or a tracker-output path template "
                      "with {episode_index}, {camera}, {video_key}, e.g. tracks/{camera}/{episode_index:06d}.npz")
  parser.add_argument("--masks", help="path template of .npz frame-0 masks (keys embodiment, object)")
  parser.add_argument("--grid", nargs=2, type=int, default=(32, 32), metavar=("ROWS", "COLS"))
  parser.add_argument("--state-key", default="observation.state")
  parser.add_argument("--action-key", default="action", help="'' for none")
  parser.add_argument("--ee-key", help="end-effector pose column ([7] xyz + wxyz or [6] xyz + Euler xyz)")
  parser.add_argument("--gripper-key")
  parser.add_argument("--embodiment", help="embodiment id (default: robot_type from info.json)")
  parser.add_argument("--size", nargs=2, type=int, metavar=("W", "H"), help="resize every camera")
  parser.add_argument("--fovy", type=float, default=60.0, help="placeholder vertical field of view (degrees)")
  parser.add_argument("--lossless", action="store_true")
  parser.add_argument("--license", default="unknown")
  args = parser.parse_args(argv)
  options = Options(state_key=args.state_key, action_key=args.action_key or None, ee_key=args.ee_key,
                    gripper_key=args.gripper_key, embodiment_id=args.embodiment, tracker=args.tracker,
                    masks=args.masks, grid=tuple(args.grid), fovy=args.fovy,
                    size=tuple(args.size) if args.size else None, lossless=args.lossless, license=args.license)
  episodes = _episode_list(args.episodes) if args.episodes else None
  result = convert(args.src, args.out, cameras=args.cameras, episodes=episodes, options=options, log=sys.stderr)
  print(json.dumps({key: len(ids) for key, ids in result.items()}))
  return result


if __name__ == "__main__":
  main()
