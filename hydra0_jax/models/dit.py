"""The Wan-style video DiT (paper §2.2, §4.1 and appendix "Wan2.2 Implementation"; architecture.md §1.4, §4).

One module serves every stage: bidirectional training, block-causal teacher forcing (a `mask` and
shared `rope` for `[clean ; noisy]`), KV-cache rollout (`cache`, `cache_write`), DMD and the world-action
heads (`features`). The architecture follows Wan2.1/2.2 `WanModel` (notes motion_conditioning.md §3.2):

  tokens = PatchEmbed(1,2,2)(latents)                      a Dense over flattened (pt, ph, pw, C) patches
  e  = Linear(SiLU(Linear(sinusoid_256(t))))               Wan's [cos, sin] order, fp32
  e0 = Linear(SiLU(e)) -> [.., 6, D]                       per sample [B] or per latent frame [B, T]
  ctx = Linear(GELU_tanh(Linear(pad_512(context))))
  per block (modulation table (6, D) + e0 -> shift/scale/gate for self-attention and FFN):
    x += gate_sa * SelfAttn(LN(x)(1 + scale_sa) + shift_sa)      (3D RoPE, QK RMSNorm)
    x += CrossAttn(LN_affine(x), ctx)
    x += gate_ff * FFN(LN(x)(1 + scale_ff) + shift_ff)          (GELU-tanh)
  head: table (2, D) + e -> shift/scale; LN -> modulate -> Linear(D, pt*ph*pw*C_out) -> unpatchify.

Modulation stays `[B, Tm, 6, D]` (Tm = 1 or T) and is broadcast over each frame's tokens by viewing
tokens as `[B, Tm, L/Tm, D]`; it is never materialised per token. Blocks are created stacked (a leading
"layers" axis on every parameter) and run by one `jax.lax.scan` whose body is `jax.checkpoint`-ed with
the config's remat policy, so 30-40 layers compile one block. Token order is (frame, row, col), as in
Wan and diffusers, so weights convert 1:1 (`hydra0_jax.convert`).

Configs (`DiTConfig`, the named `CONFIGS`) live in `models/configs.py`. Two-expert models (Wan2.2-A14B)
keep one parameter tree per expert, `{"high": ..., "low": ...}`; the caller picks one per denoising step
with `configs.expert_for(config, t)` (t >= boundary -> "high").
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax import parallel
from hydra0_jax.models import attention, kv_cache
from hydra0_jax.models.configs import REMAT_POLICIES, DiTConfig
from hydra0_jax.models.layers import Dense, LayerNorm, make_param, modulate

_CONDITIONS = ("side_tokens", "time_bias")
def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
  """Wan's timestep embedding `[cos(t w_j), sin(t w_j)]`, w_j = 10000^(-j/(dim/2)), fp32 `[..., dim]`."""
  half = dim // 2
  freqs = np.exp(-math.log(10000.0) * np.arange(half, dtype=np.float64) / half).astype(np.float32)
  args = jnp.asarray(t, jnp.float32)[..., None] * freqs
  return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def patchify(latents: jax.Array, patch: tuple[int, int, int]) -> jax.Array:
  """`[B, T, h, w, C]` -> `[B, T'h'w', pt*ph*pw*C]` with tokens in (frame, row, col) order."""
  b, t, h, w, c = latents.shape
  pt, ph, pw = patch
  x = latents.reshape(b, t // pt, pt, h // ph, ph, w // pw, pw, c)
  x = x.transpose(0, 1, 3, 5, 2, 4, 6, 7)
  return x.reshape(b, (t // pt) * (h // ph) * (w // pw), pt * ph * pw * c)


def unpatchify(tokens: jax.Array, grid: tuple[int, int, int], patch: tuple[int, int, int]) -> jax.Array:
  """`[B, T'h'w', pt*ph*pw*C]` -> `[B, T'pt, h'ph, w'pw, C]`, the inverse of `patchify` (Wan's order)."""
  (f, h, w), (pt, ph, pw) = grid, patch
  b = tokens.shape[0]
  x = tokens.reshape(b, f, h, w, pt, ph, pw, -1).transpose(0, 1, 4, 2, 5, 3, 6, 7)
  return x.reshape(b, f * pt, h * ph, w * pw, x.shape[-1])


def _by_frame(x: jax.Array, frames: int) -> jax.Array:
  """`[B, L, D]` -> `[B, frames, L/frames, D]` (a free reshape: tokens are frame-major)."""
  return x.reshape(x.shape[0], frames, x.shape[1] // frames, x.shape[2])


class MLP2(nnx.Module):
  """Linear -> activation -> Linear; Wan's time embedding (SiLU), text embedding and FFN (GELU-tanh)."""

  def __init__(self, in_dim, hidden, out_dim, *, act, axes, dtype, param_dtype, rngs,
               kernel_init=nnx.initializers.xavier_uniform()):
    kw = dict(dtype=dtype, param_dtype=param_dtype, kernel_init=kernel_init, rngs=rngs)
    self.act = act
    self.fc1 = Dense(in_dim, hidden, axes=axes[0], **kw)
    self.fc2 = Dense(hidden, out_dim, axes=axes[1], **kw)

  def __call__(self, x):
    return self.fc2(self.act(self.fc1(x)))


_gelu_tanh = functools.partial(jax.nn.gelu, approximate=True)


class Block(nnx.Module):
  """One Wan attention block: modulated self-attention, cross-attention to text, modulated FFN."""

  def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs):
    d, kw = config.dim, dict(dtype=config.compute_dtype, param_dtype=config.storage_dtype)
    self.implementation = config.attention
    self.self_attn = attention.SelfAttention(d, config.num_heads, qk_norm=config.qk_norm,
                                             eps=config.eps, rngs=rngs, **kw)
    self.cross_attn = attention.CrossAttention(d, config.num_heads, qk_norm=config.qk_norm,
                                               eps=config.eps, rngs=rngs, **kw)
    self.self_attn_norm = LayerNorm(d, config.eps, affine=False)
    self.cross_attn_norm = (LayerNorm(d, config.eps, affine=True, param_dtype=config.storage_dtype)
                            if config.cross_attn_norm else nnx.data(None))
    self.ffn_norm = LayerNorm(d, config.eps, affine=False)
    self.ffn = MLP2(d, config.ffn_dim, d, act=_gelu_tanh, axes=(("embed", "mlp"), ("mlp", "embed")),
                    rngs=rngs, **kw)
    # Wan initialises the per-block modulation as randn / sqrt(dim).
    self.modulation = make_param(nnx.initializers.normal(d ** -0.5), rngs.params(), (6, d),
                                 config.storage_dtype, (None, "embed"))

  def __call__(self, x, e0, context, *, rope, mask=None, cache=None, cache_write=None):
    """x `[B, L, D]` (compute dtype), e0 `[B, Tm, 6, D]` fp32, context `[B, Lc, D]`."""
    frames, dtype = e0.shape[1], x.dtype
    mod = self.modulation[...].astype(jnp.float32) + e0
    shift_sa, scale_sa, gate_sa, shift_ff, scale_ff, gate_ff = (mod[:, :, None, i] for i in range(6))

    h = modulate(self.self_attn_norm(_by_frame(x, frames).astype(jnp.float32)), shift_sa, scale_sa)
    h = h.astype(dtype).reshape(x.shape)
    out = self.self_attn(h, rope=rope, mask=mask, cache=cache, cache_write=cache_write,
                         implementation=self.implementation)
    if cache is not None:
      out, cache = out
    x = _by_frame(x, frames).astype(jnp.float32) + _by_frame(out, frames).astype(jnp.float32) * gate_sa
    x = x.astype(dtype).reshape(out.shape)

    h = x if self.cross_attn_norm is None else self.cross_attn_norm(x.astype(jnp.float32)).astype(dtype)
    x = x + self.cross_attn(h, context, implementation=self.implementation).astype(dtype)

    h = modulate(self.ffn_norm(_by_frame(x, frames).astype(jnp.float32)), shift_ff, scale_ff)
    out = self.ffn(h.astype(dtype).reshape(x.shape))
    x = _by_frame(x, frames).astype(jnp.float32) + _by_frame(out, frames).astype(jnp.float32) * gate_ff
    return x.astype(dtype).reshape(out.shape), cache


class Head(nnx.Module):
  """AdaLN output head: table (2, D) + e -> shift/scale, LN (no affine), modulate, Linear."""

  def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs):
    d, out = config.dim, math.prod(config.patch) * config.out_channels
    self.norm = LayerNorm(d, config.eps, affine=False)
    # Wan zero-initialises the head weight, so a fresh model predicts zero velocity.
    self.proj = Dense(d, out, axes=("embed", None), dtype=config.compute_dtype,
                      param_dtype=config.storage_dtype, kernel_init=nnx.initializers.zeros_init(),
                      rngs=rngs)
    self.modulation = make_param(nnx.initializers.normal(d ** -0.5), rngs.params(), (2, d),
                                 config.storage_dtype, (None, "embed"))

  def __call__(self, x, e):
    """x `[B, L, D]`, e `[B, Tm, D]` fp32 -> `[B, L, pt*ph*pw*C_out]`."""
    mod = self.modulation[...].astype(jnp.float32) + e[:, :, None, :]
    shift, scale = mod[:, :, None, 0], mod[:, :, None, 1]
    h = modulate(self.norm(_by_frame(x, e.shape[1]).astype(jnp.float32)), shift, scale)
    return self.proj(h.astype(x.dtype).reshape(x.shape))


@functools.lru_cache(maxsize=16)
def _block_init(config: DiTConfig):
  """(graphdef of one Block, jitted keys[L] -> stacked block state): compiled once per config."""
  graphdef = nnx.graphdef(nnx.eval_shape(lambda: Block(config, rngs=nnx.Rngs(0))))
  return graphdef, jax.jit(jax.vmap(lambda k: nnx.state(Block(config, rngs=nnx.Rngs(params=k)))))


def _stack_blocks(config: DiTConfig, rngs: nnx.Rngs) -> Block:
  """`num_layers` blocks as one Block whose parameters have a leading "layers" axis."""
  graphdef, init = _block_init(config)
  blocks = nnx.merge(graphdef, init(jax.random.split(rngs.params(), config.num_layers)))
  for _, var in nnx.iter_graph(blocks):
    if isinstance(var, nnx.Variable):
      var.set_metadata(out_sharding=("layers",) + tuple(var.get_metadata()["out_sharding"]))
  return blocks


class DiT(nnx.Module):
  """The video DiT; `__call__` is `apply` on a live module (see `apply` for the arguments)."""

  def __init__(self, config: DiTConfig, *, rngs: nnx.Rngs):
    d, f = config.dim, config.freq_dim
    kw = dict(dtype=config.compute_dtype, param_dtype=config.storage_dtype)
    f32 = dict(dtype=jnp.float32, param_dtype=config.storage_dtype)  # time path computes in fp32
    emb_init = nnx.initializers.normal(0.02)  # Wan's init of the time / text embeddings
    self.config = config
    self.patch_embedding = Dense(math.prod(config.patch) * config.in_channels, d,
                                 axes=("patch", "embed"), rngs=rngs, **kw)
    self.time_embedding = MLP2(f, d, d, act=jax.nn.silu, axes=((None, "mlp"), ("mlp", "embed")),
                               kernel_init=emb_init, rngs=rngs, **f32)
    self.time_projection = Dense(d, 6 * d, axes=("embed", "mlp"), rngs=rngs, **f32)
    self.text_embedding = MLP2(config.text_dim, d, d, act=_gelu_tanh,
                               axes=(("text_embed", "mlp"), ("mlp", "embed")), kernel_init=emb_init,
                               rngs=rngs, **kw)
    self.blocks = _stack_blocks(config, rngs)
    self.head = Head(config, rngs=rngs)

  def __call__(self, latents, timesteps, context, *, features=(), rope=None, mask=None, cache=None,
               cache_write=None, frame_offset=None, **conditions):
    cfg = self.config
    _check_inputs(cfg, latents, timesteps, context, conditions)
    b, t, h, w, _ = latents.shape
    grid = (t // cfg.patch[0], h // cfg.patch[1], w // cfg.patch[2])
    layers = _feature_layers(cfg, features)
    dtype = cfg.compute_dtype

    x = self.patch_embedding(patchify(jnp.asarray(latents, dtype), cfg.patch))
    if conditions.get("side_tokens") is not None:
      x = x + jnp.asarray(conditions["side_tokens"], dtype)
    t_frames = jnp.asarray(timesteps).reshape(b, -1)  # [B, Tm], Tm = 1 or T
    e = self.time_embedding(sinusoidal_embedding(t_frames, cfg.freq_dim))  # [B, Tm, D] fp32
    if conditions.get("time_bias") is not None:  # [B, D] or per frame [B, T, D] (then Tm = T)
      bias = jnp.asarray(conditions["time_bias"], jnp.float32)
      e = e + (bias[:, None] if bias.ndim == 2 else bias)
    e0 = self.time_projection(jax.nn.silu(e)).reshape(b, e.shape[1], 6, cfg.dim)
    ctx = jnp.pad(jnp.asarray(context, dtype), ((0, 0), (0, cfg.text_len - context.shape[1]), (0, 0)))
    ctx = self.text_embedding(ctx)

    if rope is None:
      if frame_offset is None:
        frame_offset = 0 if cache is None else jnp.asarray(cache_write, jnp.int32) * cache.chunk_frames
      rope = attention.rope_frequencies(*grid, cfg.head_dim, frame_offset=frame_offset)
    x, feats, cache = self._run_blocks(x, e0, ctx, rope, mask, cache, cache_write, layers)
    final = x
    velocity = unpatchify(self.head(x, e), grid, cfg.patch).astype(jnp.float32)

    out = (velocity,)
    if features:
      to_grid = lambda z: z.reshape(b, *grid, cfg.dim)  # noqa: E731
      out += ({"blocks": tuple(to_grid(feats[i]) for i in range(len(layers))), "final": to_grid(final)},)
    if cache is not None:
      out += (cache,)
    return out[0] if len(out) == 1 else out

  def _run_blocks(self, x, e0, ctx, rope, mask, cache, cache_write, layers):
    """All blocks over the stacked state: one scan (or an unrolled loop), optional remat."""
    cfg = self.config
    graphdef, state = nnx.split(self.blocks)
    x = parallel.constrain(x, parallel.TOKEN_AXES)  # no-op without parallel.use_rules

    def block_fn(layer_state, x, e0, ctx, rope, layer_cache):
      block = nnx.merge(graphdef, layer_state)
      return block(x, e0, ctx, rope=rope, mask=mask, cache=layer_cache, cache_write=cache_write)

    if cfg.remat != "none":
      block_fn = jax.checkpoint(block_fn, policy=REMAT_POLICIES[cfg.remat], prevent_cse=not cfg.scan_layers)
    # Slot of each layer in the feature buffer (-1: not requested); a layer may be requested twice.
    slot_of = np.full((cfg.num_layers,), -1, np.int32)
    for s, i in enumerate(layers):
      slot_of[i] = s
    num_slots = max(len(layers), 1)
    feats = jnp.zeros((num_slots,) + x.shape, x.dtype) if layers else None

    def body(carry, xs):
      x, feats = carry
      layer_state, layer_cache, slot = xs
      x, layer_cache = block_fn(layer_state, x, e0, ctx, rope, layer_cache)
      x = parallel.constrain(x, parallel.TOKEN_AXES)  # the carry keeps the entry sharding
      if feats is not None:  # write this layer's output into its slot, or rewrite the slot unchanged
        s = jnp.maximum(slot, 0)
        feats = jax.lax.dynamic_update_index_in_dim(feats, jnp.where(slot >= 0, x, feats[s]), s, 0)
      return (x, feats), layer_cache

    xs = (state, cache, jnp.asarray(slot_of))
    if cfg.scan_layers:
      (x, feats), cache = jax.lax.scan(body, (x, feats), xs)
    else:
      caches = []
      for i in range(cfg.num_layers):
        (x, feats), c = body((x, feats), jax.tree.map(lambda a: a[i], xs))
        caches.append(c)
      cache = None if cache is None else jax.tree.map(lambda *a: jnp.stack(a), *caches)
    if layers:  # a layer requested twice fills only its last slot: copy it to the others
      feats = jnp.stack([feats[slot_of[i]] for i in layers])
    return x, feats, cache


def _feature_layers(cfg: DiTConfig, features) -> tuple[int, ...]:
  layers = []
  for i in features:
    if not isinstance(i, (int, np.integer)) or not -cfg.num_layers <= i < cfg.num_layers:
      raise ValueError(f"features: expected layer indices in [-{cfg.num_layers}, {cfg.num_layers}), "
                       f"got {features!r}")
    layers.append(int(i) % cfg.num_layers)
  return tuple(layers)


def _check_inputs(cfg: DiTConfig, latents, timesteps, context, conditions):
  unknown = sorted(set(conditions) - set(_CONDITIONS))
  if unknown:
    raise ValueError(f"conditions: expected keywords among {_CONDITIONS}, got unknown {unknown}")
  shape = tuple(np.shape(latents))
  if len(shape) != 5 or shape[-1] != cfg.in_channels:
    raise ValueError(f"latents: expected [B, T, h, w, C={cfg.in_channels}] (channels-last), got {shape}")
  b, t, h, w, _ = shape
  for name, size, p in (("frames T", t, cfg.patch[0]), ("height h", h, cfg.patch[1]),
                        ("width w", w, cfg.patch[2])):
    if size % p:
      raise ValueError(f"latents: {name} = {size} is not divisible by the patch size {p} "
                       f"(patch {cfg.patch}, latents {shape})")
  t_shape = tuple(np.shape(timesteps))
  per_frame_ok = cfg.patch[0] == 1 and t_shape == (b, t)
  if t_shape != (b,) and not per_frame_ok:
    raise ValueError(f"timesteps: expected [B] = ({b},) per sample or [B, T] = ({b}, {t}) per latent "
                     f"frame (patch_t = 1), got {t_shape}")
  c_shape = tuple(np.shape(context))
  if len(c_shape) != 3 or c_shape[0] != b or c_shape[2] != cfg.text_dim or c_shape[1] > cfg.text_len:
    raise ValueError(f"context: expected [B={b}, L <= text_len={cfg.text_len}, text_dim={cfg.text_dim}],"
                     f" got {c_shape}")
  tokens = (t // cfg.patch[0]) * (h // cfg.patch[1]) * (w // cfg.patch[2])
  side = conditions.get("side_tokens")
  if side is not None and tuple(np.shape(side)) != (b, tokens, cfg.dim):
    raise ValueError(f"side_tokens: expected [B, tokens, D] = {(b, tokens, cfg.dim)}, got {np.shape(side)}")
  bias = conditions.get("time_bias")
  allowed = ((b, cfg.dim),) + (((b, t, cfg.dim),) if cfg.patch[0] == 1 else ())
  if bias is not None and tuple(np.shape(bias)) not in allowed:
    raise ValueError(f"time_bias: expected [B, D] or [B, T, D] (per latent frame), i.e. one of "
                     f"{allowed}, got {np.shape(bias)}")


# ---------------------------------------------------------------------------------------------------
# Pure functions of (config, params)


@functools.lru_cache(maxsize=16)
def _param_init(config: DiTConfig):
  return jax.jit(lambda k: nnx.state(DiT(config, rngs=nnx.Rngs(params=k))))  # one compile, not per op


def init_params(config: DiTConfig, key: jax.Array) -> nnx.State | dict[str, nnx.State]:
  """Fresh parameters (`nnx.State`); `{"high": ..., "low": ...}` for a two-expert config."""
  init = _param_init(config)
  if config.experts:
    return {name: init(k) for name, k in zip(config.experts, jax.random.split(key, len(config.experts)))}
  return init(key)


def abstract_params(config: DiTConfig) -> nnx.State:
  """One expert's parameters as `jax.ShapeDtypeStruct`s with their logical-axis metadata (no memory)."""
  return nnx.state(nnx.eval_shape(lambda: DiT(config, rngs=nnx.Rngs(0))))


_LORA_KEY = "lora"


def _lora_ranks(params) -> tuple[tuple[str, int], ...]:
  """(dotted Dense path, rank) of every Dense carrying a LoRA in `params` (empty when none)."""
  found = {}
  for path, leaf in nnx.to_flat_state(params) if isinstance(params, nnx.State) else ():
    names = [str(p) for p in path]
    if _LORA_KEY in names and names[-1] == "a":
      found[".".join(names[:names.index(_LORA_KEY)])] = int(np.shape(leaf)[-1])
  return tuple(sorted(found.items()))


@functools.lru_cache(maxsize=64)
def _graphdef(config: DiTConfig, lora_ranks: tuple[tuple[str, int], ...]):
  from hydra0_jax.models import lora  # noqa: PLC0415 (lora.py imports nothing from here)

  def build():
    model = DiT(config, rngs=nnx.Rngs(0))
    lora.attach_at(model, dict(lora_ranks))
    return model

  return nnx.graphdef(nnx.eval_shape(build))


def apply(config: DiTConfig, params: nnx.State, latents, timesteps, context, *, features=(),
          rope=None, mask=None, cache=None, cache_write=None, frame_offset=None, **conditions):
  """The DiT as a pure function: `velocity[B, T, h, w, C_out]` (fp32, channels-last).

  params: one expert's `nnx.State` (from `init_params`, `load_pretrained` or `nnx.split`), with or
    without LoRA (the graph is rebuilt from `config` and the LoRA entries found in `params`).
  latents: `[B, T, h, w, in_channels]`; timesteps: `[B]` per sample or `[B, T]` per latent frame
    (t in [0, 1000], e.g. 0 for clean context frames); context: `[B, L, text_dim]`, L <= text_len,
    zero-padded to text_len as Wan's pipelines do.
  features: layer indices; then also returns `{"blocks": (tokens after each listed block, ...),
    "final": tokens before the head}`, each `[B, T', h', w', D]` in the compute dtype.
  rope: `(cos, sin)` tables for the tokens (default: `rope_frequencies` at `frame_offset`; the
    teacher-forcing stage passes `attention.repeat_rope` tables for `[clean ; noisy]`).
  mask: an attention mask spec (`masks.BlockCausalMask`, `masks.TeacherForcingMask`) or array.
  cache, cache_write: a stacked `KVCache` (`init_cache`) and the absolute chunk index of these
    latents; frame positions then default to `cache_write * chunk_frames`.
  conditions: adapter hooks, all optional: `side_tokens[B, tokens, D]` added to the patch tokens
    (additive side input), `time_bias[B, D]` or `[B, T, D]` added to the time embedding e (native
    action baseline). Channel-concat conditions (I2V, side concat) are part of `latents`.
  Returns `velocity`, or a tuple `(velocity[, features][, cache])`.
  """
  if isinstance(params, Mapping) and config.experts and set(params.keys()) == set(config.experts):
    raise ValueError(f"params: a two-expert tree {sorted(params)}; pass params[expert_for(config, t)]")
  model = nnx.merge(_graphdef(config, _lora_ranks(params)), params)
  return model(latents, timesteps, context, features=features, rope=rope, mask=mask, cache=cache,
               cache_write=cache_write, frame_offset=frame_offset, **conditions)


def init_cache(config: DiTConfig, batch: int, *, tokens_per_frame: int, chunk_frames: int = 7,
               max_frames: int = 24) -> kv_cache.KVCache:
  """An empty stacked KV cache: every leaf of `kv_cache.init_cache` with a leading layers axis."""
  one = kv_cache.init_cache(batch, config.num_heads, config.head_dim, tokens_per_frame=tokens_per_frame,
                             chunk_frames=chunk_frames, max_frames=max_frames, dtype=config.compute_dtype)
  return jax.tree.map(lambda a: jnp.broadcast_to(a, (config.num_layers,) + a.shape), one)
