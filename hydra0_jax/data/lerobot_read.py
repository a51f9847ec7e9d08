"""Reading the public LeRobot dataset format (v2.x and v3.0) with pyarrow and PyAV only: the dataset's
metadata (`open_dataset`), an episode's parquet columns (`read_columns`) and its video frames matched to the
parquet timestamps as lerobot matches them (`read_frames`). data/lerobot.py converts what this reads into our
layout (its docstring describes both versions' files).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
from typing import Sequence

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from hydra0_jax.data import layout, video_io
from hydra0_jax.files import fail, is_real, read_json, require_keys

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


# --------------------------------------------------------------------------------------- metadata


def slug(text: str, fallback: str, *, lower: bool = False) -> str:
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
      name = slug(key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key, f"camera{len(cameras)}")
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


def episode_files(source: Source, index: int, cameras: Sequence[str]):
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
  path, rows, _ = episode_files(source, index, ())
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
