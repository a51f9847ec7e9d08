"""Motion error of generated video: gripper, robot and object EPE (paper §4 "Metrics", Table
tab:checkpoint_eval; notes data_eval.md §2.4).

The protocol of trajectory-controlled video evaluation (Motion Prompting, Wan-Move, ATI): start a point
tracker on the generated video at the reference's frame-0 positions, and measure how far its tracks end
up from the reference tracks, over the point-frames visible in the reference. Here the reference is the
ground-truth action flow of the clip (the tracks the data carry) and the tracker is the weight-free
fallback of flow/video.py (OpenCV pyramidal Lucas-Kanade with a forward-backward check); the paper uses
AllTracker, whose tracks can be imported with `flow.video.load_tracks` and scored by
`eval.metrics.track_epe` directly. Because no tracker is exact, `tracker_floor` runs the same protocol on
the ground-truth video: the error the tracker makes on a perfect generation, to be reported beside EPE.

Only points visible at frame 0 in the reference (and in a scored category pool) are tracked: a tracker
needs a query position, and a point that appears later has none at frame 0. Host-side (OpenCV); the
scoring is `track_epe`. The pools are eval.metrics' (gripper: the embodiment tracks flagged
`end_effector`, robot: every embodiment track, object); without flags, robot and object only.
`window_epe` is the whole protocol of one window with both references (the tracker's floor and the
static video), as flat `epe_<pool>` / `epe480_<pool>` keys with `floor_` / `static_` variants.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import jax
import numpy as np

from hydra0_jax.eval.metrics import EPE, check_epe_inputs, pool_mask, track_epe
from hydra0_jax.flow.video import track_lucas_kanade


class FlowEPE(NamedTuple):
  """EPE per pool plus what the tracker produced (e.g. to draw it with eval.panels)."""

  scores: dict[str, EPE]  # pool name -> EPE (scalars)
  tracks: np.ndarray  # [T, N, 2] float32 tracked positions (reference positions where not queried)
  visible: np.ndarray  # [T, N] bool: the tracker still holds the point (False where not queried)
  queried: np.ndarray  # [N] bool: points tracked (visible at frame 0, in a pool)


def track_video(video, queries_uv, **lk_options) -> tuple[np.ndarray, np.ndarray]:
  """Tracks `queries_uv[N, 2]` (DESIGN §3 pixels at frame 0) through `video` uint8 [T, H, W, 3] with the
  fallback tracker: (tracks[T, N, 2] float32, visible[T, N] bool). lk_options go to
  `flow.video.track_lucas_kanade` (win, levels, fb_threshold). A lost point keeps its last position."""
  flow = track_lucas_kanade(video, queries_uv, **lk_options)
  return np.asarray(flow.tracks, np.float32), np.asarray(flow.visible, bool)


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


def flow_epe(generated_video, gt_tracks, gt_visible, category, *,
             categories: Mapping[str, int | Sequence[int]] | None = None, end_effector=None, from_frame: int = 1,
             **lk_options) -> FlowEPE:
  """The paper's gripper / object EPE (and the robot's) of one generated clip.

  generated_video: uint8 [T, H, W, 3]; gt_tracks[T, N, 2] / gt_visible[T, N] / category[N]: the reference
  action flow in the same video's pixels (resize it with `flow.video.resize` first if the generation has
  another size); end_effector[N] bool or None: the tracks on an end effector (eval.metrics). categories:
  the pools (None: `metrics.default_categories(end_effector)`). The tracker starts at gt_tracks[0] of the
  points visible at frame 0 in a pool; the others are not scored. EPE is `track_epe` over the
  reference-visible point-frames >= from_frame.
  """
  video, gt_tracks, gt_visible, category = _check_video_and_tracks(
      generated_video, gt_tracks, gt_visible, category, "flow_epe")
  t, h, w, _ = video.shape
  pools = check_epe_inputs(gt_tracks, gt_tracks, gt_visible, category, width=w, height=h, from_frame=from_frame,
                           categories=categories, end_effector=end_effector, name="flow_epe")
  in_pool = np.zeros(category.shape, bool)
  for ids in pools.values():
    in_pool |= np.asarray(pool_mask(category, end_effector, ids))
  queried = gt_visible[0] & in_pool
  tracks = np.array(gt_tracks, np.float32)
  visible = np.zeros(gt_visible.shape, bool)
  ids = np.flatnonzero(queried)
  if ids.size:
    tracks[:, ids], visible[:, ids] = track_video(video, gt_tracks[0, ids], **lk_options)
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
               categories: Mapping[str, int | Sequence[int]] | None = None, **lk_options) -> dict[str, float | None]:
  """One window's EPE with its references as flat keys (`epe_record`): the generated video's
  (`epe_<pool>`, `epe480_<pool>`), the tracker's floor on the ground truth (`floor_...`) and the static
  video's (`static_...`). Videos uint8 [T, H, W, 3] of one size, the reference flow in their pixels."""
  if np.shape(gt_video) != np.shape(generated_video):
    raise ValueError(f"window_epe: gt_video: expected the generated video's shape {np.shape(generated_video)}, "
                     f"got {np.shape(gt_video)}")
  options = dict(categories=categories, end_effector=end_effector, **lk_options)
  record = epe_record(flow_epe(generated_video, gt_tracks, gt_visible, category, **options).scores)
  record.update(epe_record(tracker_floor(gt_video, gt_tracks, gt_visible, category, **options).scores, "floor_"))
  height, width = np.shape(gt_video)[1:3]
  record.update(epe_record(static_epe(gt_tracks, gt_visible, category, width=int(width), height=int(height),
                                      end_effector=end_effector, categories=categories), "static_"))
  return record
