"""Motion error of generated video: object and gripper (embodiment) EPE (paper §4 "Metrics", Table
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
scoring is `track_epe`.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import jax
import numpy as np

from hydra0_jax.eval.metrics import DEFAULT_CATEGORIES, EPE, check_epe_inputs, track_epe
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
             categories: Mapping[str, int | Sequence[int]] = DEFAULT_CATEGORIES, from_frame: int = 1,
             **lk_options) -> FlowEPE:
  """The paper's object / gripper EPE of one generated clip.

  generated_video: uint8 [T, H, W, 3]; gt_tracks[T, N, 2] / gt_visible[T, N] / category[N]: the reference
  action flow in the same video's pixels (resize it with `flow.video.resize` first if the generation has
  another size). The tracker starts at gt_tracks[0] of the points visible at frame 0 in a pool; the
  others are not scored. EPE is `track_epe` over the reference-visible point-frames >= from_frame.
  """
  video, gt_tracks, gt_visible, category = _check_video_and_tracks(
      generated_video, gt_tracks, gt_visible, category, "flow_epe")
  t, h, w, _ = video.shape
  pools = check_epe_inputs(gt_tracks, gt_tracks, gt_visible, category, width=w, height=h,
                           from_frame=from_frame, categories=categories, name="flow_epe")
  in_pool = np.isin(category, sorted({i for ids in pools.values() for i in ids}))
  queried = gt_visible[0] & in_pool
  tracks = np.array(gt_tracks, np.float32)
  visible = np.zeros(gt_visible.shape, bool)
  ids = np.flatnonzero(queried)
  if ids.size:
    tracks[:, ids], visible[:, ids] = track_video(video, gt_tracks[0, ids], **lk_options)
  scores = track_epe(tracks, gt_tracks.astype(np.float32), gt_visible & queried[None], category,
                     width=w, height=h, categories=pools, from_frame=from_frame)
  scores = jax.tree.map(np.asarray, scores)
  return FlowEPE(scores=scores, tracks=tracks, visible=visible, queried=queried)


def tracker_floor(gt_video, gt_tracks, gt_visible, category, **options) -> FlowEPE:
  """`flow_epe` on the ground-truth video itself: the error floor of the tracker on this clip (a
  generated clip cannot be told apart from a perfect one below it). Same arguments as `flow_epe`."""
  return flow_epe(gt_video, gt_tracks, gt_visible, category, **options)
