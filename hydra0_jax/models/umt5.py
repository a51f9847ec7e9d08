"""The umT5 encoder (Wan's text encoder, paper §4.1: umT5-XXL, 4096 wide, 512 tokens) as pure functions.

The T5 v1.1 / umT5 encoder (docs/architecture.md "Text encoder"): token embedding, `num_layers` pre-norm
blocks of self-attention and a gated-GELU feed-forward, a final norm. What sets it apart from a textbook
transformer, each matched to `transformers`' `UMT5EncoderModel` (tests/models/test_umt5.py):
- RMS norm without mean subtraction and without bias, its statistics in float32;
- no biases anywhere, and no 1/sqrt(d_kv) scaling of the attention logits (T5 folds it into the init);
- a learned relative position bias in *every* layer (`relative_attention_bias`; T5 shares layer 0's),
  indexed by bidirectional log-bucketed relative positions (`relative_buckets`);
- FFN `wo(act(wi_0 x) * wi_1 x)` with act gelu_new (the tanh approximation) for "gated-gelu".

Parameters are a plain dict with the layers stacked on a leading axis (one `lax.scan` over them):
  embedding [V, D]; final_norm [D];
  layers: attn_norm [N, D], q / k / v [N, D, H*d_kv], o [N, H*d_kv, D], rel_bias [N, buckets, H],
          ffn_norm [N, D], wi_0 / wi_1 [N, D, F], wo [N, F, D].
Compute: matmuls in `config.dtype` with float32 accumulation; the residual stream, norms and softmax in
float32 (the reference upcasts norms and softmax too), so bfloat16 changes only the matmul inputs.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int

ACTIVATIONS = {
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
}


@dataclasses.dataclass(frozen=True)
class UMT5Config:
  """Architecture of a umT5 encoder (defaults: google/umt5-xxl, Wan's text encoder)."""
  vocab_size: int = 256384
  d_model: int = 4096
  d_kv: int = 64
  num_heads: int = 64
  d_ff: int = 10240
  num_layers: int = 24
  num_buckets: int = 32
  max_distance: int = 128
  eps: float = 1e-6
  activation: str = "gelu_new"
  dtype: str = "float32"  # matmul inputs
  param_dtype: str = "float32"  # stored parameters

  def __post_init__(self):
    for name in ("vocab_size", "d_model", "d_kv", "num_heads", "d_ff", "num_layers", "num_buckets", "max_distance"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"UMT5Config.{name}: expected a positive integer, got {value!r}")
    if self.num_buckets < 4:  # bidirectional: half per direction, half of those exact
      raise ValueError(f"UMT5Config.num_buckets: expected at least 4, got {self.num_buckets}")
    if self.activation not in ACTIVATIONS:
      raise ValueError(f"UMT5Config.activation: expected one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
    for name in ("dtype", "param_dtype"):
      jnp.dtype(getattr(self, name))

  @property
  def inner_dim(self) -> int:
    return self.num_heads * self.d_kv


CONFIGS = {"umt5-xxl": UMT5Config()}


def param_shapes(config: UMT5Config) -> dict:
  """{name: shape} of the parameter dict (module docstring), nested as the dict is."""
  n, d, i, f = config.num_layers, config.d_model, config.inner_dim, config.d_ff
  layers = dict(attn_norm=(n, d), q=(n, d, i), k=(n, d, i), v=(n, d, i), o=(n, i, d),
                rel_bias=(n, config.num_buckets, config.num_heads), ffn_norm=(n, d), wi_0=(n, d, f),
                wi_1=(n, d, f), wo=(n, f, d))
  return dict(embedding=(config.vocab_size, d), final_norm=(d,), layers=layers)


def abstract_params(config: UMT5Config) -> dict:
  """The parameter dict as `jax.ShapeDtypeStruct`s in `config.param_dtype`."""
  dtype = jnp.dtype(config.param_dtype)
  return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s, dtype), param_shapes(config),
                      is_leaf=lambda s: isinstance(s, tuple))


