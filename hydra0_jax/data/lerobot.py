"""The public LeRobot dataset format (read by data/lerobot_read.py) converted to our layout (paper §3
"Datasets", "Preprocessing and annotation"; architecture.md §1.10; docs/data_format.md).

Reads LeRobot v2.x (one parquet and one MP4 per camera per episode, `meta/episodes.jsonl`,
`meta/tasks.jsonl`) and v3.0 (many episodes per file: `meta/episodes/*.parquet` gives each episode's
global row range [dataset_from_index, dataset_to_index) in a data file and its clip
[from_timestamp, to_timestamp) in each camera's shared MP4) with pyarrow and PyAV only, no `lerobot`.
Frames are selected as lerobot does: row i of an episode is the video frame presented at
`from_timestamp + timestamp[i]` (0 for v2), within a tolerance.

Conversion follows the paper's video-only route (§2.1 "Video-only construction"): tracks come from a
supplied tracker output (`flow.video.load_tracks`) or the weight-free fallback tracker
(`flow.tracker.track_video`), are labelled by embodiment/object masks when supplied, and states and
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
import json
import os
import sys
from typing import Sequence

import cv2
import numpy as np
import pyarrow.parquet as pq

from hydra0_jax.data import layout
from hydra0_jax.data.lerobot_read import (TOLERANCE_S, Source, episode_files, open_dataset, read_columns,
                                          read_frames, slug)
from hydra0_jax.files import fail, load_npz
from hydra0_jax.flow import tracker as flow_tracker
from hydra0_jax.flow import video as flow_video
from hydra0_jax.flow.camera import intrinsics_from_fovy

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
    flow, grid = flow_tracker.track_video(frames, grid=options.grid), tuple(options.grid)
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
  _, _, videos = episode_files(source, index, cameras)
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
      embodiment_id=_embodiment(source, options), task_id=slug(caption, "unknown", lower=True), caption=caption,
      fps=source.fps, states=states, cameras=streams,
      extra=dict(source="lerobot", codebase_version=str(source.info["codebase_version"]), episode_index=index,
                 robot_type=source.info.get("robot_type"), tasks=tasks,
                 video_keys={c: source.cameras[c] for c in cameras}, tracker=options.tracker,
                 state_key=options.state_key, action_key=options.action_key, ee_key=options.ee_key,
                 calibration=f"placeholder: K from fovy {options.fovy} deg, T_CW identity"))


def _embodiment(source: Source, options: Options) -> str:
  return options.embodiment_id or slug(source.info.get("robot_type") or "", "unknown", lower=True)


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
  manifest = layout.Manifest(name=slug(os.path.basename(source.root.rstrip(os.sep)), "lerobot"), fps=source.fps,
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
