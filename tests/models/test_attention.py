"""models/attention.py: 3D RoPE, masks, backends, KV cache and the attention modules.

References: numpy float64 written from the equations (complex RoPE with per-axis tables, softmax
attention), hand-written loops over (query frame, key frame) rules for the masks, and diffusers'
`WanRotaryPosEmbed` / `WanTransformerBlock.attn1/attn2` (torch CPU) with copied weights. The cache is
checked against one full forward under the equivalent windowed block-causal / teacher-forcing masks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax.models import attention as attn
from hydra0_jax.models import kv_cache, masks


def _rand(seed, shape):
  return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# RoPE


def _rope_numpy(x, frames, height, width, frame_offset=0, theta=10000.0):
  """float64 complex reference: x[B, L, H, Dh] with one table per axis, pairs (2j, 2j+1)."""
  d = x.shape[-1]
  dims = (d - 4 * (d // 6), 2 * (d // 6), 2 * (d // 6))
  pos = np.stack(np.meshgrid(np.arange(frames) + frame_offset, np.arange(height), np.arange(width),
                             indexing="ij"), -1).reshape(-1, 3)
  angles = np.concatenate([np.outer(pos[:, a], theta ** (-np.arange(0, dims[a], 2) / dims[a]))
                           for a in range(3)], axis=1)  # [L, d/2]
  z = x[..., 0::2].astype(np.float64) + 1j * x[..., 1::2].astype(np.float64)
  z = z * np.exp(1j * angles)[None, :, None, :]
  out = np.empty(x.shape, np.float64)
  out[..., 0::2], out[..., 1::2] = z.real, z.imag
  return out


def test_rope_axis_split_as_wan():
  assert attn.rope_axis_dims(128) == (44, 42, 42)
  assert attn.rope_axis_dims(12) == (4, 4, 4)
  with pytest.raises(ValueError, match="head_dim"):
    attn.rope_axis_dims(13)


@pytest.mark.parametrize("frame_offset", [0, 5])
def test_rope_matches_complex_numpy(frame_offset):
  frames, height, width, head_dim = 3, 2, 3, 16
  x = _rand(0, (2, frames * height * width, 2, head_dim))
  cos, sin = attn.rope_frequencies(frames, height, width, head_dim, frame_offset=frame_offset)
  got = attn.apply_rope(jnp.asarray(x), cos, sin)
  want = _rope_numpy(x, frames, height, width, frame_offset)
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


def test_rope_offsets_traced_and_fp32_error_negligible():
  full = attn.rope_frequencies(6, 2, 3, 12)
  chunk = jax.jit(lambda o: attn.rope_frequencies(2, 2, 3, 12, frame_offset=o))(jnp.int32(4))
  for a, b in zip(full, chunk):
    np.testing.assert_array_equal(np.asarray(a)[4 * 6:], np.asarray(b))
  # fp32 angles vs Wan's float64, far along a long rollout: a few ulp of the angle, no more.
  d, offset = 128, 1000
  cos, sin = attn.rope_frequencies(4, 3, 5, d, frame_offset=offset)
  x = np.zeros((1, 60, 1, d), np.float32)
  x[..., 0::2] = 1.0  # z = 1: the rotated vector is exp(i angle)
  want = _rope_numpy(x, 4, 3, 5, offset)[0, :, 0]
  max_angle = offset + 3
  bound = 2 * max_angle * 2.0 ** -24 + 2e-6  # rounding of the angle + fp32 cos/sin
  assert np.abs(np.asarray(cos) - want[:, 0::2]).max() < bound
  assert np.abs(np.asarray(sin) - want[:, 1::2]).max() < bound


def test_rope_tables_match_diffusers():
  torch = pytest.importorskip("torch")
  from diffusers.models.transformers.transformer_wan import WanRotaryPosEmbed

  frames, height, width, head_dim = 3, 4, 5, 12
  rope = WanRotaryPosEmbed(head_dim, (1, 2, 2), max_seq_len=32)
  freqs_cos, freqs_sin = rope(torch.zeros(1, 4, frames, 2 * height, 2 * width))
  cos, sin = attn.rope_frequencies(frames, height, width, head_dim)
  np.testing.assert_allclose(np.asarray(cos), freqs_cos[0, :, 0, 0::2].numpy(), atol=1e-6)
  np.testing.assert_allclose(np.asarray(sin), freqs_sin[0, :, 0, 1::2].numpy(), atol=1e-6)
  # the interleaved diffusers tables repeat each angle for both members of a pair
  np.testing.assert_array_equal(freqs_cos[0, :, 0, 0::2].numpy(), freqs_cos[0, :, 0, 1::2].numpy())


# ------------------------------------------------------------------------------------------------
# Masks


def _expand(frame_mask, tpf):
  return np.repeat(np.repeat(frame_mask, tpf, 0), tpf, 1)


def _visible_history(chunk, chunk_frames, max_frames):
  """Key frames a chunk sees through the cache: sink + the window before it + itself."""
  start, end = chunk * chunk_frames, (chunk + 1) * chunk_frames
  seen = set(range(end))
  if max_frames is not None:
    window = max_frames - 2 * chunk_frames  # cap minus sink minus own chunk
    seen = set(range(chunk_frames)) | set(range(max(0, start - window), start)) | set(range(start, end))
  return seen


def _block_causal_loop(frames, tpf, chunk_frames, max_frames):
  m = np.zeros((frames, frames), bool)
  for fq in range(frames):
    for fk in _visible_history(fq // chunk_frames, chunk_frames, max_frames):
      if fk < frames:
        m[fq, fk] = True
  return _expand(m, tpf)


def _teacher_forcing_loop(frames, tpf, chunk_frames, max_frames):
  m = np.zeros((2 * frames, 2 * frames), bool)  # frame index; >= frames is the noisy stream
  for fq in range(frames):
    chunk = fq // chunk_frames
    seen = {fk for fk in _visible_history(chunk, chunk_frames, max_frames) if fk < frames}
    for fk in seen:
      m[fq, fk] = True  # clean -> clean, block-causal
      if fk < chunk * chunk_frames:
        m[frames + fq, fk] = True  # noisy -> clean history strictly before its chunk
    for fk in range(chunk * chunk_frames, min(frames, (chunk + 1) * chunk_frames)):
      m[frames + fq, frames + fk] = True  # noisy -> its own noisy chunk
  return _expand(m, tpf)


@pytest.mark.parametrize("max_frames", [None, 8])
def test_masks_match_frame_rule_loops(max_frames):
  frames, tpf, chunk = 14, 3, 3  # 14 frames: the last chunk is partial
  bc = masks.BlockCausalMask(frames, tpf, chunk, max_frames=max_frames)
  assert bc.shape == (frames * tpf,) * 2
  np.testing.assert_array_equal(bc.build(), _block_causal_loop(frames, tpf, chunk, max_frames))
  tf = masks.TeacherForcingMask(frames, tpf, chunk, max_frames=max_frames)
  assert tf.shape == (2 * frames * tpf,) * 2
  np.testing.assert_array_equal(tf.build(), _teacher_forcing_loop(frames, tpf, chunk, max_frames))
  with pytest.raises(ValueError, match="max_frames"):
    masks.BlockCausalMask(frames, tpf, chunk, max_frames=5)


# ------------------------------------------------------------------------------------------------
# Backends


def _attention_numpy(q, k, v, mask=None, scale=None):
  q, k, v = (a.astype(np.float64) for a in (q, k, v))
  scale = 1 / np.sqrt(q.shape[-1]) if scale is None else scale
  logits = np.einsum("bqhd,bkhd->bhqk", q, k) * scale
  if mask is not None:
    logits = np.where(np.broadcast_to(mask, logits.shape), logits, -np.inf)
  p = np.exp(logits - logits.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  return np.einsum("bhqk,bkhd->bqhd", p, v)


def _qkv(seed, b, lq, lk, h=2, d=8):
  return _rand(seed, (b, lq, h, d)), _rand(seed + 1, (b, lk, h, d)), _rand(seed + 2, (b, lk, h, d))


def test_dot_product_attention_masks_and_key_padding_vs_numpy():
  frames, tpf, chunk = 6, 4, 2
  spec_bc = masks.BlockCausalMask(frames, tpf, chunk)
  spec_tf = masks.TeacherForcingMask(frames // 2, tpf, chunk)
  q, k, v = _qkv(0, 2, 24, 24)
  for mask, dense in [(None, None), (masks.FullMask(), None), (spec_bc, spec_bc.build()),
                      (spec_tf, spec_tf.build()), (spec_bc.build()[None, None], spec_bc.build())]:
    got = attn.dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=mask)
    np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, dense), atol=2e-6)
  # key padding (cross-attention contexts): per-sample valid lengths, plus a custom scale
  q, k, v = _qkv(3, 2, 5, 9)
  lengths = np.array([9, 4])
  pad = np.arange(9)[None, None, None, :] < lengths[:, None, None, None]
  got = attn.dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v),
                                   key_lengths=jnp.asarray(lengths), scale=0.3)
  np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, pad, scale=0.3), atol=2e-6)
  np.testing.assert_array_equal(np.asarray(masks.key_padding_mask(lengths, 9)), pad)
  with pytest.raises(ValueError, match="describes"):
    attn.dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=spec_bc)


def test_backend_selection_errors_off_accelerator():
  q = jnp.zeros((1, 4, 2, 8), jnp.bfloat16)
  with pytest.raises(ValueError, match="TPU"):
    attn.dot_product_attention(q, q, q, implementation="splash")
  with pytest.raises(ValueError, match="GPU"):
    attn.dot_product_attention(q, q, q, implementation="cudnn")
  with pytest.raises(ValueError, match="implementation"):
    attn.dot_product_attention(q, q, q, implementation="flash")
  # "auto" on CPU is XLA
  np.testing.assert_array_equal(
      np.asarray(attn.dot_product_attention(q, q, q, implementation="auto"), np.float32),
      np.asarray(attn.dot_product_attention(q, q, q), np.float32))


def test_chunked_path_vs_numpy_and_its_gradient():
  """"+chunks": each query chunk's keys gathered into one unmasked call (cap, partial last chunk, gaps)."""
  cases = [masks.BlockCausalMask(7, 3, 2), masks.BlockCausalMask(9, 3, 2, max_frames=5),
           masks.TeacherForcingMask(7, 3, 2), masks.TeacherForcingMask(9, 3, 2, max_frames=5)]
  for i, mask in enumerate(cases):
    lq = mask.shape[0]
    q, k, v = _qkv(30 + 3 * i, 2, lq, lq)
    got = attn.dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=mask,
                                     implementation="xla+chunks", scale=0.4)
    np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, mask.build(), scale=0.4), atol=2e-6)
  # the cap leaves a gap between the sink and the window: the last chunk's keys are two runs
  assert attn.chunk_groups(cases[1])[-1][2] == ((0, 6), (21, 27))  # sink frames 0-1, then frames 7-8
  # the gradient through the gathers and the padding equals the dense-mask path's
  mask = cases[3]
  q, k, v = (jnp.asarray(a) for a in _qkv(50, 1, mask.shape[0], mask.shape[0]))
  loss = lambda impl: lambda q, k, v: (attn.dot_product_attention(  # noqa: E731
      q, k, v, mask=mask, implementation=impl) ** 2).sum()
  for got, want in zip(jax.grad(loss("xla+chunks"), (0, 1, 2))(q, k, v), jax.grad(loss("xla"), (0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
  with pytest.raises(ValueError, match="key_lengths"):
    attn.dot_product_attention(q, k, v, mask=mask, key_lengths=jnp.array([3]), implementation="xla+chunks")


def test_splash_path_in_interpret_mode_vs_numpy():
  """The TPU wrapper (padding, segment ids, in-kernel spec masks) run by the Pallas interpreter."""
  frames, tpf, chunk, cap = 10, 5, 2, 6  # 50 and 100 tokens: padded to the 128 tile
  q, k, v = _qkv(10, 2, 50, 50, d=16)
  bc = masks.BlockCausalMask(frames, tpf, chunk, max_frames=cap)
  lengths = np.array([50, 33])
  pad = np.arange(50)[None, None, None, :] < lengths[:, None, None, None]
  got = attn.splash_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=bc,
                              key_lengths=jnp.asarray(lengths), interpret=True)
  np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, bc.build() & pad), atol=1e-5)
  # the kernel's custom backward, through the same wrapper
  def loss(fn, q):
    return (fn(q, jnp.asarray(k), jnp.asarray(v), mask=bc) ** 2).sum()

  splash = lambda *a, **kw: attn.splash_attention(*a, **kw, interpret=True)  # noqa: E731
  want_grad = jax.grad(lambda q: loss(attn.dot_product_attention, q))(jnp.asarray(q))
  got_grad = jax.grad(lambda q: loss(splash, q))(jnp.asarray(q))
  np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), atol=1e-4)
  tf = masks.TeacherForcingMask(frames, tpf, chunk, max_frames=cap)
  q, k, v = _qkv(20, 1, 100, 100, d=16)
  got = attn.splash_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=tf, interpret=True)
  np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, tf.build()), atol=1e-5)
  key_only = (np.arange(100) % 3 != 1)[None, None, None, :]
  got = attn.splash_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=key_only,
                              interpret=True)
  np.testing.assert_allclose(np.asarray(got), _attention_numpy(q, k, v, key_only), atol=1e-5)
  with pytest.raises(ValueError, match="key-only"):
    attn.splash_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), mask=tf.build()[None, None])


