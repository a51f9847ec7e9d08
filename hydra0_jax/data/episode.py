"""The episode types of the dataset layout (`States`, `CameraData`, `Episode`, `Manifest`) and their
validation: each check names the file or field, the expected and the actual value (data/layout.py reads
and writes them; docs/data_format.md documents every field).
"""

from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

import numpy as np

from hydra0_jax.files import fail
from hydra0_jax.flow.camera import check_camera
from hydra0_jax.flow.tracks import EMBODIMENT, ActionFlow, validate_flow

FORMAT, FORMAT_VERSION = "hydra0_dataset", 1
EPISODES = "episodes"
DEPTH_ENCODINGS = ("uint16_mm", "float16")
SPLITS = ("train", "val", "test")
# Names become file names; no leading dot, because hidden names are data/layout.py's temporaries.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclasses.dataclass
class States:
  """Per-frame robot state of an episode with T frames and E end effectors."""

  qpos: np.ndarray  # [T, nq] generalised positions
  joint_targets: np.ndarray  # [T, nu] commanded joint (actuator) targets
  ee_pose: np.ndarray  # [T, E, 7] world position (m) + unit quaternion (w, x, y, z)
  gripper: np.ndarray  # [T, E] gripper command (e.g. finger opening in m); 0 where there is none
  ee_names: tuple[str, ...] = ()
  ee_action: np.ndarray | None = None  # [T-1, E, 10] relative_ee_action; derived on write when None


@dataclasses.dataclass
class CameraData:
  """One camera stream: calibration, tracks (whose image size is the stream's), video and extras."""

  K: np.ndarray  # [3, 3]
  T_CW: np.ndarray  # [4, 4] fixed camera or [T, 4, 4] moving camera; world -> OpenCV camera
  flow: ActionFlow  # tracks [T, N, 2], visible [T, N], category [N]
  query_points: np.ndarray  # [N, 2] pixels where each track was queried
  video: np.ndarray | None = None  # [T, H, W, 3] uint8; None when read with load_video=False
  query_frames: np.ndarray | None = None  # [N] int stream frame of each query; None: all at frame 0
  query_grid: tuple[int, int] | None = None  # (rows, cols) when the queries are a grid
  depth: np.ndarray | None = None  # [T, H, W] float32 z-depth in metres, 0 where unknown
  depth_encoding: str = "uint16_mm"  # on disk: "uint16_mm" (millimetres) or "float16" (metres)
  segmentation: np.ndarray | None = None  # [T, H, W] int32 labels
  latents: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # codec -> channels-last
  # [N] bool: the track lies on an end effector (gripper / hand / tool; only embodiment tracks), the gripper
  # EPE's pool (paper §4 "Metrics"). None: not recorded (corpora written before it; the EPE is then the
  # whole robot's only).
  end_effector: np.ndarray | None = None

  @property
  def size(self) -> tuple[int, int]:
    return self.flow.width, self.flow.height


@dataclasses.dataclass
class Episode:
  episode_id: str
  embodiment_id: str
  task_id: str
  caption: str
  fps: float
  states: States
  cameras: dict[str, CameraData]
  success: bool | None = None
  seed: int | None = None  # the generator's seed for synthetic episodes, else None
  extra: dict[str, Any] = dataclasses.field(default_factory=dict)  # free-form JSON metadata

  @property
  def num_frames(self) -> int:
    return int(np.shape(self.states.qpos)[0])


@dataclasses.dataclass
class Manifest:
  name: str
  fps: float
  resolution: tuple[int, int]  # (W, H) of every stored video
  embodiments: dict[str, str]  # embodiment id -> description (Table 1's "Embodiment" column)
  cameras: tuple[str, ...]
  splits: dict[str, list[str]] = dataclasses.field(default_factory=lambda: {s: [] for s in SPLITS})
  license: str = "unknown"
  description: str = ""
  format_version: int = FORMAT_VERSION


# ----------------------------------------------------------------------------------- validation


