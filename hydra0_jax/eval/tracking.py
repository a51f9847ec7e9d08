"""Motion error of generated video: gripper, robot and object EPE (paper §4 "Metrics", Table
tab:checkpoint_eval; notes data_eval.md §2.4).

The protocol of trajectory-controlled video evaluation (Motion Prompting, Wan-Move, ATI): start a point
tracker on the generated video at the reference's frame-0 positions, and measure how far its tracks end
up from the reference tracks, over the point-frames visible in the reference. Here the reference is the
ground-truth action flow of the clip (the tracks the data carry) and the tracker is the weight-free
fallback of flow/tracker.py (OpenCV pyramidal Lucas-Kanade with a forward-backward check, `LucasKanade`) or
another tracker's output read from files (`ImportedTracks`: CoTracker point tracks of the queried points, or
AllTracker dense flows sampled at them; the paper uses AllTracker). A tracker is any callable
`tracker(video, queries_uv, name=...) -> (tracks[T, N, 2], visible[T, N])`; `name` says which video it is
(e.g. "val/0003.generated") for trackers that look their tracks up. Because no tracker is exact, `tracker_floor` runs the same protocol on
the ground-truth video: the error the tracker makes on a perfect generation, to be reported beside EPE.

Only points visible at frame 0 in the reference (and in a scored category pool) are tracked: a tracker
needs a query position, and a point that appears later has none at frame 0. Host-side (OpenCV); the
scoring is `track_epe`. The pools are eval.metrics' (gripper: the embodiment tracks flagged
`end_effector`, robot: every embodiment track, object); without flags, robot and object only.
`window_epe` is the whole protocol of one window with both references (the tracker's floor and the
static video), as flat `epe_<pool>` / `epe480_<pool>` keys with `floor_` / `static_` variants.
"""

from __future__ import annotations

import os
from typing import Mapping, NamedTuple, Protocol, Sequence

import jax
import numpy as np

from hydra0_jax.eval.metrics import EPE, check_epe_inputs, pool_mask, track_epe
from hydra0_jax.flow.tracker import track_lucas_kanade
from hydra0_jax.flow.video import load_tracks


class FlowEPE(NamedTuple):
  """EPE per pool plus what the tracker produced (e.g. to draw it with eval.panels)."""

  scores: dict[str, EPE]  # pool name -> EPE (scalars)
  tracks: np.ndarray  # [T, N, 2] float32 tracked positions (reference positions where not queried)
  visible: np.ndarray  # [T, N] bool: the tracker still holds the point (False where not queried)
  queried: np.ndarray  # [N] bool: points tracked (visible at frame 0, in a pool)


def track_video(video, queries_uv, **lk_options) -> tuple[np.ndarray, np.ndarray]:
  """Tracks `queries_uv[N, 2]` (architecture.md §3 pixels at frame 0) through `video` uint8 [T, H, W, 3] with the
  fallback tracker: (tracks[T, N, 2] float32, visible[T, N] bool). lk_options go to
  `flow.tracker.track_lucas_kanade` (win, levels, fb_threshold). A lost point keeps its last position."""
  flow = track_lucas_kanade(video, queries_uv, **lk_options)
  return np.asarray(flow.tracks, np.float32), np.asarray(flow.visible, bool)


class Tracker(Protocol):
  """`tracker(video uint8 [T, H, W, 3], queries_uv [N, 2], *, name) -> (tracks [T, N, 2] float32, visible
  [T, N] bool)`: the queried points through the video, architecture.md §3 pixels; a lost point keeps a position."""

  def __call__(self, video, queries_uv, *, name: str = "") -> tuple[np.ndarray, np.ndarray]: ...


class LucasKanade:
  """The weight-free fallback tracker (`track_video`); options go to `flow.tracker.track_lucas_kanade`."""

  label = "lucas_kanade"

  def __init__(self, **lk_options):
    self.options = lk_options

  def __call__(self, video, queries_uv, *, name: str = "") -> tuple[np.ndarray, np.ndarray]:
    del name
    return track_video(video, queries_uv, **self.options)


# Within this distance (pixels) of its query an imported track's frame-0 position counts as that query's.
QUERY_TOLERANCE = 1.0


