"""The weight-free fallback point tracker (paper §2.1 "Video-only construction" tracks with AllTracker; with
no tracker weights at hand this one stands in): OpenCV's pyramidal Lucas-Kanade, frame to frame, checked
forward-backward, on the host. `track_video` tracks a frame-0 grid and labels it by masks
(flow/video.py `label_by_masks`); `eval/tracking.py` tracks given query points for the EPE metrics.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import cv2
import numpy as np

from hydra0_jax.flow.tracks import ActionFlow, inside_image
from hydra0_jax.flow.video import grid_points, grid_shape, label_by_masks, require_finite


def _check_video(video) -> np.ndarray:
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8:
    raise ValueError(f"video: expected uint8 [T, H, W, 3], got shape {video.shape} dtype {video.dtype}")
  if video.shape[0] < 1:
    raise ValueError(f"video: expected T >= 1 frames, got {video.shape[0]}")
  return video


def track_lucas_kanade(video, query_uv, *, win: int = 21, levels: int = 3, fb_threshold: float = 1.0
                       ) -> ActionFlow:
  """Weight-free fallback tracker: OpenCV pyramidal Lucas-Kanade, frame to frame, on grayscale.

  `query_uv[N, 2]` are our pixels at frame 0; `win` the square window side, `levels` OpenCV's maxLevel
  (pyramid levels above full resolution). Each step is checked forward-backward: a point is lost when
  either direction's status is 0, the t -> t+1 -> t round trip misses by more than `fb_threshold` px,
  or it leaves the image. A lost point stays invisible for the rest of the clip (no re-detection) and
  its position holds at the last good value. Queries outside the image are invisible from frame 0.
  """
  video = _check_video(video)
  query = np.asarray(query_uv, np.float64)
  if query.ndim != 2 or query.shape[-1] != 2:
    raise ValueError(f"query_uv: expected shape [N, 2], got {query.shape}")
  require_finite(query, "track_lucas_kanade", "query_uv")
  if win < 3 or levels < 0 or not fb_threshold > 0:
    raise ValueError(f"track_lucas_kanade: expected win >= 3, levels >= 0, fb_threshold > 0, "
                     f"got win={win} levels={levels} fb_threshold={fb_threshold}")
  t, h, w, _ = video.shape
  tracks = np.empty((t, len(query), 2), np.float32)
  visible = np.zeros((t, len(query)), bool)
  # OpenCV puts pixel centres on integers: its coordinates are ours - 0.5.
  current = (query - 0.5).astype(np.float32)
  alive = inside_image(query, w, h)
  tracks[0], visible[0] = query, alive
  params = dict(winSize=(int(win), int(win)), maxLevel=int(levels),
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
  gray = [cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in video]
  for step in range(1, t):
    ids = np.flatnonzero(alive)
    if ids.size:
      start = current[ids].reshape(-1, 1, 2)
      forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(gray[step - 1], gray[step], start, None, **params)
      backward, ok_b, _ = cv2.calcOpticalFlowPyrLK(gray[step], gray[step - 1], forward, None, **params)
      round_trip = np.linalg.norm((backward - start).reshape(-1, 2), axis=-1)
      moved = forward.reshape(-1, 2)
      good = ((ok_f.ravel() == 1) & (ok_b.ravel() == 1) & (round_trip <= fb_threshold)
              & inside_image(moved.astype(np.float64) + 0.5, w, h))
      current[ids[good]] = moved[good]
      alive[ids[~good]] = False
    tracks[step], visible[step] = current + 0.5, alive
  return ActionFlow.create(tracks, visible, np.zeros(len(query), np.int8), width=w, height=h, name="lk")


def track_video(video, *, grid: tuple[int, int] = (32, 32), masks: Sequence | Mapping | None = None,
                **lk_options) -> ActionFlow:
  """Lucas-Kanade on a frame-0 grid of cell centres, then `label_by_masks` if `masks` is given as
  (embodiment_mask, object_mask) or {"embodiment": ..., "object": ...} (either may be None)."""
  video = _check_video(video)
  rows, cols = grid_shape(grid)
  flow = track_lucas_kanade(video, grid_points(video.shape[1], video.shape[2], rows, cols), **lk_options)
  if masks is None:
    return flow
  if isinstance(masks, Mapping):
    unknown = set(masks) - {"embodiment", "object"}
    if unknown:
      raise ValueError(f"masks: expected keys 'embodiment' / 'object', got {sorted(unknown)}")
    masks = (masks.get("embodiment"), masks.get("object"))
  if len(masks) != 2:
    raise ValueError(f"masks: expected (embodiment_mask, object_mask), got {len(masks)} items")
  return label_by_masks(flow, masks[0], masks[1])
