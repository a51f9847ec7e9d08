"""Attention of the video DiT: 3D RoPE, attention backends and the self-/cross-attention modules.

Wan-style attention (paper appendix "Wan2.2 Implementation"; architecture.md §1.4, §1.6):
- **3D RoPE**: head_dim d splits into t/h/w parts of d - 4(d//6), 2(d//6), 2(d//6) real dims (128 ->
  44/42/42); each part rotates adjacent pairs (2j, 2j+1) by pos * 10000^(-2j/D_part). Tokens are in
  (frame, row, col) order. Angles are computed in fp32 (Wan uses float64): cos/sin differ by about
  1e-6 + 2^-24 * angle (2.6e-5 at frame 1000, far below bf16 resolution; tested), and chunk offsets
  may be traced values.
- **Masks** (`models/masks.py`): static descriptions (full, block-causal, teacher-forcing two-stream, all
  optionally capped to the cache's sink + window view) that the backends below evaluate.
- **Backends**: `jax.nn.dot_product_attention` with "xla" (CPU, reference) or "cudnn" (GPU, bf16/fp16),
  and Pallas splash attention on TPU ("splash"; exercised on CPU only in Pallas interpret mode).
- **KV cache** (`models/kv_cache.py`): `SelfAttention` writes a chunk's K/V at its absolute chunk offset
  and attends to the sink + window + itself.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.models.kv_cache import KVCache, visible_length, write_chunk
from hydra0_jax.models.layers import Dense, RMSNorm
from hydra0_jax.models.masks import BlockCausalMask, FullMask, TeacherForcingMask

IMPLEMENTATIONS = ("xla", "cudnn", "splash", "auto", "xla+chunks", "cudnn+chunks", "auto+chunks")
CHUNKS = "+chunks"  # suffix: a chunked mask spec runs as one unmasked call per query chunk (`chunked_attention`)
SPLASH_BLOCK = 512  # splash tile size for long sequences; 128-aligned short ones use 128


# ---------------------------------------------------------------------------------------------------
# 3D RoPE


def rope_axis_dims(head_dim: int) -> tuple[int, int, int]:
  """Real dims of the (t, h, w) RoPE parts, as Wan: (d - 4(d//6), 2(d//6), 2(d//6))."""
  if head_dim % 2 or head_dim < 6:
    raise ValueError(f"head_dim: expected an even number >= 6, got {head_dim}")
  hw = 2 * (head_dim // 6)
  return head_dim - 2 * hw, hw, hw


def _inv_freq(dim: int, theta: float) -> np.ndarray:
  return (theta ** (-np.arange(0, dim, 2, dtype=np.float64) / dim)).astype(np.float32)


def rope_frequencies(frames: int, height: int, width: int, head_dim: int, *, frame_offset=0,
                     theta: float = 10000.0) -> tuple[jax.Array, jax.Array]:
  """(cos, sin), each fp32 `[frames*height*width, head_dim//2]`, one angle per (token, pair).

  Token order is (frame, row, col); frame positions are `frame_offset + arange(frames)` (an int or a
  traced int32 scalar: a chunk at its absolute offset). Two streams that share positions (teacher
  forcing) use `repeat_rope`.
  """
  dt, dh, dw = rope_axis_dims(head_dim)
  pos_t = (jnp.asarray(frame_offset, jnp.int32) + jnp.arange(frames, dtype=jnp.int32))
  ang_t = pos_t.astype(jnp.float32)[:, None] * _inv_freq(dt, theta)
  ang_h = jnp.arange(height, dtype=jnp.float32)[:, None] * _inv_freq(dh, theta)
  ang_w = jnp.arange(width, dtype=jnp.float32)[:, None] * _inv_freq(dw, theta)
  grid = (frames, height, width)
  angles = jnp.concatenate([
      jnp.broadcast_to(ang_t[:, None, None, :], grid + (dt // 2,)),
      jnp.broadcast_to(ang_h[None, :, None, :], grid + (dh // 2,)),
      jnp.broadcast_to(ang_w[None, None, :, :], grid + (dw // 2,)),
  ], axis=-1).reshape(frames * height * width, head_dim // 2)
  return jnp.cos(angles), jnp.sin(angles)


def repeat_rope(rope: tuple[jax.Array, jax.Array], times: int = 2) -> tuple[jax.Array, jax.Array]:
  """RoPE tables for `times` concatenated streams at the same positions (`[clean ; noisy]`)."""
  return tuple(jnp.concatenate([t] * times, axis=-2) for t in rope)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
  """Rotate adjacent pairs of `x[B, L, H, Dh]` by the angles of `cos/sin [L, Dh/2]` (or `[B, L, Dh/2]`).

  The complex view of Wan: (x_2j + i x_2j+1) * exp(i angle). Computed in fp32, returned in x's dtype.
  """
  pairs = x.astype(jnp.float32).reshape(*x.shape[:-1], x.shape[-1] // 2, 2)
  x1, x2 = pairs[..., 0], pairs[..., 1]
  c = cos[..., None, :] if cos.ndim == 3 else cos[None, :, None, :]
  s = sin[..., None, :] if sin.ndim == 3 else sin[None, :, None, :]
  out = jnp.stack([x1 * c - x2 * s, x1 * s + x2 * c], axis=-1)
  return out.reshape(x.shape).astype(x.dtype)


# ---------------------------------------------------------------------------------------------------
# Backends


def _resolve_implementation(implementation: str, dtype) -> str:
  if implementation not in IMPLEMENTATIONS:
    raise ValueError(f"implementation: expected one of {IMPLEMENTATIONS}, got {implementation!r}")
  implementation = implementation.removesuffix(CHUNKS)
  backend = jax.default_backend()
  half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
  if implementation == "auto":
    return {"tpu": "splash", "gpu": "cudnn" if half else "xla"}.get(backend, "xla")
  if implementation == "cudnn" and (backend != "gpu" or not half):
    raise ValueError(f"implementation='cudnn' needs a GPU backend and bf16/fp16 inputs; got backend "
                     f"{backend!r}, dtype {jnp.dtype(dtype).name} (use 'xla' or 'auto')")
  if implementation == "splash" and backend != "tpu":
    raise ValueError(f"implementation='splash' (Pallas TPU splash attention) needs a TPU backend; got "
                     f"{backend!r} (use 'xla', 'cudnn' or 'auto')")
  return implementation


def _dense_mask(mask, lq: int, lk: int):
  """None, or a 4D boolean mask from a spec (built in-graph from iotas) or an array."""
  if mask is None or isinstance(mask, FullMask):
    return None
  if isinstance(mask, (BlockCausalMask, TeacherForcingMask)):
    q_ids = jax.lax.broadcasted_iota(jnp.int32, (lq, lk), 0)
    k_ids = jax.lax.broadcasted_iota(jnp.int32, (lq, lk), 1)
    return mask.allowed(q_ids, k_ids)[None, None]
  mask = jnp.asarray(mask, bool)
  return mask.reshape((1,) * (4 - mask.ndim) + mask.shape)


def dot_product_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, mask=None,
                          key_lengths: jax.Array | None = None, implementation: str = "xla",
                          scale: float | None = None) -> jax.Array:
  """Softmax attention of `q[B, Lq, H, Dh]` over `k, v[B, Lk, H, Dh]` -> `[B, Lq, H, Dh]`.

  mask: None, a mask spec (`FullMask`, `BlockCausalMask`, `TeacherForcingMask`) or a boolean array
    broadcastable to `[B, H, Lq, Lk]` (True = attend). The splash path takes specs and key-only
    arrays `[B|1, 1, 1, Lk]`.
  key_lengths: optional int `[B]`; keys at index >= key_lengths[b] are ignored (key padding).
  implementation: "xla", "cudnn" (GPU, bf16/fp16 only; other dtypes raise), "splash" (TPU) or "auto"; with
    the suffix "+chunks" a block-causal or teacher-forcing spec runs through `chunked_attention` (no dense
    mask; other masks as without the suffix).
  scale: logit scale, default 1/sqrt(Dh).
  """
  if q.ndim != 4 or k.shape != v.shape or k.ndim != 4 or q.shape[::3] != k.shape[::3]:
    raise ValueError(f"q, k, v: expected [B, L, H, Dh] with matching B, Dh and k == v shapes; got "
                     f"{q.shape}, {k.shape}, {v.shape}")
  lq, lk = q.shape[1], k.shape[1]
  if isinstance(mask, (BlockCausalMask, TeacherForcingMask)) and mask.shape != (lq, lk):
    raise ValueError(f"mask: {type(mask).__name__} describes {mask.shape}, attention is {(lq, lk)}")
  scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else scale
  impl = _resolve_implementation(implementation, q.dtype)
  # Splash skips masked blocks itself; the others take a chunked spec as one unmasked call per query chunk.
  chunked = isinstance(mask, (BlockCausalMask, TeacherForcingMask))
  if implementation.endswith(CHUNKS) and impl != "splash" and chunked:
    if key_lengths is not None:
      raise ValueError("key_lengths: the chunked path takes the mask spec alone (got key lengths too)")
    return chunked_attention(q, k, v, mask, implementation=impl, scale=scale)
  if impl == "splash":
    return splash_attention(q, k, v, mask=mask, key_lengths=key_lengths, scale=scale)
  dense = _dense_mask(mask, lq, lk)
  if impl == "cudnn" and dense is not None:  # cuDNN takes the mask as a full-length bias
    dense = jnp.broadcast_to(dense, dense.shape[:2] + (lq, lk))
  if key_lengths is not None:
    key_lengths = jnp.asarray(key_lengths, jnp.int32)
  k, v = k.astype(q.dtype), v.astype(q.dtype)
  return jax.nn.dot_product_attention(q, k, v, mask=dense, scale=scale,
                                      key_value_seq_lengths=key_lengths, implementation=impl)


@functools.lru_cache(maxsize=64)
def chunk_groups(mask: BlockCausalMask | TeacherForcingMask) -> tuple[tuple[int, int, tuple], ...]:
  """Static `(q_start, q_end, key_runs)` per query chunk of a chunked mask spec (each stream's chunks).

  Every query of a chunk sees the same keys under these specs (block-causal, teacher forcing, capped or
  not); `key_runs` lists them as contiguous `(start, end)` ranges, in key order. Checked on each chunk's
  first and last query.
  """
  lq, lk = mask.shape
  step = mask.chunk_frames * mask.tokens_per_frame
  keys = np.arange(lk)
  groups = []
  for base in range(0, lq, mask.stream_tokens):
    for start in range(base, base + mask.stream_tokens, step):
      end = min(start + step, base + mask.stream_tokens)
      row = np.asarray(mask.allowed(np.array([start]), keys))
      if not np.array_equal(row, np.asarray(mask.allowed(np.array([end - 1]), keys))):
        raise ValueError(f"mask: {type(mask).__name__} is not constant over the query chunk [{start}, {end})")
      idx = np.flatnonzero(row)
      cuts = np.flatnonzero(np.diff(idx) > 1) + 1
      runs = tuple((int(r[0]), int(r[-1]) + 1) for r in np.split(idx, cuts) if len(r))
      groups.append((start, end, runs))
  return tuple(groups)


def chunked_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: BlockCausalMask | TeacherForcingMask, *,
                      implementation: str = "xla", scale: float | None = None) -> jax.Array:
  """`dot_product_attention` under a chunked mask spec without a dense mask (the "+chunks" backends).

  The mask is constant over each query chunk (`chunk_groups`), so each chunk's queries attend, unmasked, to
  their keys gathered into one contiguous block (padded to the longest chunk's count); the chunks are folded
  into the batch axis and the padding is a key length. One fused call then does what the dense
  `[Lq, Lk]` bias did, computing only visible blocks where the kernel skips padded keys (cuDNN's padding
  mask does). Costs the gathered K/V copies: about (number of chunks x longest visible set) keys.
  """
  groups = chunk_groups(mask)
  b, _, h, dh = q.shape
  qn = max(e - s for s, e, _ in groups)
  kn = max(sum(e - s for s, e in runs) for _, _, runs in groups)

  def pad(x, n):
    return jnp.pad(x, ((0, 0), (0, n - x.shape[1]), (0, 0), (0, 0)))

  def gather(x, runs):
    return pad(jnp.concatenate([x[:, s:e] for s, e in runs], axis=1), kn)

  fold = lambda xs: jnp.stack(xs, axis=1).reshape((b * len(groups),) + xs[0].shape[1:])  # noqa: E731
  qf = fold([pad(q[:, s:e], qn) for s, e, _ in groups])
  kf = fold([gather(k, runs) for _, _, runs in groups])
  vf = fold([gather(v, runs) for _, _, runs in groups])
  lengths = np.tile(np.array([sum(e - s for s, e in runs) for _, _, runs in groups], np.int32), b)
  out = jax.nn.dot_product_attention(qf, kf.astype(q.dtype), vf.astype(q.dtype), scale=scale,
                                     key_value_seq_lengths=jnp.asarray(lengths), implementation=implementation)
  out = out.reshape((b, len(groups), qn, h, dh))
  return jnp.concatenate([out[:, g, :e - s] for g, (s, e, _) in enumerate(groups)], axis=1)


def _round_up(n: int, m: int) -> int:
  return -(-n // m) * m


def _splash_len(n: int) -> tuple[int, int]:
  """(padded length, block): 128-aligned, and 512-aligned with 512 tiles once long enough."""
  block = SPLASH_BLOCK if n > 4 * SPLASH_BLOCK else 128
  return _round_up(n, block), block


def splash_attention(q, k, v, *, mask=None, key_lengths=None, scale: float | None = None,
                     interpret: bool = False) -> jax.Array:
  """`dot_product_attention` through Pallas splash attention (TPU; `interpret=True` runs anywhere).

  Sequences are padded to the tile size; padded and invalid keys are removed with segment ids
  (queries 0, invalid keys 1), padded query rows see every real key and are dropped. Mask specs
  become in-kernel computed masks (no dense [Lq, Lk] array). Untested on a real TPU.
  """
  from jax.experimental.pallas.ops.tpu import splash_attention as sa
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sa_mask

  b, lq, h, d = q.shape
  lk = k.shape[1]
  lq_pad, bq = _splash_len(lq)
  lk_pad, bk = _splash_len(lk)
  scale = 1.0 / math.sqrt(d) if scale is None else scale

  key_valid = jnp.ones((b, lk), bool)
  if key_lengths is not None:
    key_valid &= jnp.arange(lk)[None, :] < jnp.asarray(key_lengths)[:, None]
  if mask is None or isinstance(mask, FullMask):
    head_mask = sa.FullMask((lq_pad, lk_pad))
  elif isinstance(mask, (BlockCausalMask, TeacherForcingMask)):
    head_mask = _splash_spec_mask(mask, (lq_pad, lk_pad))
  else:
    mask = jnp.asarray(mask, bool)
    if mask.ndim != 4 or mask.shape[1:3] != (1, 1) or mask.shape[-1] != lk:
      raise ValueError(f"mask: splash takes mask specs or key-only masks [B|1, 1, 1, Lk={lk}]; got "
                       f"an array of shape {mask.shape}")
    key_valid &= mask[:, 0, 0, :]
    head_mask = sa.FullMask((lq_pad, lk_pad))
  kv_segments = jnp.pad((~key_valid).astype(jnp.int32), ((0, 0), (0, lk_pad - lk)),
                        constant_values=1)
  segments = sa.SegmentIds(q=jnp.zeros((b, lq_pad), jnp.int32), kv=kv_segments)

  blocks = sa.BlockSizes(block_q=bq, block_kv=bk, block_kv_compute=bk, block_q_dkv=bq,
                         block_kv_dkv=bk, block_kv_dkv_compute=bk, block_q_dq=bq, block_kv_dq=bk)
  kernel = sa.make_splash_mha(sa_mask.MultiHeadMask([head_mask] * h), block_sizes=blocks,
                              head_shards=1, q_seq_shards=1, interpret=interpret)

  def heads_major(x, length):  # [B, L, H, D] -> [B, H, L_pad, D]
    return jnp.pad(x, ((0, 0), (0, length - x.shape[1]), (0, 0), (0, 0))).transpose(0, 2, 1, 3)

  qh = heads_major(q * jnp.asarray(scale, q.dtype), lq_pad)  # the kernel does not scale logits
  kh, vh = heads_major(k.astype(q.dtype), lk_pad), heads_major(v.astype(q.dtype), lk_pad)
  out = jax.vmap(kernel)(qh, kh, vh, segment_ids=segments)
  return out[:, :, :lq].transpose(0, 2, 1, 3)


def _splash_spec_mask(spec, padded_shape: tuple[int, int]):
  """A splash computable mask evaluating `spec.allowed` inside the kernel; padded query rows see all.

  Built on `_ComputableMask`, the base of splash's own CausalMask / ChunkedCausalMask (which also use
  integer division in the kernel).
  """
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sa_mask
  lq = spec.shape[0]

  class SpecMask(sa_mask._ComputableMask):
    def __eq__(self, other):
      return isinstance(other, SpecMask) and other.spec_key == self.spec_key

    def __hash__(self):
      return hash(self.spec_key)

  head_mask = SpecMask(shape=padded_shape,
                       mask_function=lambda q_ids, k_ids: (q_ids >= lq) | spec.allowed(q_ids, k_ids))
  head_mask.spec_key = (spec, padded_shape)
  return head_mask


# ---------------------------------------------------------------------------------------------------
# Modules


class SelfAttention(nnx.Module):
  """Wan self-attention: q, k, v, o projections with bias, RMSNorm of q and k over the full
  heads*head_dim axis, 3D RoPE on q and k, softmax scale 1/sqrt(head_dim).

  Args:
    dim: model width (= num_heads * head_dim).
    num_heads: attention heads.
    qk_norm: RMS-normalise q and k (Wan's "rms_norm_across_heads").
    eps: RMSNorm epsilon.
    dtype, param_dtype: compute / storage dtypes.
    rngs: `nnx.Rngs`.
  """

  def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = True, eps: float = 1e-6,
               dtype: Any = jnp.float32, param_dtype: Any = jnp.float32, rngs: nnx.Rngs):
    if dim % num_heads:
      raise ValueError(f"dim: expected a multiple of num_heads={num_heads}, got {dim}")
    self.dim, self.num_heads, self.head_dim = dim, num_heads, dim // num_heads
    kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
    self.q = Dense(dim, dim, axes=("embed", "heads"), **kw)
    self.k = Dense(dim, dim, axes=("embed", "heads"), **kw)
    self.v = Dense(dim, dim, axes=("embed", "heads"), **kw)
    self.o = Dense(dim, dim, axes=("heads", "embed"), **kw)
    norm = lambda: RMSNorm(dim, eps, axes=("heads",), param_dtype=param_dtype)  # noqa: E731
    self.norm_q = norm() if qk_norm else nnx.data(None)
    self.norm_k = norm() if qk_norm else nnx.data(None)

  def _heads(self, x: jax.Array) -> jax.Array:
    return x.reshape(*x.shape[:-1], self.num_heads, self.head_dim)

  def __call__(self, x: jax.Array, *, rope: tuple[jax.Array, jax.Array] | None, mask=None,
               cache: KVCache | None = None, cache_write=None, implementation: str = "xla"):
    """`x[B, L, D]` -> `out[B, L, D]`, or `(out, new_cache)` when a cache is given.

    rope: `(cos, sin)` of `rope_frequencies` for these tokens (absolute positions), or None.
    mask: a mask spec or boolean array (see `dot_product_attention`); not with a cache.
    cache, cache_write: a `KVCache` and the absolute chunk index (int or int32 scalar) of `x`'s
      tokens; the chunk's K/V are written into their slots, then x attends to the cache's visible keys.
    """
    q, k = self.q(x), self.k(x)
    if self.norm_q is not None:
      q, k = self.norm_q(q), self.norm_k(k)
    q, k, v = self._heads(q), self._heads(k), self._heads(self.v(x))
    if rope is not None:
      q, k = apply_rope(q, *rope), apply_rope(k, *rope)
    if cache is None:
      out = dot_product_attention(q, k, v, mask=mask, implementation=implementation)
      return self.o(out.reshape(x.shape[:-1] + (self.dim,)))
    if mask is not None or cache_write is None:
      raise ValueError("cache: pass cache_write (the chunk index) and no mask; the cache defines the "
                       f"visible keys (got mask={type(mask).__name__}, cache_write={cache_write})")
    cache = write_chunk(cache, k, v, cache_write)
    # The visible keys are the cache's first slots (kv_cache.visible_length): a key length, not a dense mask,
    # so cuDNN runs its padding-masked kernel instead of reading a [Lq, Lk] bias on every call.
    lengths = jnp.broadcast_to(visible_length(cache, cache_write), (q.shape[0],))
    out = dot_product_attention(q, cache.k, cache.v, key_lengths=lengths, implementation=implementation)
    return self.o(out.reshape(x.shape[:-1] + (self.dim,))), cache


class CrossAttention(nnx.Module):
  """Wan cross-attention: q from x, k/v from an already-embedded context, own q/k RMSNorm, no RoPE.

  `context_dim` (default `dim`) is the context's width; a width other than `dim` gets the logical
  input axis "text_embed".
  """

  def __init__(self, dim: int, num_heads: int, context_dim: int | None = None, *,
               qk_norm: bool = True, eps: float = 1e-6, dtype: Any = jnp.float32,
               param_dtype: Any = jnp.float32, rngs: nnx.Rngs):
    if dim % num_heads:
      raise ValueError(f"dim: expected a multiple of num_heads={num_heads}, got {dim}")
    context_dim = dim if context_dim is None else context_dim
    self.dim, self.num_heads, self.head_dim = dim, num_heads, dim // num_heads
    ctx_axis = "embed" if context_dim == dim else "text_embed"
    kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
    self.q = Dense(dim, dim, axes=("embed", "heads"), **kw)
    self.k = Dense(context_dim, dim, axes=(ctx_axis, "heads"), **kw)
    self.v = Dense(context_dim, dim, axes=(ctx_axis, "heads"), **kw)
    self.o = Dense(dim, dim, axes=("heads", "embed"), **kw)
    norm = lambda: RMSNorm(dim, eps, axes=("heads",), param_dtype=param_dtype)  # noqa: E731
    self.norm_q = norm() if qk_norm else nnx.data(None)
    self.norm_k = norm() if qk_norm else nnx.data(None)

  def context_kv(self, context: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normalised K and V `[B, Lc, H, Dh]` of a context; computed once per prompt in a rollout."""
    k = self.k(context)
    if self.norm_k is not None:
      k = self.norm_k(k)
    shape = context.shape[:-1] + (self.num_heads, self.head_dim)
    return k.reshape(shape), self.v(context).reshape(shape)

  def __call__(self, x: jax.Array, context: jax.Array | None = None, *,
               context_kv: tuple[jax.Array, jax.Array] | None = None,
               context_lengths: jax.Array | None = None, implementation: str = "xla") -> jax.Array:
    """`x[B, L, D]` attends to `context[B, Lc, context_dim]` (or precomputed `context_kv`).

    context_lengths: optional int `[B]`, valid context tokens per sample (key padding).
    """
    if (context is None) == (context_kv is None):
      raise ValueError("CrossAttention: pass exactly one of context and context_kv")
    k, v = self.context_kv(context) if context_kv is None else context_kv
    q = self.q(x)
    if self.norm_q is not None:
      q = self.norm_q(q)
    q = q.reshape(*x.shape[:-1], self.num_heads, self.head_dim)
    out = dot_product_attention(q, k, v, key_lengths=context_lengths, implementation=implementation)
    return self.o(out.reshape(x.shape[:-1] + (self.dim,)))
