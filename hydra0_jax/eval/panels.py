"""Qualitative panels laid out like the paper's figures (fig:qualitative_checkpoint_eval and the
appendix's DROID figure): per sample, rows top to bottom are the action-flow conditioning input (tracks
drawn over the first frame or over the ground-truth video, coloured by category as flow/draw.py does),
the clean generated rollout (no overlay), and the matched ground truth; samples sit side by side.

`panel` / `grid` build uint8 videos, `write_panel` writes one as an MP4 through data/video_io.write_mp4
(atomic), and `timeline` picks synchronized timestamps (the paper shows six) for a still figure.
Host-side numpy + OpenCV. Generated videos come out of the model in [-1, 1]: `to_uint8` converts them.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from hydra0_jax.data.video_io import write_mp4
from hydra0_jax.files import is_int
from hydra0_jax.flow.draw import draw_tracks, label

ROW_LABELS = ("action flow", "generated", "ground truth")
BACKGROUNDS = ("first_frame", "video")


def to_uint8(video) -> np.ndarray:
  """A [-1, 1] float video -> uint8 (round((x + 1) 127.5), clipped); uint8 passes through unchanged."""
  video = np.asarray(video)
  if video.dtype == np.uint8:
    return video
  if not np.issubdtype(video.dtype, np.floating):
    raise ValueError(f"video: expected uint8 or a float video in [-1, 1], got dtype {video.dtype}")
  if not np.isfinite(video).all():
    raise ValueError(f"video: expected finite values, got {int((~np.isfinite(video)).sum())} non-finite")
  return np.clip(np.rint((video.astype(np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)


def _check_video(name: str, video) -> np.ndarray:
  video = np.asarray(video)
  if video.ndim != 4 or video.shape[-1] != 3 or video.dtype != np.uint8 or video.shape[0] < 1:
    raise ValueError(f"{name}: expected uint8 [T, H, W, 3] with T >= 1, got {video.dtype} {video.shape}")
  return video


def panel(video_gt, video_generated, tracks, visible, category, *, background: str = "first_frame",
          labels: Sequence[str] | None = None, trail: int = 8, max_points: int | None = 256) -> np.ndarray:
  """One sample's panel: uint8 [T, 3H, W, 3], rows (action-flow overlay, generated, ground truth).

  video_gt, video_generated: uint8 [T, H, W, 3] of one shape (`to_uint8` for model outputs);
  tracks[T, N, 2] / visible[T, N] / category[N]: the conditioning action flow in these pixels.
  background: "first_frame" (the condition as the model gets it: tracks over frame 0 of the ground
  truth held still) or "video" (over the ground-truth frames). labels: None, or one caption per row
  (e.g. `ROW_LABELS`; "" leaves a row clean), burned in with cv2.putText. trail / max_points as in
  `flow.draw.draw_tracks`.
  """
  gt = _check_video("video_gt", video_gt)
  generated = _check_video("video_generated", video_generated)
  if generated.shape != gt.shape:
    raise ValueError(f"video_generated: expected the shape of video_gt {gt.shape}, got {generated.shape}")
  t = gt.shape[0]
  tracks, visible, category = np.asarray(tracks), np.asarray(visible), np.asarray(category)
  if tracks.ndim != 3 or tracks.shape[0] != t or tracks.shape[-1] != 2:
    raise ValueError(f"tracks: expected [T, N, 2] with T = {t}, got shape {tracks.shape}")
  if visible.shape != tracks.shape[:2] or visible.dtype != np.bool_:
    raise ValueError(f"visible: expected bool of shape {tracks.shape[:2]}, got {visible.dtype} "
                     f"{visible.shape}")
  if category.shape != tracks.shape[1:2] or not np.issubdtype(category.dtype, np.integer):
    raise ValueError(f"category: expected integers of shape {tracks.shape[1:2]}, got {category.dtype} "
                     f"{category.shape}")
  if background not in BACKGROUNDS:
    raise ValueError(f"background: expected one of {BACKGROUNDS}, got {background!r}")
  under = np.broadcast_to(gt[:1], gt.shape) if background == "first_frame" else gt
  rows = [draw_tracks(np.ascontiguousarray(under), tracks, visible, category, trail=trail,
                      max_points=max_points), generated, gt]
  if labels is not None:
    labels = list(labels)
    if len(labels) != len(rows) or not all(isinstance(text, str) for text in labels):
      raise ValueError(f"labels: expected {len(rows)} strings (one per row), got {labels!r}")
    rows = [label(row, text) if text else row for row, text in zip(rows, labels)]
  return np.concatenate(rows, axis=1)


def grid(panels: Sequence, *, gap: int = 0, gap_value: int = 255) -> np.ndarray:
  """Panels uint8 [T, H, W_i, 3] of one T and H side by side, `gap` columns of `gap_value` between."""
  if len(panels) == 0:
    raise ValueError("panels: expected at least one panel, got none")
  panels = [_check_video(f"panels[{i}]", p) for i, p in enumerate(panels)]
  first = panels[0].shape
  for i, p in enumerate(panels[1:], 1):
    if p.shape[:2] != first[:2]:
      raise ValueError(f"panels[{i}]: expected T, H = {first[:2]} (those of panels[0]), got {p.shape[:2]}")
  if not is_int(gap) or gap < 0:
    raise ValueError(f"gap: expected an int >= 0 (pixels), got {gap!r}")
  if not is_int(gap_value) or not 0 <= gap_value <= 255:
    raise ValueError(f"gap_value: expected an int in [0, 255], got {gap_value!r}")
  spacer = np.full((first[0], first[1], gap, 3), gap_value, np.uint8)
  columns = []
  for i, p in enumerate(panels):
    columns += [spacer, p] if i and gap else [p]
  return np.concatenate(columns, axis=2)


def timeline(video, num_frames: int = 6) -> np.ndarray:
  """A still [H, num_frames W, 3]: `num_frames` uniformly spaced frames (first and last included) of a
  panel or grid video side by side, the synchronized timestamps of the paper's figures."""
  video = _check_video("video", video)
  if not is_int(num_frames) or not 1 <= num_frames <= video.shape[0]:
    raise ValueError(f"num_frames: expected an int in [1, {video.shape[0]}] (T), got {num_frames!r}")
  index = np.round(np.linspace(0, video.shape[0] - 1, num_frames)).astype(int)
  return np.concatenate(list(video[index]), axis=1)


def write_panel(path: str | os.PathLike, video_gt, video_generated, tracks, visible, category, *,
                fps: float = 16.0, lossless: bool = False, **panel_options) -> str:
  """`panel(...)` written as an H.264 MP4 (atomic, data/video_io.write_mp4); returns the path."""
  frames = panel(video_gt, video_generated, tracks, visible, category, **panel_options)
  return write_mp4(path, frames, fps, lossless=lossless)