# ------------------------------------------------------------------------------------------------
# Modules vs diffusers


def _copy_linear(dense, linear):
  dense.kernel.set_value(jnp.asarray(linear.weight.detach().numpy().T))
  dense.bias.set_value(jnp.asarray(linear.bias.detach().numpy()))


def _copy_attention(ours, theirs):
  for name, linear in [("q", theirs.to_q), ("k", theirs.to_k), ("v", theirs.to_v),
                       ("o", theirs.to_out[0])]:
    _copy_linear(getattr(ours, name), linear)
  ours.norm_q.scale.set_value(jnp.asarray(theirs.norm_q.weight.detach().numpy()))
  ours.norm_k.scale.set_value(jnp.asarray(theirs.norm_k.weight.detach().numpy()))


def _rel_err(got, want):
  return np.abs(np.asarray(got, np.float64) - want).max() / np.abs(want).max()


@pytest.fixture(scope="module")
def wan_block():
  torch = pytest.importorskip("torch")
  from diffusers.models.transformers.transformer_wan import WanRotaryPosEmbed, WanTransformerBlock

  torch.manual_seed(0)
  block = WanTransformerBlock(dim=24, ffn_dim=32, num_heads=2, cross_attn_norm=True, eps=1e-6).eval()
  with torch.no_grad():  # non-trivial norm weights, so a dropped or misplaced norm would show
    for a in (block.attn1, block.attn2):
      a.norm_q.weight.uniform_(0.5, 1.5)
      a.norm_k.weight.uniform_(0.5, 1.5)
  return torch, block, WanRotaryPosEmbed(12, (1, 2, 2), max_seq_len=32)


