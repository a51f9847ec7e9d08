"""Resampling, non-overlapping windows and window filters (paper §3 "Preprocessing and annotation",
"Filtering", Table 1; architecture.md §1.10).

Streams are resampled to the training rate and size (16 fps, 480p in the paper) and cut into
non-overlapping windows of 81 frames per camera stream; a remainder shorter than a window is dropped.
Three window-level filters, each recorded with its statistic in the window index:
- static window: the 90th percentile of visible track path length is below 50 px at 480p (the floor
  scales linearly with the short side of the resampled stream); over all tracks (the paper), or with
  `static_tracks="foreground"` over embodiment and object tracks only: with a fixed camera the scene
  tracks never move, so when the robot and objects cover under 10% of the image (the built-in corpus at
  224 x 128) the all-track percentile is 0 for every window, moving or not;
- frozen gripper: the same statistic over embodiment tracks only, under the same floor (applied only
  when the stream has embodiment tracks);
- contentless caption: the caption fully matches one of a set of regular expressions.
The path length of a track is the sum of its per-frame displacements over consecutive samples that are
both visible; the percentile is taken over the valid tracks with at least one such pair (none: 0).
The statistics are jnp and jit-compiled over all windows of a stream at once.

Resampling (`resample_episode`): target frame j sits at time j / fps; the output covers the source
time span [0, (T - 1) / fps_src]. Frames, depth, segmentation, camera poses and (by default) tracks and
states take the nearest source frame (ties go to the later one), so every modality stays on the same
source frame; `states="linear"` interpolates states instead (joints linearly, end-effector
quaternions by normalised lerp) and tracks through flow.video.resample_time. Frames are resized with
cv2.INTER_AREA when shrinking (INTER_CUBIC otherwise), depth and segmentation by nearest pixel centre,
tracks and query points with flow.video.resize, K with camera.scale_intrinsics. The relative 6D
action is recomputed from the resampled poses. Precomputed latents are kept only by an identity
resampling (they cannot be resampled).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import os
import re
from typing import Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.data import actions, layout
from hydra0_jax.files import is_int, write_text
from hydra0_jax.flow import video as flow_video
from hydra0_jax.flow.camera import scale_intrinsics
from hydra0_jax.flow.tracks import EMBODIMENT

FILTERS = ("static", "frozen_gripper", "caption")
STATIC_TRACKS = ("all", "foreground")  # the static filter's track population (module docstring)
FLOOR_PX, REFERENCE_SHORT_SIDE, PERCENTILE = 50.0, 480, 90.0
# Matched (case-insensitively) against the whole stripped caption.
DEFAULT_CAPTION_PATTERNS = (r"[\W_]*", r"none", r"null", r"nan", r"unknown", r"n/?a", r"tbd", r"todo",
                            r"no (task|instruction|caption|annotation|language)s?( (given|provided))?")
INDEX = "windows"  # ROOT/<index>.jsonl and ROOT/<index>.meta.json
INDEX_FILE, INDEX_META_FILE = f"{INDEX}.jsonl", f"{INDEX}.meta.json"


# ------------------------------------------------------------------------------------- resampling


def target_size(width: int, height: int, size) -> tuple[int, int]:
  """size: None (keep), (W, H), or an int short side (the long side keeps the aspect ratio, rounded to
  an even number of pixels for H.264)."""
  if size is None:
    return int(width), int(height)
  if is_int(size):
    if size < 1:
      raise ValueError(f"size: expected a positive short side, got {size}")
    long_side = 2 * max(1, int(round(max(width, height) * size / min(width, height) / 2)))
    return (long_side, int(size)) if width >= height else (int(size), long_side)
  if len(size) != 2 or min(int(v) for v in size) < 1:
    raise ValueError(f"size: expected None, a short side or (W, H) positive, got {size}")
  return int(size[0]), int(size[1])


def resample_positions(num_frames: int, src_fps: float, dst_fps: float) -> np.ndarray:
  """Source-frame positions j * src / dst of the target frames inside [0, T - 1] (flow.video's rule)."""
  for name, fps in (("src_fps", src_fps), ("dst_fps", dst_fps)):
    if not np.isfinite(fps) or fps <= 0:
      raise ValueError(f"resample: {name} expected a positive frame rate, got {fps}")
  ratio = float(src_fps) / float(dst_fps)
  count = int(np.floor((num_frames - 1) / ratio + 1e-9)) + 1
  position = np.arange(count) * ratio
  nearest = np.round(position)
  # Snap rounding noise so that e.g. 30 -> 15 fps lands exactly on source frames.
  return np.minimum(np.where(np.abs(position - nearest) < 1e-9, nearest, position), num_frames - 1)


def _nearest(position: np.ndarray) -> np.ndarray:
  return np.floor(position + 0.5).astype(np.int64)


def _pixel_centres(src: int, dst: int) -> np.ndarray:
  """Source index of the pixel containing each target pixel centre (corner-origin pixels)."""
  return np.minimum(np.floor((np.arange(dst) + 0.5) * src / dst).astype(np.int64), src - 1)


def _resize_frames(frames: np.ndarray, width: int, height: int) -> np.ndarray:
  if frames.shape[2] == width and frames.shape[1] == height:
    return frames
  shrink = width <= frames.shape[2] and height <= frames.shape[1]
  method = cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
  return np.stack([cv2.resize(frame, (width, height), interpolation=method) for frame in frames])


def _resample_states(states: layout.States, position: np.ndarray, mode: str) -> layout.States:
  if mode == "nearest":
    index = _nearest(position)
    pick = lambda x: np.asarray(x)[index]  # noqa: E731
    qpos, targets, pose, gripper = (pick(x) for x in (states.qpos, states.joint_targets, states.ee_pose,
                                                      states.gripper))
  elif mode == "linear":
    before = np.floor(position).astype(np.int64)
    after = np.minimum(before + 1, len(states.qpos) - 1)
    alpha = position - before

    def lerp(x):
      x = np.asarray(x, np.float64)
      a = alpha.reshape((-1,) + (1,) * (x.ndim - 1))
      return (1 - a) * x[before] + a * x[after]

    qpos, targets, gripper = lerp(states.qpos), lerp(states.joint_targets), lerp(states.gripper)
    pose = np.asarray(states.ee_pose, np.float64)
    q0, q1 = pose[before, ..., 3:], pose[after, ..., 3:]
    q1 = np.where(np.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)  # the shorter way round
    a = alpha.reshape((-1,) + (1,) * (pose.ndim - 1))
    quat = (1 - a) * q0 + a * q1
    pose = np.concatenate([lerp(pose[..., :3]), quat / np.linalg.norm(quat, axis=-1, keepdims=True)], -1)
  else:
    raise ValueError(f"states: expected 'nearest' or 'linear', got {mode!r}")
  e = np.shape(pose)[1]
  action = actions.relative_ee_action(pose, gripper) if len(position) >= 2 else np.zeros((0, e, 10))
  return layout.States(qpos=qpos, joint_targets=targets, ee_pose=pose, gripper=gripper,
                       ee_names=tuple(states.ee_names), ee_action=action)


def _resample_camera(data: layout.CameraData, position: np.ndarray, span: slice, src_fps: float, dst_fps: float,
                     size: tuple[int, int], tracks_mode: str, identity: bool) -> layout.CameraData:
  """`position` holds the source positions of the target frames in `span` of the resampled stream."""
  index = _nearest(position)
  (w, h), (dw, dh) = data.size, size
  flow = data.flow
  if tracks_mode == "linear":  # resample_time re-times the whole stream; keep the span
    flow = flow_video.resample_time(flow, src_fps, dst_fps)
    flow = flow.replace(tracks=flow.tracks[span], visible=flow.visible[span])
    flow = flow_video.resize(flow, dw, dh)
  else:
    # numpy, not eager JAX: this runs for every uncached sample in the reader threads, and eager JAX compiles
    # its gathers again for every new track count (a corpus of imported tracks has one per episode): 287 ms a
    # window of 20 distinct counts against 5.8 ms in numpy, and 6.1 against 5.2 ms for one count (CPU)
    scale = np.asarray([dw / w, dh / h], np.float32)
    flow = flow.replace(tracks=np.asarray(flow.tracks)[index] * scale, visible=np.asarray(flow.visible)[index],
                        category=np.asarray(flow.category), width=int(dw), height=int(dh))
  rows, cols = _pixel_centres(h, dh), _pixel_centres(w, dw)
  query_frames = None
  if data.query_frames is not None:  # the target frame nearest in time to each query, from the span start
    query_frames = np.floor(np.asarray(data.query_frames) * dst_fps / src_fps + 0.5).astype(np.int64) - span.start
  return layout.CameraData(
      K=scale_intrinsics(data.K, (w, h), (dw, dh)),
      T_CW=np.asarray(data.T_CW)[index] if np.ndim(data.T_CW) == 3 else np.asarray(data.T_CW),
      flow=flow, query_points=np.asarray(data.query_points) * np.array([dw / w, dh / h], np.float32),
      video=None if data.video is None else _resize_frames(np.asarray(data.video)[index], dw, dh),
      query_frames=query_frames, query_grid=data.query_grid,
      depth=None if data.depth is None else np.asarray(data.depth)[index][:, rows][:, :, cols],
      depth_encoding=data.depth_encoding,
      segmentation=None if data.segmentation is None else np.asarray(data.segmentation)[index][:, rows][:, :, cols],
      latents=dict(data.latents) if identity else {},
      end_effector=None if data.end_effector is None else np.asarray(data.end_effector))  # per track: unchanged


def resample_episode(episode: layout.Episode, *, fps: float | None = None, size=None, states: str = "nearest",
                     start: int = 0, length: int | None = None) -> layout.Episode:
  """The episode at `fps` (None: keep) and `size` (see `target_size`, per camera), restricted to target
  frames [start, start + length) (default: to the end). See the module docstring for the rules."""
  dst_fps = float(episode.fps if fps is None else fps)
  position = resample_positions(episode.num_frames, episode.fps, dst_fps)
  stop = len(position) if length is None else start + int(length)
  if not 0 <= start < stop <= len(position):
    raise ValueError(f"resample_episode: frames [start, start + length) expected inside [0, {len(position)}) "
                     f"(episode {episode.episode_id!r} at {dst_fps} fps), got [{start}, {stop})")
  position = position[start:stop]
  cameras = {}
  for name, data in episode.cameras.items():
    new_size = target_size(*data.size, size)
    identity = new_size == data.size and np.isclose(dst_fps, episode.fps) and start == 0 and length is None
    cameras[name] = _resample_camera(data, position, slice(start, stop), episode.fps, dst_fps, new_size, states,
                                     identity)
  return dataclasses.replace(episode, fps=dst_fps, states=_resample_states(episode.states, position, states),
                             cameras=cameras)


def window_starts(num_frames: int, window: int) -> list[int]:
  """Starts of the non-overlapping windows of `window` frames; the short remainder is dropped."""
  if window < 1:
    raise ValueError(f"window: expected a positive number of frames, got {window}")
  return list(range(0, num_frames - window + 1, window))


# ------------------------------------------------------------------------------------------ filters


def path_lengths(tracks, visible):
  """(length[..., N], observed[..., N]): summed displacement over consecutive visible pairs, and
  whether a track has any such pair. tracks[..., T, N, 2], visible[..., T, N]."""
  tracks, visible = jnp.asarray(tracks, jnp.float32), jnp.asarray(visible, bool)
  both = visible[..., 1:, :] & visible[..., :-1, :]
  steps = jnp.linalg.norm(tracks[..., 1:, :, :] - tracks[..., :-1, :, :], axis=-1)
  return jnp.sum(jnp.where(both, steps, 0.0), axis=-2), jnp.any(both, axis=-2)


@jax.jit
def _masked_percentile(values, mask, q):
  p = jnp.nanpercentile(jnp.where(mask, values, jnp.nan), q, axis=-1)
  return jnp.where(jnp.any(mask, axis=-1), p, 0.0), jnp.sum(mask, axis=-1)


@functools.partial(jax.jit, static_argnames=("static_tracks",))
def motion_statistics(tracks, visible, category, percentile=PERCENTILE, static_tracks="all"):
  """Filter statistics of windows tracks[..., L, N, 2] / visible[..., L, N] with category[N]:
  {"static": percentile of path length over observed valid tracks (all of them, or embodiment and
  object tracks for static_tracks="foreground"), "frozen_gripper": the same over embodiment tracks,
  plus the number of tracks each is taken over}; 0 when there are none."""
  length, observed = path_lengths(tracks, visible)
  category = jnp.asarray(category)
  population = category >= (EMBODIMENT if static_tracks == "foreground" else 0)
  static, static_count = _masked_percentile(length, observed & population, percentile)
  gripper, gripper_count = _masked_percentile(length, observed & (category == EMBODIMENT), percentile)
  return dict(static=static, static_tracks=static_count, frozen_gripper=gripper, frozen_gripper_tracks=gripper_count)


def floor_threshold(width: int, height: int, *, floor_px: float = FLOOR_PX,
                    reference_short_side: int = REFERENCE_SHORT_SIDE) -> float:
  """The 50 px at 480p floor, scaled linearly with the short side of the actual image."""
  return float(floor_px) * min(width, height) / float(reference_short_side)


def contentless_caption(caption: str, patterns: Sequence[str] = DEFAULT_CAPTION_PATTERNS) -> str | None:
  """The first pattern that fully matches the stripped caption (case-insensitive), or None."""
  for pattern in patterns:
    if re.fullmatch(pattern, caption.strip(), flags=re.IGNORECASE):
      return pattern
  return None


# -------------------------------------------------------------------------------------------- index


def build_index(root, *, window: int = 81, fps: float = 16.0, size=None, cameras: Sequence[str] | None = None,
                filters: Sequence[str] = FILTERS, floor_px: float = FLOOR_PX,
                reference_short_side: int = REFERENCE_SHORT_SIDE, percentile: float = PERCENTILE,
                caption_patterns: Sequence[str] = DEFAULT_CAPTION_PATTERNS, states: str = "nearest",
                static_tracks: str = "all", write: bool = True, index: str = INDEX,
                workers: int | None = None) -> list[dict]:
  """Cuts every episode's camera streams (resampled to `fps` and `size`) into windows, runs the filters
  and returns one record per window; with `write`, also ROOT/<index>.jsonl (one JSON record a line)
  and ROOT/<index>.meta.json (the parameters), both atomically. Only the filters named in `filters`
  decide `keep`; every verdict and statistic is recorded. `cameras` restricts the streams; a second
  `index` name keeps e.g. the paper's separate 17-frame wrist-camera windows next to the main index.
  `static_tracks`: the static filter's population, "all" (the paper) or "foreground" (module docstring).
  `workers`: episodes read at once (threads; default min(8, CPUs)); the records do not depend on it."""
  if static_tracks not in STATIC_TRACKS:
    raise ValueError(f"build_index: static_tracks: expected one of {STATIC_TRACKS}, got {static_tracks!r}")
  unknown = set(filters) - set(FILTERS)
  if unknown:
    raise ValueError(f"filters: expected names from {FILTERS}, got {sorted(unknown)}")
  for pattern in caption_patterns:
    re.compile(pattern)
  if not layout.NAME_PATTERN.match(index):
    raise ValueError(f"build_index: index: expected a name matching {layout.NAME_PATTERN.pattern}, got {index!r}")
  if workers is None:
    workers = min(8, os.cpu_count() or 1)
  if not isinstance(workers, int) or workers < 1:
    raise ValueError(f"build_index: workers: expected an integer >= 1, got {workers!r}")
  manifest = layout.read_manifest(root)
  split_of = {e: s for s, ids in manifest.splits.items() for e in ids}

  def episode_records(episode_id: str) -> list[dict]:
    records = []
    info = layout.read_episode_info(root, episode_id)
    names = [c for c in info["cameras"] if cameras is None or c in cameras]
    if not names:
      return records
    episode = layout.read_episode(root, episode_id, cameras=names, load_video=False, load_extras=False)
    stream = resample_episode(episode, fps=fps, size=size, states=states)
    source = _nearest(resample_positions(episode.num_frames, episode.fps, fps))
    matched = contentless_caption(episode.caption, caption_patterns)
    for name in names:
      data = stream.cameras[name]
      starts = window_starts(stream.num_frames, window)
      if not starts:
        continue
      # Window counts are padded to a power of two (invisible windows) so that few shapes compile.
      slots = 1 << (len(starts) - 1).bit_length()
      tracks = jnp.stack([data.flow.tracks[s:s + window] for s in starts])
      tracks = jnp.pad(tracks, ((0, slots - len(starts)), (0, 0), (0, 0), (0, 0)))
      visible = jnp.stack([data.flow.visible[s:s + window] for s in starts])
      visible = jnp.pad(visible, ((0, slots - len(starts)), (0, 0), (0, 0)))
      stats = jax.device_get(motion_statistics(tracks, visible, data.flow.category, percentile,
                                               static_tracks=static_tracks))
      threshold = floor_threshold(*data.size, floor_px=floor_px, reference_short_side=reference_short_side)
      has_embodiment = bool(np.any(np.asarray(data.flow.category) == EMBODIMENT))
      for k, start in enumerate(starts):
        verdicts = dict(
            static=dict(passed=bool(stats["static"][k] >= threshold), statistic=float(stats["static"][k]),
                        threshold=threshold, tracks=int(stats["static_tracks"][k]), population=static_tracks),
            frozen_gripper=dict(applicable=has_embodiment, threshold=threshold,
                                passed=bool(not has_embodiment or stats["frozen_gripper"][k] >= threshold),
                                statistic=float(stats["frozen_gripper"][k]) if has_embodiment else None,
                                tracks=int(stats["frozen_gripper_tracks"][k])),
            caption=dict(passed=matched is None, matched=matched))
        for filter_name, verdict in verdicts.items():
          verdict["enabled"] = filter_name in filters
        records.append(dict(
            episode_id=episode_id, camera=name, embodiment_id=episode.embodiment_id, task_id=episode.task_id,
            split=split_of.get(episode_id), window_index=k, start=start, length=window, fps=float(fps),
            width=data.size[0], height=data.size[1], states=states, source_fps=episode.fps,
            source_start=int(source[start]), source_stop=int(source[start + window - 1]) + 1,
            filters=verdicts, keep=all(v["passed"] for v in verdicts.values() if v["enabled"])))
    return records

  # Episodes in parallel threads (the tracks' zlib decompression and the statistics' XLA calls release the
  # GIL; the 1000-episode `small` corpus took over 80 s in one thread on the GPU host). The records keep the
  # episodes' order.
  episode_ids = layout.list_episodes(root)
  with concurrent.futures.ThreadPoolExecutor(max(1, min(int(workers), len(episode_ids) or 1))) as pool:
    records = [r for part in pool.map(episode_records, episode_ids) for r in part]
  if write:
    meta = dict(window=window, fps=fps, size=size, cameras=None if cameras is None else list(cameras),
                filters=list(filters), floor_px=floor_px, reference_short_side=reference_short_side,
                percentile=percentile, caption_patterns=list(caption_patterns), states=states,
                static_tracks=static_tracks, windows=len(records), kept=sum(r["keep"] for r in records))
    write_text(os.path.join(os.fspath(root), f"{index}.jsonl"), "".join(json.dumps(r) + "\n" for r in records))
    write_text(os.path.join(os.fspath(root), f"{index}.meta.json"), json.dumps(meta, indent=1) + "\n")
  return records


def read_index(root, index: str = INDEX) -> list[dict]:
  path = os.path.join(os.fspath(root), f"{index}.jsonl")
  if not os.path.isfile(path):
    raise ValueError(f"{path}: file: expected a window index (run windows.build_index), got no such file")
  records = []
  with open(path) as handle:
    for number, line in enumerate(handle, 1):
      try:
        records.append(json.loads(line))
      except json.JSONDecodeError as err:
        raise ValueError(f"{path}: line {number}: expected one JSON record, got {err}") from None
  return records


def load_window(root, record: dict, *, load_video: bool = True, load_extras: bool = True) -> layout.Episode:
  """One indexed window as an Episode holding that camera only, resampled as the index was built.
  `load_extras=False` skips depth, segmentation and latents (the training pipeline never reads them)."""
  episode = layout.read_episode(root, record["episode_id"], cameras=[record["camera"]], load_video=load_video,
                                load_extras=load_extras)
  return resample_episode(episode, fps=record["fps"], size=(record["width"], record["height"]),
                          states=record["states"], start=record["start"], length=record["length"])
