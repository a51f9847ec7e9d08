"""The on-disk dataset layout (paper §3 "Datasets", "Preprocessing and annotation"; architecture.md §1.10).

Every corpus, real or generated, is converted to one shared per-episode, per-camera layout:

  ROOT/manifest.json                  name, fps, resolution, embodiments, cameras, splits, license
  ROOT/episodes/<id>/episode.json     ids, caption, success label, fps, num_frames, cameras, seed
  ROOT/episodes/<id>/states.npz       qpos, joint targets, end-effector poses, relative 6D action
  ROOT/episodes/<id>/<camera>.mp4     H.264 video (libx264rgb when lossless)
  ROOT/episodes/<id>/<camera>/        tracks.npz, calibration.npz, [depth.npz], [segmentation.npz],
                                      [latents/<codec>.npy]

docs/data_format.md documents every file and field. An episode is written into a hidden temporary
folder next to its destination and renamed into place, so a crash never leaves half an episode;
`read_episode` validates and reports the first bad field with its file, the expected and the actual
value. `states.npz` carries the native-action baseline's control, `data/actions.relative_ee_action`
(Cosmos 2.5's relative 6D end-effector action, architecture.md §1.4).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from typing import Sequence

import av
import numpy as np

from hydra0_jax.data import actions, video_io
# The episode types and their checks live in data/episode.py; callers use them as `layout.Episode` etc.
from hydra0_jax.data.episode import (DEPTH_ENCODINGS, EPISODES, FORMAT, FORMAT_VERSION, NAME_PATTERN,  # noqa: F401
                                     SPLITS, CameraData, Episode, Manifest, States, check_against_manifest,
                                     check_array, check_camera_data, check_name, check_states, validate_episode)
from hydra0_jax.files import (NPY_LOCK, fail, fsync_dir, fsync_tree, is_int, is_real, load_npz, read_json,
                              require_keys, write_json)
from hydra0_jax.flow import video as flow_video
from hydra0_jax.flow.camera import check_camera

_EPISODE_KEYS = ("format_version", "episode_id", "embodiment_id", "task_id", "caption", "success", "fps",
                 "num_frames", "cameras", "seed")
_CAMERA_KEYS = ("width", "height", "depth", "segmentation", "latents")


# ------------------------------------------------------------------------------------- file helpers


def _encode_depth(depth: np.ndarray, encoding: str) -> np.ndarray:
  if encoding == "uint16_mm":  # 1 mm steps up to 65.535 m; 0 keeps meaning "unknown"
    return np.clip(np.round(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
  return np.clip(depth, 0, np.finfo(np.float16).max).astype(np.float16)  # rounds by <= 0.05 % (1 mm at 2 m)


def _decode_depth(path: str, raw: np.ndarray, encoding: str) -> np.ndarray:
  dtype = {"uint16_mm": np.uint16, "float16": np.float16}.get(encoding)
  if dtype is None:
    fail(path, "encoding", f"one of {DEPTH_ENCODINGS}", repr(encoding))
  if raw.dtype != dtype:
    fail(path, "depth", f"dtype {np.dtype(dtype).name} for encoding {encoding!r}", raw.dtype)
  return raw.astype(np.float32) / np.float32(1000.0) if encoding == "uint16_mm" else raw.astype(np.float32)


# --------------------------------------------------------------------------------------- manifest


def write_manifest(root, manifest: Manifest) -> str:
  """Validates and writes ROOT/manifest.json atomically; returns its path."""
  record = dict(format=FORMAT, **dataclasses.asdict(manifest))
  record.update(resolution=list(manifest.resolution), cameras=list(manifest.cameras))
  path = os.path.join(os.fspath(root), "manifest.json")
  _manifest_from_record(json.loads(json.dumps(record)), path)
  os.makedirs(os.fspath(root), exist_ok=True)
  write_json(path, record)
  return path


def read_manifest(root) -> Manifest:
  path = os.path.join(os.fspath(root), "manifest.json")
  return _manifest_from_record(read_json(path), path)


def _manifest_from_record(record: dict, path: str) -> Manifest:
  require_keys(path, record, ("format", "format_version", "name", "fps", "resolution", "embodiments", "cameras",
                               "splits", "license"))
  if record["format"] != FORMAT or record["format_version"] != FORMAT_VERSION:
    fail(path, "format/format_version", f"{FORMAT!r} version {FORMAT_VERSION}",
         f"{record['format']!r} version {record['format_version']!r}")
  fps, resolution = record["fps"], record["resolution"]
  if not is_real(fps) or not fps > 0:
    fail(path, "fps", "a positive frame rate", repr(fps))
  if not (isinstance(resolution, list) and len(resolution) == 2
          and all(is_int(v) and v > 0 for v in resolution)):
    fail(path, "resolution", "[W, H] positive integers", repr(resolution))
  embodiments, cameras, splits = record["embodiments"], record["cameras"], record["splits"]
  if not isinstance(embodiments, dict) or not all(isinstance(v, str) for v in embodiments.values()):
    fail(path, "embodiments", "an object {embodiment id: description}", repr(embodiments))
  if not isinstance(cameras, list) or not cameras or len(set(cameras)) != len(cameras):
    fail(path, "cameras", "a non-empty list of distinct camera names", repr(cameras))
  for name in (*embodiments, *cameras):
    check_name(name, path, "embodiments/cameras")
  if not isinstance(splits, dict) or set(splits) - set(SPLITS):
    fail(path, "splits", f"an object with keys from {SPLITS}", repr(splits))
  seen: dict[str, str] = {}
  for split, ids in splits.items():
    for episode_id in ids:
      check_name(episode_id, path, f"splits.{split}")
      if episode_id in seen:
        fail(path, f"splits.{split}", "disjoint splits", f"{episode_id!r} also in {seen[episode_id]!r}")
      seen[episode_id] = split
  return Manifest(name=str(record["name"]), fps=float(fps), resolution=(resolution[0], resolution[1]),
                  embodiments=dict(embodiments), cameras=tuple(cameras),
                  splits={s: list(splits.get(s, [])) for s in SPLITS}, license=str(record["license"]),
                  description=str(record.get("description", "")), format_version=record["format_version"])


def _manifest_or_none(root) -> Manifest | None:
  return read_manifest(root) if os.path.exists(os.path.join(os.fspath(root), "manifest.json")) else None


# ----------------------------------------------------------------------------------------- episodes


def episode_dir(root, episode_id: str) -> str:
  return os.path.join(os.fspath(root), EPISODES, episode_id)


def list_episodes(root) -> list[str]:
  """Sorted ids of the finished episodes (folders with an episode.json; temporaries are hidden)."""
  folder = os.path.join(os.fspath(root), EPISODES)
  if not os.path.isdir(folder):
    return []
  return sorted(name for name in os.listdir(folder)
                if NAME_PATTERN.match(name) and os.path.isfile(os.path.join(folder, name, "episode.json")))


def write_episode(root, episode: Episode, *, lossless: bool = False, crf: int = 18, overwrite: bool = False
                  ) -> str:
  """Validates, then writes ROOT/episodes/<id>/ atomically; returns the folder.

  Files go into a hidden `.tmp-<id>-*` folder next to the destination, which is fsynced and renamed
  into place once complete. An exception removes it; a hard kill leaves only that hidden folder
  (ignored by readers, removed by the next write of the same id). An existing episode is refused
  unless `overwrite`, and is then swapped out only after the new one is complete. With a manifest in
  ROOT, the embodiment, cameras, fps and resolution must be the manifest's.
  """
  manifest = _manifest_or_none(root)
  validate_episode(episode, manifest=manifest)
  for name, data in episode.cameras.items():
    where = f"episode {episode.episode_id!r}: camera {name!r}"
    if data.video is None:
      fail(where, "video", "frames [T, H, W, 3] to write", None)
    if not lossless and (data.size[0] % 2 or data.size[1] % 2):
      fail(where, "video", "even width and height for lossy H.264 (or lossless=True)", "x".join(map(str, data.size)))
  final = episode_dir(root, episode.episode_id)
  if os.path.exists(final) and not overwrite:
    raise FileExistsError(f"{final}: episode exists; pass overwrite=True to replace it")
  parent = os.path.dirname(final)
  os.makedirs(parent, exist_ok=True)
  for stale in os.listdir(parent):  # left by a killed writer of this same episode
    if stale.startswith((f".tmp-{episode.episode_id}-", f".old-{episode.episode_id}-")):
      shutil.rmtree(os.path.join(parent, stale), ignore_errors=True)
  tmp = tempfile.mkdtemp(prefix=f".tmp-{episode.episode_id}-", dir=parent)
  try:
    _write_files(tmp, episode, lossless=lossless, crf=crf)
    fsync_tree(tmp)
    if os.path.exists(final):
      old = tempfile.mkdtemp(prefix=f".old-{episode.episode_id}-", dir=parent)
      os.replace(final, os.path.join(old, "episode"))
      os.replace(tmp, final)
      shutil.rmtree(old, ignore_errors=True)
    else:
      os.replace(tmp, final)
    fsync_dir(parent)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  return final


def _write_files(folder: str, episode: Episode, *, lossless: bool, crf: int) -> None:
  states, e = episode.states, np.shape(episode.states.ee_pose)[1]
  action = states.ee_action
  if action is None:
    action = actions.relative_ee_action(states.ee_pose, states.gripper) if episode.num_frames >= 2 else np.zeros((0, e, 10))
  f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
  np.savez_compressed(os.path.join(folder, "states.npz"), qpos=f64(states.qpos),
                      joint_targets=f64(states.joint_targets), ee_pose=f64(states.ee_pose),
                      gripper=f64(states.gripper), ee_action=f64(action),
                      ee_names=np.asarray(list(states.ee_names), dtype=str))
  cameras = {}
  for name, data in episode.cameras.items():
    sub, flow = os.path.join(folder, name), data.flow
    os.makedirs(sub)
    video_io.write_mp4(os.path.join(folder, f"{name}.mp4"), data.video, episode.fps, lossless=lossless, crf=crf)
    # flow.video's native track file plus the queries (flow.video's reader ignores the extra keys).
    grid = {} if data.query_grid is None else {"query_grid": np.asarray(data.query_grid, np.int64)}
    if data.end_effector is not None:
      grid["end_effector"] = np.asarray(data.end_effector, bool)
    query_frames = np.zeros(flow.num_points, np.int64) if data.query_frames is None else data.query_frames
    np.savez_compressed(os.path.join(sub, "tracks.npz"), tracks=np.asarray(flow.tracks, np.float32),
                        visible=np.asarray(flow.visible, bool), category=np.asarray(flow.category, np.int8),
                        width=np.int64(flow.width), height=np.int64(flow.height),
                        layout=np.str_(flow_video.NATIVE_LAYOUT),
                        query_points=np.asarray(data.query_points, np.float32),
                        query_frames=np.asarray(query_frames, np.int64), **grid)
    np.savez_compressed(os.path.join(sub, "calibration.npz"), K=f64(data.K), T_CW=f64(data.T_CW),
                        width=np.int64(flow.width), height=np.int64(flow.height))
    if data.depth is not None:
      np.savez_compressed(os.path.join(sub, "depth.npz"), encoding=np.str_(data.depth_encoding),
                          depth=_encode_depth(np.asarray(data.depth), data.depth_encoding))
    if data.segmentation is not None:
      np.savez_compressed(os.path.join(sub, "segmentation.npz"), segmentation=np.asarray(data.segmentation))
    for codec, latent in sorted(data.latents.items()):
      os.makedirs(os.path.join(sub, "latents"), exist_ok=True)
      np.save(os.path.join(sub, "latents", f"{codec}.npy"), np.asarray(latent), allow_pickle=False)
    cameras[name] = dict(width=flow.width, height=flow.height, num_tracks=flow.num_points, lossless=bool(lossless),
                         moving=np.ndim(data.T_CW) == 3, segmentation=data.segmentation is not None,
                         depth=data.depth_encoding if data.depth is not None else None, latents=sorted(data.latents))
  write_json(os.path.join(folder, "episode.json"), dict(
      format_version=FORMAT_VERSION, episode_id=episode.episode_id, embodiment_id=episode.embodiment_id,
      task_id=episode.task_id, caption=episode.caption,
      success=None if episode.success is None else bool(episode.success), fps=float(episode.fps),
      num_frames=episode.num_frames, cameras=cameras,
      seed=None if episode.seed is None else int(episode.seed), extra=episode.extra))


def read_episode_info(root, episode_id: str) -> dict:
  """episode.json of one episode, checked (fields, types, id), without opening the other files."""
  path = os.path.join(episode_dir(root, episode_id), "episode.json")
  record = read_json(path)
  require_keys(path, record, _EPISODE_KEYS)
  if record["format_version"] != FORMAT_VERSION:
    fail(path, "format_version", FORMAT_VERSION, repr(record["format_version"]))
  if record["episode_id"] != episode_id:
    fail(path, "episode_id", f"the folder's name {episode_id!r}", repr(record["episode_id"]))
  if not is_int(record["num_frames"]) or record["num_frames"] < 1:
    fail(path, "num_frames", "an integer >= 1", repr(record["num_frames"]))
  if not is_real(record["fps"]) or not record["fps"] > 0:
    fail(path, "fps", "a positive frame rate", repr(record["fps"]))
  for key, kinds, expected in (("caption", (str,), "a string"),
                                ("success", (bool, type(None)), "true, false or null"),
                                ("seed", (int, type(None)), "an integer or null")):
    if not isinstance(record[key], kinds) or (key == "seed" and isinstance(record[key], bool)):
      fail(path, key, expected, repr(record[key]))
  if not isinstance(record["cameras"], dict) or not record["cameras"]:
    fail(path, "cameras", "a non-empty object {camera: details}", repr(record["cameras"]))
  for name, details in record["cameras"].items():
    require_keys(f"{path}: cameras.{name}", details, _CAMERA_KEYS)
  return record


def read_episode(root, episode_id: str, *, cameras: Sequence[str] | None = None, load_video: bool = True,
                 load_extras: bool = True) -> Episode:
  """Reads and validates one episode; the first bad field raises ValueError naming file and field.

  cameras: the streams to read (default all); a name the episode lacks is an error. load_video=False
  skips decoding (the MP4 is still opened and its frame count and size checked) and leaves `video`
  None; load_extras=False skips depth, segmentation and latents (only their files' presence is
  checked). Files are checked in the order episode.json, states.npz, then per camera calibration,
  tracks, video, depth, segmentation, latents.
  """
  folder = episode_dir(root, episode_id)
  info = read_episode_info(root, episode_id)
  info_path, t = os.path.join(folder, "episode.json"), info["num_frames"]
  sizes = {name: (details["width"], details["height"]) for name, details in info["cameras"].items()}
  check_against_manifest(info["embodiment_id"], info["fps"], sizes, _manifest_or_none(root), info_path)
  names = list(info["cameras"]) if cameras is None else list(cameras)
  unknown = [c for c in names if c not in info["cameras"]]
  if unknown:
    fail(info_path, "cameras", f"names from the episode's cameras {list(info['cameras'])}", unknown)
  states_path = os.path.join(folder, "states.npz")
  arrays = load_npz(states_path, ("qpos", "joint_targets", "ee_pose", "gripper", "ee_action", "ee_names"))
  states = States(qpos=arrays["qpos"], joint_targets=arrays["joint_targets"], ee_pose=arrays["ee_pose"],
                  gripper=arrays["gripper"], ee_names=tuple(str(s) for s in arrays["ee_names"]),
                  ee_action=arrays["ee_action"])
  check_states(states, t, states_path)
  streams = {name: _read_camera(folder, name, info["cameras"][name], t, info["fps"], load_video, load_extras)
             for name in names}
  return Episode(episode_id=episode_id, embodiment_id=info["embodiment_id"], task_id=info["task_id"],
                 caption=info["caption"], fps=float(info["fps"]), states=states, cameras=streams,
                 success=info["success"], seed=info["seed"], extra=info.get("extra", {}))


def _read_camera(folder: str, name: str, details: dict, t: int, fps: float, load_video: bool, load_extras: bool
                 ) -> CameraData:
  size, sub = (details["width"], details["height"]), os.path.join(folder, name)
  calibration_path = os.path.join(sub, "calibration.npz")
  calibration = load_npz(calibration_path, ("K", "T_CW"))
  check_camera(calibration["K"], calibration["T_CW"], name=calibration_path, frames=t)
  tracks_path = os.path.join(sub, "tracks.npz")
  flow = flow_video.load_tracks(tracks_path, layout="native", width=size[0], height=size[1])
  if flow.num_frames != t:
    fail(tracks_path, "tracks", f"{t} frames (num_frames in episode.json)", flow.num_frames)
  queries = load_npz(tracks_path, ("query_points",), ("query_frames", "query_grid", "end_effector"))
  check_array(tracks_path, "query_points", queries["query_points"], (flow.num_points, 2), "[N, 2]", "f")
  grid = queries.get("query_grid")
  # end_effector is optional (files written before it have none: None, the robot-only EPE).
  data = CameraData(K=calibration["K"], T_CW=calibration["T_CW"], flow=flow, query_points=queries["query_points"],
                    query_frames=queries.get("query_frames"),
                    query_grid=None if grid is None else (int(grid[0]), int(grid[1])),
                    end_effector=queries.get("end_effector"))
  data.video = _read_video_checked(os.path.join(folder, f"{name}.mp4"), t, size, fps, load_video)
  if not load_extras:
    listed = ["depth.npz"] * (details["depth"] is not None) + ["segmentation.npz"] * bool(details["segmentation"])
    for path in [os.path.join(sub, f) for f in listed] + [os.path.join(sub, "latents", f"{c}.npy")
                                                          for c in details["latents"]]:
      if not os.path.isfile(path):
        fail(path, "file", f"the file listed in episode.json cameras.{name}", "no such file")
    check_camera_data(data, t, sub)
    return data
  if details["depth"] is not None:
    depth_path = os.path.join(sub, "depth.npz")
    depth = load_npz(depth_path, ("depth", "encoding"))
    data.depth_encoding = str(depth["encoding"])
    data.depth = _decode_depth(depth_path, depth["depth"], data.depth_encoding)
    check_array(depth_path, "depth", data.depth, (t, size[1], size[0]), "[T, H, W]", "f")
  if details["segmentation"]:
    segmentation_path = os.path.join(sub, "segmentation.npz")
    data.segmentation = load_npz(segmentation_path, ("segmentation",))["segmentation"]
    check_array(segmentation_path, "segmentation", data.segmentation, (t, size[1], size[0]), "[T, H, W]", "i32")
  for codec in details["latents"]:
    path = os.path.join(sub, "latents", f"{codec}.npy")
    if not os.path.isfile(path):
      fail(path, "file", f"the latents listed in episode.json cameras.{name}.latents", "no such file")
    try:
      with NPY_LOCK:  # the header parse is not thread-safe on Python 3.11 (files.py)
        data.latents[codec] = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
      fail(path, "file", "a readable .npy array", f"{type(err).__name__}: {err}")
  check_camera_data(data, t, sub)
  return data


def _read_video_checked(path: str, t: int, size: tuple[int, int], fps: float, decode: bool) -> np.ndarray | None:
  """Decodes (or only probes) an MP4; a missing, corrupt or truncated file raises naming it."""
  if not os.path.isfile(path):
    fail(path, "file", "an MP4 file", "no such file")
  video_io.check_mp4_complete(path)
  try:
    if decode:
      frames, found_fps = video_io.read_video(path)
      count, found_size = frames.shape[0], (frames.shape[2], frames.shape[1])
    else:
      frames = None
      with av.open(path) as container:
        stream = container.streams.video[0]
        count, found_size = stream.frames, (stream.codec_context.width, stream.codec_context.height)
        found_fps = float(stream.average_rate) if stream.average_rate else fps
        if count == 0:  # the header does not say: count the packets (no decoding)
          count = sum(1 for packet in container.demux(stream) if packet.size)
  except (av.FFmpegError, ValueError, OSError, IndexError, EOFError) as err:
    fail(path, "video", "a decodable H.264 MP4", f"{type(err).__name__}: {err}")
  if count != t:
    fail(path, "frames", f"{t} frames (num_frames in episode.json)", f"{count} (truncated or mismatched)")
  if found_size != size:
    fail(path, "size", f"{size[0]}x{size[1]} (episode.json)", f"{found_size[0]}x{found_size[1]}")
  if abs(found_fps - fps) > 1e-3 * fps:
    fail(path, "fps", f"{fps} (episode.json)", found_fps)
  return frames