class ImportedTracks:
  """Tracks another tracker computed, read from `<folder>/<name>.npz` (or `.npy`), `name` as `window_epe`
  passes it (`<prefix>generated`, `<prefix>gt`; the evaluation entry point writes each window's videos and
  queries under the same names, eval/runner.py).

  Two layouts (`flow.video.load_tracks`): CoTracker point tracks of exactly the queried points in their
  order (`tracks [T, N, 2]` or `[1, T, N, 2]`, `visibility`, optional `confidence`; CoTracker's pixel
  convention, which the reader shifts to ours), checked to start within `QUERY_TOLERANCE` px of the queries;
  or AllTracker dense flows from frame 0 (`flows` / `visconf [T, 2, H, W]`), sampled bilinearly at the
  queries. threshold: the visibility threshold (None: the reader's defaults)."""

  label = "imported"

  def __init__(self, folder, *, threshold: float | None = None):
    self.folder = os.fspath(folder)
    if not os.path.isdir(self.folder):
      raise ValueError(f"tracks folder {self.folder}: expected a folder of <window>.generated.npz / "
                       f"<window>.gt.npz track files, got no such folder")
    self.threshold = threshold

  def path(self, name: str) -> str:
    for ext in (".npz", ".npy"):
      candidate = os.path.join(self.folder, name + ext)
      if os.path.isfile(candidate):
        return candidate
    raise ValueError(f"{os.path.join(self.folder, name)}.npz: expected the tracks of video {name!r} (CoTracker "
                     f"tracks of its queries, or AllTracker flows), got no such file")

  def __call__(self, video, queries_uv, *, name: str = "") -> tuple[np.ndarray, np.ndarray]:
    t, h, w, _ = np.shape(video)
    queries = np.asarray(queries_uv, np.float32).reshape(-1, 2)
    source = self.path(name)
    flow = load_tracks(source, width=w, height=h, threshold=self.threshold, points=queries)
    tracks, visible = np.asarray(flow.tracks, np.float32), np.asarray(flow.visible, bool)
    if tracks.shape != (t, len(queries), 2):
      raise ValueError(f"{source}: tracks: expected [T, N, 2] = [{t}, {len(queries)}, 2] (the video's frames and "
                       f"the queried points), got {list(tracks.shape)}")
    offset = np.abs(tracks[0] - queries).max(initial=0.0)
    if offset > QUERY_TOLERANCE:
      worst = int(np.argmax(np.abs(tracks[0] - queries).max(axis=-1)))
      raise ValueError(f"{source}: tracks[0]: expected the queried points (within {QUERY_TOLERANCE} px), got "
                       f"point {worst} at {tracks[0, worst].tolist()} for query {queries[worst].tolist()}")
    return tracks, visible


def make_tracker(spec: str = "") -> Tracker:
  """"" or "lucas_kanade": the fallback; any other text: a folder of imported tracks (`ImportedTracks`)."""
  return LucasKanade() if spec in ("", LucasKanade.label) else ImportedTracks(spec)


def _check_video_and_tracks(video, gt_tracks, gt_visible, category, name: str):
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
    raise ValueError(f"{name}: video: expected uint8 [T, H, W, 3], got {video.dtype} {video.shape}")
  gt_tracks = np.asarray(gt_tracks)
  gt_visible, category = np.asarray(gt_visible), np.asarray(category)
  if gt_tracks.ndim != 3 or gt_tracks.shape[0] != video.shape[0]:
    raise ValueError(f"{name}: gt_tracks: expected [T, N, 2] with the video's T = {video.shape[0]}, got "
                     f"shape {gt_tracks.shape}")
  if gt_tracks.shape[0] < 2:
    raise ValueError(f"{name}: video: expected T >= 2 frames (frame 0 is the query frame), got "
                     f"{gt_tracks.shape[0]}")
  if not np.isfinite(gt_tracks).all():
    raise ValueError(f"{name}: gt_tracks: expected finite coordinates, got "
                     f"{int((~np.isfinite(gt_tracks)).sum())} non-finite values")
  return video, gt_tracks, gt_visible, category


def _queried(gt_visible, category, end_effector, pools) -> np.ndarray:
  in_pool = np.zeros(np.shape(category), bool)
  for ids in pools.values():
    in_pool |= np.asarray(pool_mask(category, end_effector, ids))
  return np.asarray(gt_visible)[0] & in_pool


def queried_points(gt_visible, category, end_effector=None, categories=None) -> np.ndarray:
  """[N] bool: the points `flow_epe` tracks (visible at frame 0, in a pool of `categories`, None: the default
  pools); an external tracker is given exactly these, in this order (`ImportedTracks`)."""
  from hydra0_jax.eval.metrics import _check_categories, default_categories  # noqa: PLC0415

  pools = _check_categories(default_categories(end_effector) if categories is None else categories)
  return _queried(gt_visible, category, end_effector, pools)


