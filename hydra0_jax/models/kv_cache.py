"""The chunk KV cache of the causal rollout (architecture.md §1.6: 7-latent chunks, a 24-latent cap; appendix
"Autoregressive Conversion Details").

Per layer, a fixed buffer of `max_frames` frame slots: the sink (chunk 0) and a ring of
`max_frames - chunk_frames` frames. Chunk c writes its frames into the slots of their absolute frame
indices, so repeated calls for one chunk (denoising steps, then the clean recache pass) overwrite the
same slots. Chunks must be written in order (each any number of times); then the ring holds exactly the
most recent window. All shapes are static, so the rollout can `lax.scan` over chunks carrying the cache.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from hydra0_jax.models.masks import windowed

# Logical axis names of the cache leaves (a DiT stacks them with a leading "layers" axis).
CACHE_AXES = {"k": ("batch", "tokens", "heads", "kv"), "v": ("batch", "tokens", "heads", "kv"),
              "frame_pos": ("frames",)}


@struct.dataclass
class KVCache:
  """One layer's cache. A DiT stacks these with a leading layers axis (every leaf gets it)."""
  k: jax.Array  # [B, S, H, Dh], S = max_frames * tokens_per_frame; keys RoPE'd at absolute positions
  v: jax.Array  # [B, S, H, Dh]
  frame_pos: jax.Array  # [max_frames] int32: absolute latent frame held by each frame slot, -1 empty
  tokens_per_frame: int = struct.field(pytree_node=False)
  chunk_frames: int = struct.field(pytree_node=False)
  max_frames: int = struct.field(pytree_node=False)

  @property
  def chunk_tokens(self) -> int:
    return self.chunk_frames * self.tokens_per_frame

  @property
  def ring_frames(self) -> int:
    return self.max_frames - self.chunk_frames  # the sink is the first chunk


def init_cache(batch: int, num_heads: int, head_dim: int, *, tokens_per_frame: int,
               chunk_frames: int = 7, max_frames: int = 24, dtype: Any = jnp.float32,
               layers: int | None = None) -> KVCache:
  """An empty cache (zeros, every slot at position -1); `layers` adds a leading stacked-layer axis."""
  if max_frames < 2 * chunk_frames:
    raise ValueError(f"max_frames: expected >= 2*chunk_frames = {2 * chunk_frames} (sink + own chunk), "
                     f"got {max_frames}")
  lead = () if layers is None else (layers,)
  shape = lead + (batch, max_frames * tokens_per_frame, num_heads, head_dim)
  return KVCache(k=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype),
                 frame_pos=jnp.full(lead + (max_frames,), -1, jnp.int32),
                 tokens_per_frame=tokens_per_frame, chunk_frames=chunk_frames, max_frames=max_frames)


def frame_slot(cache: KVCache, frame) -> jax.Array:
  """Slot of an absolute latent frame: itself in the sink, else its place in the ring."""
  frame = jnp.asarray(frame, jnp.int32)
  sink = cache.chunk_frames
  return jnp.where(frame < sink, frame, sink + (frame - sink) % cache.ring_frames)


def write_chunk(cache: KVCache, k_chunk: jax.Array, v_chunk: jax.Array, chunk_index) -> KVCache:
  """Write chunk `chunk_index`'s K/V `[B, chunk_tokens, H, Dh]` into the slots of its frames.

  One `dynamic_update_slice` per frame (a chunk may wrap around the ring end); writing the same chunk
  again overwrites the same slots.
  """
  if k_chunk.shape[1] != cache.chunk_tokens or k_chunk.shape != v_chunk.shape:
    raise ValueError(f"k_chunk, v_chunk: expected [B, {cache.chunk_tokens}, H, Dh] (chunk_frames * "
                     f"tokens_per_frame), got {k_chunk.shape}, {v_chunk.shape}")
  tpf = cache.tokens_per_frame
  k, v, pos = cache.k, cache.v, cache.frame_pos
  first = jnp.asarray(chunk_index, jnp.int32) * cache.chunk_frames
  zero = jnp.zeros((), jnp.int32)
  for j in range(cache.chunk_frames):
    slot = frame_slot(cache, first + j)
    start = (zero, slot * tpf, zero, zero)
    k = jax.lax.dynamic_update_slice(k, k_chunk[:, j * tpf:(j + 1) * tpf].astype(k.dtype), start)
    v = jax.lax.dynamic_update_slice(v, v_chunk[:, j * tpf:(j + 1) * tpf].astype(v.dtype), start)
    pos = jax.lax.dynamic_update_slice(pos, (first + j)[None], (slot,))
  return cache.replace(k=k, v=v, frame_pos=pos)


def visible_keys(cache: KVCache, chunk_index) -> jax.Array:
  """`[S]` boolean: the keys chunk `chunk_index` attends to (sink + window + itself, filled slots).

  The same rule as `BlockCausalMask(max_frames=...)`; with in-order writes it keeps every filled slot.
  """
  end = (jnp.asarray(chunk_index, jnp.int32) + 1) * cache.chunk_frames
  pos = cache.frame_pos
  frames = (pos >= 0) & windowed(pos, end, cache.max_frames, cache.chunk_frames)
  return jnp.repeat(frames, cache.tokens_per_frame, total_repeat_length=cache.k.shape[1])


def visible_length(cache: KVCache, chunk_index) -> jax.Array:
  """int32 scalar: how many keys chunk `chunk_index` attends to; they are the cache's first slots.

  With in-order writes the filled slots are a prefix of the buffer (the sink, then the ring filled from its
  start; once the ring has wrapped every slot is filled) and `visible_keys` keeps every filled slot, so the
  visible keys are exactly `[0, visible_length)`. Attention then takes this as a key length (a padding
  mask that fused kernels such as cuDNN's apply without materialising an [Lq, Lk] bias).
  """
  return jnp.sum(visible_keys(cache, chunk_index), dtype=jnp.int32)