def relative_buckets(query_length: int, key_length: int, num_buckets: int, max_distance: int) -> np.ndarray:
  """int32 [Lq, Lk] bucket of (key - query) position, bidirectional (Mesh TensorFlow's rule, as
  `transformers` computes it: half the buckets per direction, half of those exact, the rest log-spaced up
  to max_distance; the logarithm in float32 as torch takes it, so the integer cut falls the same way)."""
  relative = np.arange(key_length)[None, :] - np.arange(query_length)[:, None]
  half = num_buckets // 2
  buckets = (relative > 0).astype(np.int64) * half
  distance = np.abs(relative)
  max_exact = half // 2
  far = np.maximum(distance, max_exact).astype(np.float32)  # the log only counts where distance >= max_exact
  ratio = np.log(far / np.float32(max_exact)) / np.float32(math.log(max_distance / max_exact))
  large = max_exact + (ratio * np.float32(half - max_exact)).astype(np.int64)
  large = np.minimum(large, half - 1)
  return (buckets + np.where(distance < max_exact, distance, large)).astype(np.int32)


def rms_norm(x: jax.Array, scale: jax.Array, eps: float) -> jax.Array:
  """T5's layer norm: x / rms(x) * scale, no mean subtraction, no bias; float32."""
  x = x.astype(jnp.float32)
  return x * jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + eps) * scale.astype(jnp.float32)


def _dot(equation: str, x: jax.Array, w: jax.Array, dtype) -> jax.Array:
  return jnp.einsum(equation, x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)


def _block(config: UMT5Config, x: jax.Array, layer: dict, buckets: jax.Array, mask: jax.Array) -> jax.Array:
  dtype = jnp.dtype(config.dtype)
  b, length, _ = x.shape
  h = rms_norm(x, layer["attn_norm"], config.eps)
  q, k, v = (_dot("bld,de->ble", h, layer[n], dtype).reshape(b, length, config.num_heads, config.d_kv)
             for n in ("q", "k", "v"))
  bias = jnp.transpose(layer["rel_bias"].astype(jnp.float32)[buckets], (2, 0, 1))  # [H, Lq, Lk]
  logits = jnp.einsum("blhd,bmhd->bhlm", q.astype(dtype), k.astype(dtype), preferred_element_type=jnp.float32)
  logits = jnp.where(mask[:, None, None, :], logits + bias[None], jnp.finfo(jnp.float32).min)  # no 1/sqrt(d_kv)
  probs = jax.nn.softmax(logits, axis=-1)
  attended = jnp.einsum("bhlm,bmhd->blhd", probs.astype(dtype), v.astype(dtype), preferred_element_type=jnp.float32)
  x = x + _dot("ble,ed->bld", attended.reshape(b, length, config.inner_dim), layer["o"], dtype)
  h = rms_norm(x, layer["ffn_norm"], config.eps)
  gated = ACTIVATIONS[config.activation](_dot("bld,df->blf", h, layer["wi_0"], dtype)) \
      * _dot("bld,df->blf", h, layer["wi_1"], dtype)
  return x + _dot("blf,fd->bld", gated, layer["wo"], dtype)


def umt5_encode(config: UMT5Config, params: dict, input_ids: jax.Array, attention_mask: jax.Array) -> jax.Array:
  """float32 [B, L, D]: the encoder's last hidden state (`UMT5EncoderModel(...).last_hidden_state`).

  input_ids int [B, L]; attention_mask [B, L] (1 / True: a token, 0: padding; padded keys are masked
  out of every attention, the padded rows themselves are computed as the reference does: see
  `zero_padded` for Wan's zero rows). Pure and jittable (config static).
  """
  if input_ids.ndim != 2 or attention_mask.shape != input_ids.shape:
    raise ValueError(f"umt5_encode: expected input_ids [B, L] and attention_mask of the same shape, got "
                     f"{input_ids.shape} and {attention_mask.shape}")
  length = input_ids.shape[1]
  buckets = jnp.asarray(relative_buckets(length, length, config.num_buckets, config.max_distance))
  mask = attention_mask.astype(bool)
  x = jnp.take(params["embedding"], input_ids, axis=0).astype(jnp.float32)

  def body(carry, layer):
    return _block(config, carry, layer, buckets, mask), None

  x, _ = jax.lax.scan(body, x, params["layers"])
  return rms_norm(x, params["final_norm"], config.eps)


def zero_padded(hidden: jax.Array, attention_mask: jax.Array) -> jax.Array:
  """Wan's text context (paper §4.1 "zero-padded"; diffusers' `WanPipeline._get_t5_prompt_embeds`): each
  row keeps its first `sum(mask)` positions and the rest are zeros."""
  lengths = jnp.sum(attention_mask.astype(jnp.int32), axis=-1)
  keep = jnp.arange(hidden.shape[1])[None, :] < lengths[:, None]
  return jnp.where(keep[..., None], hidden, 0.0).astype(hidden.dtype)
