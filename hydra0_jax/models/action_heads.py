"""The world action model's readout heads (paper §2.4 "Inverse mode: world action model"; architecture.md §1.8).

The action head and the state head read the final DiT token embeddings of clean latents (`dit.apply`'s
`features[...]["final"]`, before the output head). Per latent frame each head

    mean-pools the h' x w' spatial tokens                              [D]
    attention-pools them with one learned query (single head)          [D]
    concatenates the two, LayerNorm (affine)                           [2D]
    Dense(2D, 1024) -> GELU -> Dense(1024, slots * out_dim)            [slots, out_dim]

as the paper describes ("concatenate mean-pooled and single-query attention-pooled spatial tokens, apply
layer normalization and a two-layer GELU MLP with hidden width 1024"). The state head is auxiliary: its
prediction is fed back neither into the video model nor into the action head.

Temporal alignment. Wan's causal VAE compresses time by 4 (architecture.md §3 "Latent time": latent 0 <- video
frame 0, latent k >= 1 <- frames 4k-3 .. 4k). Each latent frame predicts `slots` = 4 per-video-frame
targets: slot s of latent k is video frame 4k - 3 + s. Latent 0's slots 0..2 would be frames -3..-1; they
do not exist and are dropped (`to_frames`), so a window of K latent frames yields exactly its
T = 1 + 4 (K - 1) frames of actions and states, each read from the latent frame that encodes it.

Targets are per-dimension normalised, `(x - mean) / std`; the statistics are frozen `TargetStat`
variables inside the heads' state (set from the training corpus when the WAM stage starts,
train/wam.py), so a checkpoint or a shipped weights folder carries its own de-normalisation.

The heads' state sits under the key `HEADS_KEY` of the world model's parameters (models/world.py); the
world model's DiT never sees it (`split_heads`). Everything here is a pure function of (spec, params).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.files import is_int
from hydra0_jax.models.layers import Dense, LayerNorm, make_param

HEADS_KEY = "action_heads"
HIDDEN = 1024  # paper §2.4: the MLP's hidden width


@dataclasses.dataclass(frozen=True)
class HeadsSpec:
  """action_dim / state_dim: per-frame target widths (padded to the widest embodiment); hidden: the MLP
  width (1024); slots: video frames per latent frame (Wan's temporal compression, 4)."""
  action_dim: int
  state_dim: int
  hidden: int = HIDDEN
  slots: int = 4

  def __post_init__(self):
    for name in ("action_dim", "state_dim", "hidden", "slots"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"HeadsSpec.{name}: expected a positive integer, got {value!r}")


class TargetStat(nnx.Variable):
  """Per-dimension normalisation statistics of a head's targets: in the state, never trained."""


def _f32(param_dtype):
  return dict(dtype=jnp.float32, param_dtype=param_dtype)


class AttentionPool(nnx.Module):
  """One learned query attending over a frame's spatial tokens: softmax(q . W_k x / sqrt(D)) W_v x."""

  def __init__(self, dim: int, *, param_dtype, rngs: nnx.Rngs):
    self.dim = dim
    self.query = make_param(nnx.initializers.normal(dim ** -0.5), rngs.params(), (dim,), param_dtype, (None,))
    self.key = Dense(dim, dim, axes=(None, None), rngs=rngs, **_f32(param_dtype))
    self.value = Dense(dim, dim, axes=(None, None), rngs=rngs, **_f32(param_dtype))

  def __call__(self, tokens: jax.Array) -> jax.Array:
    """tokens `[..., L, D]` fp32 -> `[..., D]`."""
    scores = jnp.einsum("...ld,d->...l", self.key(tokens), self.query[...].astype(jnp.float32))
    weights = jax.nn.softmax(scores / math.sqrt(self.dim), axis=-1)
    return jnp.einsum("...l,...ld->...d", weights, self.value(tokens))


class Readout(nnx.Module):
  """One head: [mean pool | attention pool] -> LayerNorm -> Dense -> GELU -> Dense (module docstring)."""

  def __init__(self, dim: int, out_dim: int, spec: HeadsSpec, *, param_dtype, rngs: nnx.Rngs):
    self.slots, self.out_dim = spec.slots, out_dim
    self.attention_pool = AttentionPool(dim, param_dtype=param_dtype, rngs=rngs)
    self.norm = LayerNorm(2 * dim, 1e-5, affine=True, axes=(None,), param_dtype=param_dtype)
    self.fc1 = Dense(2 * dim, spec.hidden, axes=(None, None), rngs=rngs, **_f32(param_dtype))
    # Zero-initialised: a fresh head predicts the per-dimension mean (0 in normalised units).
    self.fc2 = Dense(spec.hidden, spec.slots * out_dim, axes=(None, None), kernel_init=nnx.initializers.zeros_init(),
                     rngs=rngs, **_f32(param_dtype))

  def __call__(self, tokens: jax.Array) -> jax.Array:
    """tokens `[B, K, L, D]` -> `[B, K, slots, out_dim]` (normalised units)."""
    tokens = jnp.asarray(tokens, jnp.float32)
    pooled = jnp.concatenate([jnp.mean(tokens, axis=-2), self.attention_pool(tokens)], axis=-1)
    h = jax.nn.gelu(self.fc1(self.norm(pooled)), approximate=False)
    out = self.fc2(h)
    return out.reshape(out.shape[:-1] + (self.slots, self.out_dim))


class ActionHeads(nnx.Module):
  """The action head, the state head and their targets' normalisation statistics."""

  def __init__(self, dim: int, spec: HeadsSpec, *, param_dtype=jnp.float32, rngs: nnx.Rngs):
    self.action = Readout(dim, spec.action_dim, spec, param_dtype=param_dtype, rngs=rngs)
    self.state = Readout(dim, spec.state_dim, spec, param_dtype=param_dtype, rngs=rngs)
    meta = dict(out_sharding=(None,), eager_sharding=False)
    self.action_mean = TargetStat(jnp.zeros((spec.action_dim,), jnp.float32), **meta)
    self.action_std = TargetStat(jnp.ones((spec.action_dim,), jnp.float32), **meta)
    self.state_mean = TargetStat(jnp.zeros((spec.state_dim,), jnp.float32), **meta)
    self.state_std = TargetStat(jnp.ones((spec.state_dim,), jnp.float32), **meta)


@functools.lru_cache(maxsize=16)
def _graphdef(spec: HeadsSpec, dim: int, param_dtype: str):
  return nnx.graphdef(nnx.eval_shape(lambda: ActionHeads(dim, spec, param_dtype=param_dtype, rngs=nnx.Rngs(0))))


@functools.lru_cache(maxsize=16)
def _init(spec: HeadsSpec, dim: int, param_dtype: str):
  return jax.jit(lambda k: nnx.state(ActionHeads(dim, spec, param_dtype=param_dtype, rngs=nnx.Rngs(params=k))))


def init_heads(spec: HeadsSpec, dim: int, key: jax.Array, *, param_dtype: str = "float32") -> nnx.State:
  """Fresh heads' state for DiT width `dim` (statistics: mean 0, std 1)."""
  return _init(spec, int(dim), str(jnp.dtype(param_dtype)))(key)


def split_heads(params: nnx.State) -> tuple[nnx.State, nnx.State | None]:
  """(the world model's parameters without the heads, the heads' state or None)."""
  if HEADS_KEY not in params:
    return params, None
  return nnx.State({k: v for k, v in params.items() if k != HEADS_KEY}), params[HEADS_KEY]


def _module(spec: HeadsSpec, heads: nnx.State) -> ActionHeads:
  flat = nnx.to_flat_state(heads)
  kernel = dict(flat)[("action", "attention_pool", "key", "kernel")].get_value()
  dim = int(np.shape(kernel)[0])
  return nnx.merge(_graphdef(spec, dim, str(jnp.dtype(kernel.dtype))), heads)


def apply(spec: HeadsSpec, heads: nnx.State, features) -> tuple[jax.Array, jax.Array]:
  """(actions `[B, K, slots, action_dim]`, states `[B, K, slots, state_dim]`) in normalised units, from
  the final token features `[B, K, h', w', D]` of K latent frames (temporal patch 1)."""
  shape = tuple(np.shape(features))
  if len(shape) != 5:
    raise ValueError(f"features: expected the final DiT tokens [B, K, h', w', D], got shape {shape}")
  module = _module(spec, heads)
  dim = module.action.attention_pool.dim
  if shape[-1] != dim:
    raise ValueError(f"features: expected width D = {dim} (the heads'), got shape {shape}")
  tokens = jnp.asarray(features).reshape(shape[0], shape[1], shape[2] * shape[3], shape[4])
  return module.action(tokens), module.state(tokens)


def to_frames(per_slot: jax.Array) -> jax.Array:
  """`[B, K, slots, X]` -> per video frame `[B, 1 + slots (K - 1), X]`: slot s of latent k is frame
  slots * k - (slots - 1) + s; latent 0's first slots - 1 slots (frames < 0) are dropped."""
  b, k, slots, x = per_slot.shape
  return per_slot.reshape(b, k * slots, x)[:, slots - 1:]


def statistics(heads: nnx.State) -> dict[str, jax.Array]:
  """{"action_mean", "action_std", "state_mean", "state_std"} of the heads' state."""
  return {name: heads[name].get_value() for name in ("action_mean", "action_std", "state_mean", "state_std")}


def with_statistics(heads: nnx.State, stats) -> nnx.State:
  """The heads' state with the given statistics (each `[dim]`; std > 0)."""
  flat = dict(nnx.to_flat_state(heads))
  for name, value in stats.items():
    old = flat[(name,)]
    value = jnp.asarray(value, jnp.float32)
    if value.shape != old.get_value().shape:
      raise ValueError(f"stats.{name}: expected shape {old.get_value().shape}, got {value.shape}")
    flat[(name,)] = old.replace(value=value)
  return nnx.from_flat_state(list(flat.items()))


def normalise(stats, name: str, values) -> jax.Array:
  """(values - mean) / std of target `name` ("action" or "state") per dimension."""
  return (jnp.asarray(values, jnp.float32) - stats[f"{name}_mean"]) / stats[f"{name}_std"]


def denormalise(stats, name: str, values) -> jax.Array:
  return jnp.asarray(values, jnp.float32) * stats[f"{name}_std"] + stats[f"{name}_mean"]
