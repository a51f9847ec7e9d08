"""MP4 writing through PyAV: lossless round trip is bit-exact, lossy is close, writes are atomic."""

from __future__ import annotations

import os

import numpy as np
import pytest

from hydra0_jax.data import video_io


def _clip(rng, t=5, h=24, w=32):
  # Smooth content (lossy codecs are judged on it); random noise would be unfair to H.264.
  yy, xx = np.mgrid[0:h, 0:w]
  phase = rng.uniform(0, 2 * np.pi, size=(t, 1, 1, 3))
  img = 127.5 + 100 * np.sin(xx[None, ..., None] / 5.0 + yy[None, ..., None] / 7.0 + phase)
  return img.astype(np.uint8)


def test_lossless_round_trip_is_exact(tmp_path):
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 256, size=(4, 16, 20, 3), dtype=np.uint8)
  path = video_io.write_mp4(tmp_path / "a.mp4", frames, fps=16, lossless=True)
  back, fps = video_io.read_video(path)
  np.testing.assert_array_equal(back, frames)
  assert fps == pytest.approx(16.0)
  assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-")]
  assert os.stat(path).st_mode & 0o777 == 0o644  # readable like any other output, not owner-only


def test_lossy_round_trip_is_close(tmp_path):
  frames = _clip(np.random.default_rng(1))
  gray = np.repeat(frames[..., :1], 3, axis=-1)
  back, _ = video_io.read_video(video_io.write_mp4(tmp_path / "b.mp4", gray, fps=10))
  assert back.shape == gray.shape
  assert np.abs(back.astype(float) - gray).mean() < 2.5  # luma only: crf 18 is near-transparent
  back, _ = video_io.read_video(video_io.write_mp4(tmp_path / "b.mp4", frames, fps=10))
  # Saturated colour at a ~30 px period loses more through 4:2:0 chroma subsampling.
  assert np.abs(back.astype(float) - frames).mean() < 10.0


def test_bad_frames_name_the_file(tmp_path):
  with pytest.raises(ValueError, match="c.mp4: frames expected uint8"):
    video_io.write_mp4(tmp_path / "c.mp4", np.zeros((2, 8, 8, 3), np.float32))
  assert not os.path.exists(tmp_path / "c.mp4")


def test_a_failed_encode_leaves_neither_file_nor_temporary(tmp_path, monkeypatch):
  def broken(*args, **kwargs):
    raise RuntimeError("encoder died")

  monkeypatch.setattr(video_io.av.VideoFrame, "from_ndarray", broken)
  with pytest.raises(RuntimeError, match="encoder died"):
    video_io.write_mp4(tmp_path / "d.mp4", np.zeros((2, 8, 8, 3), np.uint8))
  assert os.listdir(tmp_path) == []
