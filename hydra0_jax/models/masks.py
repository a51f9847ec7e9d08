"""Attention masks of the video DiT as static descriptions (appendix "Autoregressive Conversion Details";
architecture.md §1.6).

Full; block-causal over chunks of latent frames; the teacher-forcing two-stream mask over
`[clean ; noisy]` (clean tokens block-causal among themselves; noisy chunk i sees its own noisy chunk and
the clean chunks before i); each optionally capped to `max_frames` visible frames as sink (the first
chunk) + most recent window, exactly what the KV-cache rollout sees. `allowed(q_ids, k_ids)` is pure
integer arithmetic, so one rule serves numpy (tests), XLA (built in-graph from iotas) and the splash
kernel (evaluated inside the kernel).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def windowed(key_frame, end, max_frames, sink_frames):
  """Cap to sink frames + the most recent (max_frames - sink) frames before `end` (the cache view)."""
  if max_frames is None:
    return key_frame < end
  return (key_frame < end) & ((key_frame < sink_frames) | (key_frame >= end - (max_frames - sink_frames)))


@dataclasses.dataclass(frozen=True)
class FullMask:
  """Every query sees every key."""

  def allowed(self, q_ids, k_ids):
    return (q_ids >= 0) | (k_ids >= 0)


@dataclasses.dataclass(frozen=True)
class _ChunkedMask:
  frames: int
  tokens_per_frame: int
  chunk_frames: int = 7
  max_frames: int | None = None  # attention cap in latent frames (sink = first chunk); None: no cap

  def __post_init__(self):
    for name in ("frames", "tokens_per_frame", "chunk_frames"):
      if getattr(self, name) < 1:
        raise ValueError(f"{type(self).__name__}.{name}: expected >= 1, got {getattr(self, name)}")
    if self.max_frames is not None and self.max_frames < 2 * self.chunk_frames:
      raise ValueError(f"{type(self).__name__}.max_frames: expected >= 2*chunk_frames = "
                       f"{2 * self.chunk_frames} (sink + own chunk), got {self.max_frames}")

  @property
  def stream_tokens(self) -> int:
    return self.frames * self.tokens_per_frame

  def build(self) -> np.ndarray:
    """The dense boolean `[Lq, Lk]` mask (numpy)."""
    lq, lk = self.shape
    return np.asarray(self.allowed(np.arange(lq)[:, None], np.arange(lk)[None, :]))


@dataclasses.dataclass(frozen=True)
class BlockCausalMask(_ChunkedMask):
  """A token of frame f sees key frames < (chunk(f) + 1) * chunk_frames (full attention in a chunk)."""

  @property
  def shape(self) -> tuple[int, int]:
    return self.stream_tokens, self.stream_tokens

  def allowed(self, q_ids, k_ids):
    end = (q_ids // self.tokens_per_frame // self.chunk_frames + 1) * self.chunk_frames
    return windowed(k_ids // self.tokens_per_frame, end, self.max_frames, self.chunk_frames)


@dataclasses.dataclass(frozen=True)
class TeacherForcingMask(_ChunkedMask):
  """Two streams `[clean ; noisy]` of `frames` frames each (LongLive-2.0 teacher forcing).

  Clean queries: block-causal among clean keys. Noisy queries of chunk i: noisy keys of chunk i and
  clean keys of chunks < i. Nothing sees noisy keys of another chunk; clean never sees noisy.
  """

  @property
  def shape(self) -> tuple[int, int]:
    return 2 * self.stream_tokens, 2 * self.stream_tokens

  def allowed(self, q_ids, k_ids):
    n, tpf, c = self.stream_tokens, self.tokens_per_frame, self.chunk_frames
    q_noisy, k_noisy = q_ids >= n, k_ids >= n
    q_chunk = (q_ids % n) // tpf // c
    k_frame = (k_ids % n) // tpf
    end = (q_chunk + 1) * c
    clean_rule = windowed(k_frame, end, self.max_frames, c)  # the rollout's recache pass
    # The chunk being denoised: cached clean history (same window as its recache) before its start.
    noisy_history = clean_rule & (k_frame < end - c)
    same_chunk = k_frame // c == q_chunk
    return ((~q_noisy & ~k_noisy & clean_rule) | (q_noisy & ~k_noisy & noisy_history)
            | (q_noisy & k_noisy & same_chunk))


MaskSpec = FullMask | BlockCausalMask | TeacherForcingMask


def key_padding_mask(lengths: jax.Array, num_keys: int) -> jax.Array:
  """`[B, 1, 1, Lk]` boolean: key j of sample b is valid iff j < lengths[b]."""
  return (jnp.arange(num_keys)[None, :] < jnp.asarray(lengths)[:, None])[:, None, None, :]
