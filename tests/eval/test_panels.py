"""Tests for hydra0_jax.eval.panels: the rows are the inputs where they should be (exactly), the flow
overlay changes only pixels near drawn points and paints them in their category's colour, labels stay
in their corner and scale to the frame (a bounded part of a 64-pixel frame, still drawn at 480p), grids and
timelines slice back into their parts, and an MP4 round trip reads back."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hydra0_jax.data.video_io import read_video
from hydra0_jax.eval import panels
from hydra0_jax.flow import draw
from hydra0_jax.flow.draw import CATEGORY_RGB
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, SCENE

T, H, W = 5, 48, 64


def _videos(seed=0):
  rng = np.random.default_rng(seed)
  gt = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
  generated = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
  return gt, generated


def _flow():
  """Three points at pixel centres, far apart, moving 2 px right per frame; one padding slot."""
  start = np.asarray([[10.5, 30.5], [30.5, 12.5], [50.5, 36.5], [5.5, 5.5]])
  tracks = (start[None] + np.arange(T)[:, None, None] * np.asarray([2.0, 0.0])).astype(np.float32)
  category = np.asarray([EMBODIMENT, OBJECT, SCENE, -1], np.int8)
  visible = np.ones((T, 4), bool)
  visible[3:, 2] = False  # the scene point is occluded at the end
  return tracks, visible, category


def _far_from_points(tracks, visible, margin):
  """[T, H, W] bool: pixels farther than `margin` from every visible point of the clip up to frame t."""
  rows, cols = np.mgrid[0:H, 0:W] + 0.5
  far = np.ones((T, H, W), bool)
  for t in range(T):
    for s in range(t + 1):
      for n in range(tracks.shape[1] - 1):  # the padding slot is never drawn
        if visible[s, n]:
          u, v = tracks[s, n]
          far[t] &= np.hypot(cols - u, rows - v) > margin
  return far


@pytest.mark.parametrize("background", ["first_frame", "video"])
def test_panel_rows(background):
  gt, generated = _videos()
  tracks, visible, category = _flow()
  out = panels.panel(gt, generated, tracks, visible, category, background=background)
  assert out.shape == (T, 3 * H, W, 3) and out.dtype == np.uint8
  overlay, middle, bottom = out[:, :H], out[:, H:2 * H], out[:, 2 * H:]
  np.testing.assert_array_equal(middle, generated)
  np.testing.assert_array_equal(bottom, gt)
  under = np.broadcast_to(gt[:1], gt.shape) if background == "first_frame" else gt
  far = _far_from_points(tracks, visible, margin=4.0)
  np.testing.assert_array_equal(overlay[far], under[far])  # untouched away from the flow
  assert (overlay != under).any(axis=-1).sum() > 0
  for t in range(T):
    for n in range(3):
      j, i = (int(c) for c in tracks[t, n])
      if visible[t, n]:  # the dot's centre pixel is fully covered: exactly the category colour
        np.testing.assert_array_equal(overlay[t, i, j], CATEGORY_RGB[int(category[n])])
  # No dot for an occluded sample (the scene point at frame 4, 4 px past its last visible one) or for
  # the padding slot at any frame.
  np.testing.assert_array_equal(overlay[4, 36, 58], under[4, 36, 58])
  for t in range(T):
    j, i = (int(c) for c in tracks[t, 3])
    np.testing.assert_array_equal(overlay[t, i - 2:i + 3, j - 2:j + 3], under[t, i - 2:i + 3, j - 2:j + 3])


def test_panel_labels_stay_in_their_corner():
  gt, generated = _videos(1)
  tracks, visible, category = _flow()
  visible[:] = False  # no flow drawn: the overlay row is exactly frame 0 apart from its label
  plain = panels.panel(gt, generated, tracks, visible, category)
  np.testing.assert_array_equal(plain[:, :H], np.broadcast_to(gt[:1], gt.shape))
  out = panels.panel(gt, generated, tracks, visible, category, labels=("flow", "", "ground truth"))
  changed = (out != plain).any(axis=(0, -1))  # [3H, W]
  np.testing.assert_array_equal(out[:, H:2 * H], generated)  # "" leaves the row clean
  rows = np.flatnonzero(changed.any(axis=1))
  assert rows.size and set(rows // H) == {0, 2}
  assert ((rows % H) < 24).all()  # the caption sits in the top band of its row
  with pytest.raises(ValueError, match=r"labels: expected 3 strings \(one per row\), got \['a', 'b'\]"):
    panels.panel(gt, generated, tracks, visible, category, labels=("a", "b"))


CAPTION = "the handheld gripper picks up the blue block and places it to the right"


def _painted(height, width, text):
  """[H, W] bool: the pixels `draw.label` changes on a mid-grey frame of that size."""
  frame = np.full((1, height, width, 3), 128, np.uint8)
  return (draw.label(frame, text) != frame).any(axis=(0, -1))


@pytest.mark.parametrize("text", [*panels.ROW_LABELS, CAPTION])
def test_label_is_a_bounded_part_of_a_64_pixel_frame(text):
  painted = _painted(64, 64, text)
  rows, cols = np.nonzero(painted)
  assert 0.01 < painted.mean() < 0.1  # drawn, and at most a tenth of the frame's pixels
  assert rows.max() < 16 and rows.max() - rows.min() + 1 <= 12  # a band of at most 12 of the 64 rows at the top
  assert cols.min() >= 1 and cols.max() <= 62  # inside the frame: a long caption is truncated, not clipped
  shown = draw.label_layout(text, 64, 64)[0]
  assert shown == text or (shown.endswith("...") and text.startswith(shown[:-3]) and len(shown) < len(text))


def test_label_scales_up_and_stays_drawn_at_480p():
  for width in (640, 854):
    painted = _painted(480, width, "ground truth")
    rows = np.flatnonzero(painted.any(axis=1))
    assert draw.label_layout("ground truth", 480, width)[0] == "ground truth"  # fits whole
    assert 0.06 * 480 <= rows.max() - rows.min() + 1 <= 0.2 * 480  # ~1/10 of the height, not a 64-px size
    assert painted.mean() < 0.05
  long = draw.label_layout(CAPTION, 480, 640)[0]
  assert long.endswith("...") and len(long) > 12  # truncated to the width, most of it still shown
  assert draw.label_layout("flow", 4, 4) is None and not _painted(4, 4, "flow").any()  # too small: left clean


def test_panel_labels_of_a_64_pixel_frame_leave_its_content():
  gt, generated = _videos(2)
  gt, generated = (np.ascontiguousarray(np.pad(v, ((0, 0), (0, 64 - H), (0, 0), (0, 0)))) for v in (gt, generated))
  tracks, visible, category = _flow()
  visible[:] = False
  plain = panels.panel(gt, generated, tracks, visible, category)
  out = panels.panel(gt, generated, tracks, visible, category, labels=panels.ROW_LABELS)
  changed = (out != plain).any(axis=(0, -1)).reshape(3, 64, W)
  assert all(0.0 < row.mean() < 0.1 for row in changed)


def test_grid_timeline_and_to_uint8():
  gt, generated = _videos(2)
  tracks, visible, category = _flow()
  a = panels.panel(gt, generated, tracks, visible, category)
  b = panels.panel(generated, gt, tracks, visible, category)
  out = panels.grid([a, b], gap=3, gap_value=0)
  assert out.shape == (T, 3 * H, 2 * W + 3, 3) and out.dtype == np.uint8
  np.testing.assert_array_equal(out[:, :, :W], a)
  np.testing.assert_array_equal(out[:, :, W + 3:], b)
  assert not out[:, :, W:W + 3].any()
  np.testing.assert_array_equal(panels.grid([a, b]), np.concatenate([a, b], axis=2))
  still = panels.timeline(out, 3)
  assert still.shape == (3 * H, 3 * (2 * W + 3), 3)
  width = 2 * W + 3
  for k, frame in enumerate((0, 2, 4)):
    np.testing.assert_array_equal(still[:, k * width:(k + 1) * width], out[frame])
  x = np.random.default_rng(3).uniform(-1.2, 1.2, (2, 4, 4, 3))
  want = np.clip(np.round((x + 1) * 127.5), 0, 255).astype(np.uint8)
  np.testing.assert_array_equal(panels.to_uint8(x), want)
  assert panels.to_uint8(gt) is gt
  with pytest.raises(ValueError, match="panels\\[1\\]: expected T, H = \\(5, 144\\)"):
    panels.grid([a, b[:, :-2]])
  with pytest.raises(ValueError, match=r"num_frames: expected an int in \[1, 5\] \(T\), got 6"):
    panels.timeline(a, 6)
  with pytest.raises(ValueError, match=r"expected uint8 or a float video in \[-1, 1\], got dtype int64"):
    panels.to_uint8(np.zeros((1, 2, 2, 3), np.int64))
  with pytest.raises(ValueError, match="panels: expected at least one panel"):
    panels.grid([])


def test_write_panel_round_trip(tmp_path):
  gt, generated = _videos(4)
  tracks, visible, category = _flow()
  frames = panels.panel(gt, generated, tracks, visible, category, labels=panels.ROW_LABELS)
  path = panels.write_panel(tmp_path / "sub" / "panel.mp4", gt, generated, tracks, visible, category,
                            labels=panels.ROW_LABELS, lossless=True, fps=8)
  assert os.path.basename(path) == "panel.mp4"
  back, fps = read_video(path)
  assert fps == pytest.approx(8.0)
  np.testing.assert_array_equal(back, frames)  # lossless H.264 RGB is bit-exact
  assert not [f for f in os.listdir(tmp_path / "sub") if f.startswith(".tmp")]  # atomic: no leftovers
  lossy = panels.write_panel(tmp_path / "lossy.mp4", gt, generated, tracks, visible, category)
  back, _ = read_video(lossy)
  assert back.shape == frames.shape  # even sizes: no padding


def test_panel_bad_inputs():
  gt, generated = _videos(5)
  tracks, visible, category = _flow()
  with pytest.raises(ValueError, match=r"video_generated: expected the shape of video_gt \(5, 48, 64, 3\)"):
    panels.panel(gt, generated[:, :40], tracks, visible, category)
  with pytest.raises(ValueError, match=r"video_gt: expected uint8 \[T, H, W, 3\] with T >= 1, got float32"):
    panels.panel(gt.astype(np.float32), generated, tracks, visible, category)
  with pytest.raises(ValueError, match=r"tracks: expected \[T, N, 2\] with T = 5, got shape \(4, 4, 2\)"):
    panels.panel(gt, generated, tracks[:4], visible, category)
  with pytest.raises(ValueError, match=r"visible: expected bool of shape \(5, 4\)"):
    panels.panel(gt, generated, tracks, visible[:, :2], category)
  with pytest.raises(ValueError, match=r"category: expected integers of shape \(4,\)"):
    panels.panel(gt, generated, tracks, visible, category.astype(np.float32))
  with pytest.raises(ValueError, match=r"background: expected one of \('first_frame', 'video'\), got 'last'"):
    panels.panel(gt, generated, tracks, visible, category, background="last")