def check_array(where: str, field: str, value, shape, label: str, kind: str) -> np.ndarray:
  """Checks dtype kind ("f" floating and finite, "i" integer, "u8", "i32") and a shape pattern (None =
  any size on that axis) of one field; returns it as an array."""
  if value is None:
    fail(where, field, f"an array {label}", None)
  arr = np.asarray(value)
  ok = {"f": np.issubdtype(arr.dtype, np.floating), "i": np.issubdtype(arr.dtype, np.integer),
        "u8": arr.dtype == np.uint8, "i32": arr.dtype == np.int32}[kind]
  if not ok:
    fail(where, field, {"f": "a floating dtype", "i": "an integer dtype"}.get(kind, f"dtype {kind}"), arr.dtype)
  mismatch = shape is not None and (arr.ndim != len(shape)
                                    or any(s is not None and s != a for s, a in zip(shape, arr.shape)))
  if mismatch:
    pattern = ", ".join("*" if s is None else str(s) for s in shape)
    fail(where, field, f"shape {label} = ({pattern})", arr.shape)
  if kind == "f" and not np.isfinite(arr).all():
    index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
    fail(where, field, "finite values", f"{arr[index]} at index {index}")
  return arr


def check_name(value, where: str, field: str) -> str:
  if not isinstance(value, str) or not NAME_PATTERN.match(value):
    fail(where, field, f"a name matching {NAME_PATTERN.pattern}", repr(value))
  return value


def check_states(states: States, num_frames: int, where: str) -> None:
  """Shapes, dtypes, finiteness and unit quaternions of `states` for an episode of `num_frames`."""
  t = num_frames
  check_array(where, "qpos", states.qpos, (t, None), "[T, nq]", "f")
  check_array(where, "joint_targets", states.joint_targets, (t, None), "[T, nu]", "f")
  pose = check_array(where, "ee_pose", states.ee_pose, (t, None, 7), "[T, E, 7]", "f")
  e = pose.shape[1]
  check_array(where, "gripper", states.gripper, (t, e), "[T, E]", "f")
  if len(states.ee_names) != e:
    fail(where, "ee_names", f"{e} names (one per end effector)", list(states.ee_names))
  error = np.abs(np.linalg.norm(pose[..., 3:], axis=-1) - 1)
  if error.size and error.max() > 1e-3:
    index = tuple(int(i) for i in np.unravel_index(error.argmax(), error.shape))
    fail(where, "ee_pose", "unit quaternions (w, x, y, z) in [..., 3:7]", f"|norm - 1| {error.max():.2e} at {index}")
  if states.ee_action is not None:
    check_array(where, "ee_action", states.ee_action, (max(t - 1, 0), e, 10), "[T-1, E, 10]", "f")


