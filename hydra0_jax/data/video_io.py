"""Video files through PyAV: H.264 MP4 (optionally lossless), written atomically, and read back as uint8.

Videos are uint8 [T, H, W, 3] RGB on disk and in memory (architecture.md §3). A write goes to a temporary name
in the destination folder and is renamed into place (files.write_file), so a killed writer never leaves a
truncated file.
"""

from __future__ import annotations

import os
from fractions import Fraction

import av
import numpy as np

from hydra0_jax.files import fail, write_file


def write_mp4(path: str | os.PathLike, frames, fps: float = 16.0, *, lossless: bool = False, crf: int = 18) -> str:
  """Writes frames[T,H,W,3] uint8 as H.264. Lossless uses libx264rgb at qp 0 (bit-exact RGB);
  otherwise yuv420p at the given crf, which needs even sizes (odd sizes are padded by one edge
  row/column, so prefer even sizes)."""
  frames = np.asarray(frames)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"{path}: frames expected uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
  if frames.shape[0] == 0:
    raise ValueError(f"{path}: frames expected T >= 1, got 0")
  if not lossless and (frames.shape[1] % 2 or frames.shape[2] % 2):
    frames = np.pad(frames, ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0)), mode="edge")
  path = os.fspath(path)

  def encode(handle) -> None:
    with av.open(handle, mode="w", format="mp4") as container:
      codec = "libx264rgb" if lossless else "libx264"
      stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
      stream.width, stream.height = frames.shape[2], frames.shape[1]
      stream.pix_fmt = "rgb24" if lossless else "yuv420p"
      stream.options = {"qp": "0", "preset": "medium"} if lossless else {"crf": str(crf), "preset": "medium"}
      for frame in frames:
        for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
          container.mux(packet)
      for packet in stream.encode():
        container.mux(packet)

  write_file(path, encode)
  return path


def read_video(path: str | os.PathLike) -> tuple[np.ndarray, float]:
  """(frames[T,H,W,3] uint8 RGB, fps) of a video file."""
  with av.open(os.fspath(path)) as container:
    stream = container.streams.video[0]
    fps = float(stream.average_rate) if stream.average_rate else float("nan")
    frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
  if not frames:
    raise ValueError(f"{path}: expected at least one video frame, got none")
  return np.stack(frames), fps


def check_mp4_complete(path) -> None:
  """The top-level MP4 boxes must tile the file exactly and include 'moov'. FFmpeg decodes some
  truncated files without complaint (a clipped index or last frame), so this catches them first."""
  total, offset, kinds = os.path.getsize(path), 0, []
  with open(path, "rb") as handle:
    while offset < total:
      handle.seek(offset)
      header = handle.read(16)
      if len(header) < 8:
        fail(path, "file", "complete MP4 boxes", f"{total - offset} stray bytes at offset {offset} (truncated)")
      size, kind = int.from_bytes(header[:4], "big"), header[4:8].decode("latin-1")
      if size == 1 and len(header) == 16:  # 64-bit size follows the type
        size = int.from_bytes(header[8:16], "big")
      elif size == 0:  # the box runs to the end of the file
        size = total - offset
      if size < 8 or offset + size > total:
        fail(path, "file", "complete MP4 boxes",
             f"box {kind!r} at offset {offset} declaring {size} bytes with {total - offset} left (truncated)")
      kinds.append(kind)
      offset += size
  if "moov" not in kinds:
    fail(path, "file", "an MP4 with a 'moov' index box", f"top-level boxes {kinds}")