def test_self_attention_matches_diffusers_attn1(wan_block):
  torch, block, rope_t = wan_block
  frames, height, width = 3, 2, 3
  x = _rand(30, (2, frames * height * width, 24))
  with torch.no_grad():
    rotary = rope_t(torch.zeros(1, 4, frames, 2 * height, 2 * width))
    want = block.attn1(torch.from_numpy(x), None, None, rotary).numpy()
  ours = attn.SelfAttention(24, 2, eps=1e-6, rngs=nnx.Rngs(0))
  _copy_attention(ours, block.attn1)
  got = ours(jnp.asarray(x), rope=attn.rope_frequencies(frames, height, width, 12))
  assert _rel_err(got, want) < 1e-5


def test_cross_attention_matches_diffusers_attn2_with_padding(wan_block):
  torch, block, _ = wan_block
  x, context = _rand(31, (2, 10, 24)), _rand(32, (2, 7, 24))
  ours = attn.CrossAttention(24, 2, eps=1e-6, rngs=nnx.Rngs(0))
  _copy_attention(ours, block.attn2)
  lengths = np.array([7, 3])
  key_mask = torch.from_numpy(np.arange(7)[None, None, None, :] < lengths[:, None, None, None])
  with torch.no_grad():
    want = block.attn2(torch.from_numpy(x), torch.from_numpy(context), None, None).numpy()
    want_pad = block.attn2(torch.from_numpy(x), torch.from_numpy(context), key_mask, None).numpy()
  assert _rel_err(ours(jnp.asarray(x), jnp.asarray(context)), want) < 1e-5
  got_pad = ours(jnp.asarray(x), jnp.asarray(context), context_lengths=jnp.asarray(lengths))
  assert _rel_err(got_pad, want_pad) < 1e-5
  kv = ours.context_kv(jnp.asarray(context))
  assert _rel_err(ours(jnp.asarray(x), context_kv=kv), want) < 1e-5
  assert _rel_err(got_pad, want) > 1e-3  # padding really changed something