def check_camera_data(data: CameraData, num_frames: int, where: str) -> None:
  """Shapes, dtypes and agreement of one camera stream; `where` names the camera (or its folder)."""
  t, (w, h) = num_frames, data.size
  validate_flow(np.asarray(data.flow.tracks), np.asarray(data.flow.visible), np.asarray(data.flow.category),
                width=w, height=h, name=f"{where}: tracks")
  n = data.flow.num_points
  if data.flow.num_frames != t:
    fail(where, "tracks", f"{t} frames (num_frames)", data.flow.num_frames)
  check_array(where, "query_points", data.query_points, (n, 2), "[N, 2]", "f")
  if data.query_frames is not None:
    check_array(where, "query_frames", data.query_frames, (n,), "[N]", "i")  # may lie outside a window
  if data.query_grid is not None and (len(data.query_grid) != 2 or int(np.prod(data.query_grid)) > n):
    fail(where, "query_grid", f"(rows, cols) with rows * cols <= N = {n}", data.query_grid)
  if data.end_effector is not None:
    flags = np.asarray(data.end_effector)
    if flags.dtype != np.bool_ or flags.shape != (n,):
      fail(where, "end_effector", f"bool of shape [N] = ({n},)", f"{flags.dtype} {flags.shape}")
    stray = np.flatnonzero(flags & (np.asarray(data.flow.category) != EMBODIMENT))
    if stray.size:
      fail(where, "end_effector", "True only on embodiment tracks (category 1)",
           f"True on track {int(stray[0])} of category {int(np.asarray(data.flow.category)[stray[0]])}")
  check_camera(data.K, data.T_CW, name=where, frames=t)
  if np.ndim(data.K) != 2:
    fail(where, "K", "shape [3, 3]", np.shape(data.K))
  if data.video is not None:
    check_array(where, "video", data.video, (t, h, w, 3), "[T, H, W, 3]", "u8")
  if data.depth is not None:
    if data.depth_encoding not in DEPTH_ENCODINGS:
      fail(where, "depth_encoding", f"one of {DEPTH_ENCODINGS}", repr(data.depth_encoding))
    depth = check_array(where, "depth", data.depth, (t, h, w), "[T, H, W]", "f")
    if depth.size and depth.min() < 0:
      fail(where, "depth", "z-depth >= 0 metres (0 = unknown)", f"minimum {depth.min()}")
  if data.segmentation is not None:
    check_array(where, "segmentation", data.segmentation, (t, h, w), "[T, H, W]", "i32")
  for codec, latent in data.latents.items():
    check_name(codec, where, "latents")
    if check_array(where, f"latents/{codec}", latent, None, "[k, h, w, C]", "f").ndim not in (4, 5):
      fail(where, f"latents/{codec}", "channels-last [k, h, w, C] or [windows, k, h, w, C]", np.shape(latent))


def validate_episode(episode: Episode, *, manifest: Manifest | None = None) -> None:
  """Everything `write_episode` needs, checked in memory before anything is written."""
  where = f"episode {episode.episode_id!r}"
  for field in ("episode_id", "embodiment_id", "task_id"):
    check_name(getattr(episode, field), where, field)
  if not isinstance(episode.caption, str):
    fail(where, "caption", "a string", type(episode.caption).__name__)
  if not (isinstance(episode.fps, (int, float)) and np.isfinite(episode.fps) and episode.fps > 0):
    fail(where, "fps", "a positive frame rate", episode.fps)
  if episode.success is not None and not isinstance(episode.success, (bool, np.bool_)):
    fail(where, "success", "True, False or None", repr(episode.success))
  if episode.seed is not None and not isinstance(episode.seed, (int, np.integer)):
    fail(where, "seed", "an integer or None", repr(episode.seed))
  try:
    json.dumps(episode.extra, allow_nan=False)
  except (TypeError, ValueError) as err:
    fail(where, "extra", "JSON-serialisable metadata", err)
  if episode.num_frames < 1 or not episode.cameras:
    fail(where, "num_frames/cameras", "T >= 1 frames and at least one camera",
         f"T = {episode.num_frames}, cameras {list(episode.cameras)}")
  check_states(episode.states, episode.num_frames, f"{where}: states")
  for name, data in episode.cameras.items():
    check_name(name, where, "cameras")
    check_camera_data(data, episode.num_frames, f"{where}: camera {name!r}")
  check_against_manifest(episode.embodiment_id, episode.fps, {c: d.size for c, d in episode.cameras.items()},
                          manifest, where)


def check_against_manifest(embodiment: str, fps: float, sizes: dict, manifest: Manifest | None, where: str) -> None:
  """sizes: {camera: (W, H)}."""
  if manifest is None:
    return
  if embodiment not in manifest.embodiments:
    fail(where, "embodiment_id", f"one of the manifest's embodiments {sorted(manifest.embodiments)}",
          repr(embodiment))
  unknown = [c for c in sizes if c not in manifest.cameras]
  if unknown:
    fail(where, "cameras", f"names from the manifest's cameras {list(manifest.cameras)}", unknown)
  if not np.isclose(fps, manifest.fps):
    fail(where, "fps", f"the manifest's {manifest.fps}", fps)
  for camera, size in sizes.items():
    if tuple(size) != tuple(manifest.resolution):
      fail(where, f"cameras.{camera} width/height", f"the manifest's resolution {tuple(manifest.resolution)}",
            tuple(size))