def flow_epe(generated_video, gt_tracks, gt_visible, category, *,
             categories: Mapping[str, int | Sequence[int]] | None = None, end_effector=None, from_frame: int = 1,
             tracker: Tracker | None = None, name: str = "", **lk_options) -> FlowEPE:
  """The paper's gripper / object EPE (and the robot's) of one generated clip.

  generated_video: uint8 [T, H, W, 3]; gt_tracks[T, N, 2] / gt_visible[T, N] / category[N]: the reference
  action flow in the same video's pixels (resize it with `flow.video.resize` first if the generation has
  another size); end_effector[N] bool or None: the tracks on an end effector (eval.metrics). categories:
  the pools (None: `metrics.default_categories(end_effector)`). The tracker starts at gt_tracks[0] of the
  points visible at frame 0 in a pool; the others are not scored. EPE is `track_epe` over the
  reference-visible point-frames >= from_frame. tracker: a `Tracker` (None: `LucasKanade(**lk_options)`),
  called with `name`.
  """
  video, gt_tracks, gt_visible, category = _check_video_and_tracks(
      generated_video, gt_tracks, gt_visible, category, "flow_epe")
  t, h, w, _ = video.shape
  pools = check_epe_inputs(gt_tracks, gt_tracks, gt_visible, category, width=w, height=h, from_frame=from_frame,
                           categories=categories, end_effector=end_effector, name="flow_epe")
  queried = _queried(gt_visible, category, end_effector, pools)
  tracks = np.array(gt_tracks, np.float32)
  visible = np.zeros(gt_visible.shape, bool)
  ids = np.flatnonzero(queried)
  if tracker is None:
    tracker = LucasKanade(**lk_options)
  elif lk_options:
    raise ValueError(f"flow_epe: Lucas-Kanade options {sorted(lk_options)} given with another tracker")
  if ids.size:
    tracks[:, ids], visible[:, ids] = tracker(video, gt_tracks[0, ids], name=name)
  scores = track_epe(tracks, gt_tracks.astype(np.float32), gt_visible & queried[None], category,
                     width=w, height=h, categories=pools, end_effector=end_effector, from_frame=from_frame)
  scores = {pool: jax.tree.map(np.asarray, score) for pool, score in scores.items()}  # keeps the pools' order
  return FlowEPE(scores=scores, tracks=tracks, visible=visible, queried=queried)


def tracker_floor(gt_video, gt_tracks, gt_visible, category, **options) -> FlowEPE:
  """`flow_epe` on the ground-truth video itself: the error floor of the tracker on this clip (a
  generated clip cannot be told apart from a perfect one below it). Same arguments as `flow_epe`."""
  return flow_epe(gt_video, gt_tracks, gt_visible, category, **options)


def static_epe(gt_tracks, gt_visible, category, *, width: int, height: int, end_effector=None,
               categories: Mapping[str, int | Sequence[int]] | None = None, from_frame: int = 1) -> dict[str, EPE]:
  """The static reference: every point kept at its frame-0 position (what a video that does not move
  scores; a tracker that loses a point also freezes it), over the points `flow_epe` queries (visible at
  frame 0)."""
  gt_tracks, gt_visible = np.asarray(gt_tracks, np.float32), np.asarray(gt_visible, bool)
  still = np.broadcast_to(gt_tracks[:1], gt_tracks.shape)
  scores = track_epe(still, gt_tracks, gt_visible & gt_visible[:1], category, width=width, height=height,
                     categories=categories, end_effector=end_effector, from_frame=from_frame)
  return {pool: jax.tree.map(np.asarray, score) for pool, score in scores.items()}


def epe_record(scores: Mapping[str, EPE], tag: str = "") -> dict[str, float | None]:
  """{f"{tag}epe_{pool}": pixels, f"{tag}epe480_{pool}": at 480p} of scalar scores; None for a pool with
  no counted point-frame (NaN is no JSON value, and a mean over windows must skip it)."""
  out = {}
  for pool, score in scores.items():
    counted = int(np.asarray(score.count)) > 0
    out[f"{tag}epe_{pool}"] = float(score.epe) if counted else None
    out[f"{tag}epe480_{pool}"] = float(score.epe_480p) if counted else None
  return out


def window_epe(generated_video, gt_video, gt_tracks, gt_visible, category, *, end_effector=None,
               categories: Mapping[str, int | Sequence[int]] | None = None, tracker: Tracker | None = None,
               name: str = "", **lk_options) -> dict[str, float | None]:
  """One window's EPE with its references as flat keys (`epe_record`): the generated video's
  (`epe_<pool>`, `epe480_<pool>`), the tracker's floor on the ground truth (`floor_...`) and the static
  video's (`static_...`). Videos uint8 [T, H, W, 3] of one size, the reference flow in their pixels. The
  tracker sees the videos as `<name>generated` and `<name>gt`."""
  if np.shape(gt_video) != np.shape(generated_video):
    raise ValueError(f"window_epe: gt_video: expected the generated video's shape {np.shape(generated_video)}, "
                     f"got {np.shape(gt_video)}")
  options = dict(categories=categories, end_effector=end_effector, tracker=tracker, **lk_options)
  record = epe_record(flow_epe(generated_video, gt_tracks, gt_visible, category, name=f"{name}generated",
                               **options).scores)
  record.update(epe_record(tracker_floor(gt_video, gt_tracks, gt_visible, category, name=f"{name}gt",
                                         **options).scores, "floor_"))
  height, width = np.shape(gt_video)[1:3]
  record.update(epe_record(static_epe(gt_tracks, gt_visible, category, width=int(width), height=int(height),
                                      end_effector=end_effector, categories=categories), "static_"))
  return record