# ------------------------------------------------------------------------------------------------
# KV cache

CHUNK, TPF, HEIGHT, WIDTH, CAP = 3, 4, 2, 2, 8  # ring of 5 frames: chunks wrap around its end
DIM, HEADS = 24, 2


def _model(seed=0):
  return attn.SelfAttention(DIM, HEADS, rngs=nnx.Rngs(seed))


def _chunks(x, n):
  return jnp.stack(jnp.split(x, n, axis=1))  # [n, B, chunk tokens, D]


def _rollout(model, clean_chunks, first_inputs):
  """A jitted lax.scan over chunks: each chunk is called with `first_inputs` (denoising steps with
  other inputs), then with its clean tokens (the recache); returns every call's outputs."""
  graphdef, params = nnx.split(model)
  batch = clean_chunks.shape[1]

  @jax.jit
  def run(params, clean_chunks, first_inputs):
    def step(cache, inputs):
      c, clean, firsts = inputs
      layer = nnx.merge(graphdef, params)
      rope = attn.rope_frequencies(CHUNK, HEIGHT, WIDTH, DIM // HEADS, frame_offset=c * CHUNK)
      outs = []
      for x in list(firsts) + [clean]:
        out, cache = layer(x, rope=rope, cache=cache, cache_write=c)
        outs.append(out)
      return cache, jnp.stack(outs)

    cache = kv_cache.init_cache(batch, HEADS, DIM // HEADS, tokens_per_frame=TPF, chunk_frames=CHUNK,
                            max_frames=CAP)
    n = clean_chunks.shape[0]
    return jax.lax.scan(step, cache, (jnp.arange(n, dtype=jnp.int32), clean_chunks, first_inputs))

  return run(params, clean_chunks, first_inputs)


def test_cached_rollout_equals_windowed_block_causal_forward():
  n = 5  # 15 frames > the 8-frame cap: the window rolls
  frames = n * CHUNK
  model = _model()
  x = jnp.asarray(_rand(40, (2, frames * TPF, DIM)))
  noise = jnp.asarray(_rand(41, (n, 2, 2, CHUNK * TPF, DIM)))  # two earlier writes per chunk
  cache, outs = _rollout(model, _chunks(x, n), noise)
  cached = jnp.concatenate(list(outs[:, -1]), axis=1)
  rope = attn.rope_frequencies(frames, HEIGHT, WIDTH, DIM // HEADS)
  full = model(x, rope=rope, mask=masks.BlockCausalMask(frames, TPF, CHUNK, max_frames=CAP))
  np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=2e-5, rtol=1e-5)
  # the window really rolled: an uncapped block-causal forward differs on the last chunks
  uncapped = model(x, rope=rope, mask=masks.BlockCausalMask(frames, TPF, CHUNK))
  assert np.abs(np.asarray(uncapped - full)[:, -CHUNK * TPF:]).max() > 1e-3
  # sink frames 0-2, then the last 5 frames (10..14) in their ring slots
  np.testing.assert_array_equal(np.asarray(cache.frame_pos), [0, 1, 2, 13, 14, 10, 11, 12])


def test_teacher_forcing_equals_cached_rollout_on_clean_context():
  n = 4
  frames = n * CHUNK
  model = _model(1)
  clean = jnp.asarray(_rand(50, (1, frames * TPF, DIM)))
  noisy = jnp.asarray(_rand(51, (1, frames * TPF, DIM)))
  # rollout: chunk i denoised (noisy tokens) against the cached clean chunks < i, then recached clean
  _, outs = _rollout(model, _chunks(clean, n), _chunks(noisy, n)[:, None])
  rollout_noisy = jnp.concatenate(list(outs[:, 0]), axis=1)
  rollout_clean = jnp.concatenate(list(outs[:, 1]), axis=1)
  rope = attn.repeat_rope(attn.rope_frequencies(frames, HEIGHT, WIDTH, DIM // HEADS))
  mask = masks.TeacherForcingMask(frames, TPF, CHUNK, max_frames=CAP)
  tf = model(jnp.concatenate([clean, noisy], axis=1), rope=rope, mask=mask)
  np.testing.assert_allclose(np.asarray(tf[:, frames * TPF:]), np.asarray(rollout_noisy),
                             atol=2e-5, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(tf[:, :frames * TPF]), np.asarray(rollout_clean),
                             atol=2e-5, rtol=1e-5)


def test_stacked_cache_scans_over_layers():
  layers = kv_cache.init_cache(2, HEADS, DIM // HEADS, tokens_per_frame=TPF, chunk_frames=CHUNK,
                           max_frames=CAP, layers=3)
  assert layers.k.shape == (3, 2, CAP * TPF, HEADS, DIM // HEADS) and layers.frame_pos.shape == (3, CAP)
  k_chunk = jnp.ones((2, CHUNK * TPF, HEADS, DIM // HEADS))

  def body(_, cache):
    cache = kv_cache.write_chunk(cache, k_chunk, k_chunk, 4)
    return None, cache

  _, layers = jax.lax.scan(body, None, layers)
  frames = 4 * CHUNK + np.arange(CHUNK)  # frames 12-14 go to ring slots 3 + (f - 3) % 5
  np.testing.assert_array_equal(np.asarray(layers.frame_pos[:, 3 + (frames - 3) % 5]),
                                np.broadcast_to(frames, (3, CHUNK)))


def test_visible_keys_are_the_prefix_the_key_length_names():
  # the cached attention passes a key length instead of the visible-key mask: valid only while the visible
  # keys are the buffer's first slots, through the sink, the filling ring and its wrap (cap 8, chunks of 3)
  cache = kv_cache.init_cache(1, HEADS, DIM // HEADS, tokens_per_frame=TPF, chunk_frames=CHUNK, max_frames=CAP)
  k_chunk = jnp.zeros((1, CHUNK * TPF, HEADS, DIM // HEADS))
  slots = np.arange(CAP * TPF)
  for c in range(6):
    for _ in range(2):  # a denoising call, then the recache, write the same slots
      cache = kv_cache.write_chunk(cache, k_chunk, k_chunk, c)
      n = int(kv_cache.visible_length(cache, c))
      np.testing.assert_array_equal(np.asarray(kv_cache.visible_keys(cache, c)), slots < n)
      assert n == min((c + 1) * CHUNK, CAP) * TPF


def test_cache_argument_errors():
  model = _model()
  cache = kv_cache.init_cache(1, HEADS, DIM // HEADS, tokens_per_frame=TPF, chunk_frames=CHUNK,
                          max_frames=CAP)
  rope = attn.rope_frequencies(CHUNK, HEIGHT, WIDTH, DIM // HEADS)
  x = jnp.zeros((1, CHUNK * TPF, DIM))
  with pytest.raises(ValueError, match="cache_write"):
    model(x, rope=rope, cache=cache)
  with pytest.raises(ValueError, match="chunk_frames"):
    model(x[:, :-1], rope=None, cache=cache, cache_write=0)
  with pytest.raises(ValueError, match="max_frames"):
    kv_cache.init_cache(1, HEADS, DIM // HEADS, tokens_per_frame=TPF, chunk_frames=CHUNK, max_frames=5)
