"""The four ways the motion condition (or the native action) enters the video DiT (paper §2.2, §4.1
"Implementation Details", appendices "Wan2.2 Implementation" and "Wan2.2 TI2V-5B Lightweight Variant";
architecture.md §1.4).

C_motion = (M[B, T, h, w, C], g[B, T, h, w]) comes from `hydra0_jax.flow.motion.propagate` (vmapped over
the batch). Every adapter is the identity on the pretrained model at init, so fine-tuning starts from it:

1. Additive side input (Cosmos 2.5), `SideInput`: the C + 1 channels [M | g] are patchified like the
   latents (1, 2, 2) and embedded by a separate zero-initialised projection; the tokens are added to the
   noisy-video tokens at every call (the DiT's `side_tokens` hook).
2. I2V visual condition (Wan2.2 I2V-A14B), `i2v_*` functions, no parameters of their own: Wan's condition
   `[mask 4 | latent 16]` keeps latent frame 0 native (pristine latent, mask 1); later frames get
   M + (1 - g) * pristine, and g replaces the (zero) mask on all 4 mask channels. The DiT input is
   `[noise 16 | mask 4 | latent 16]`. With two experts the motion condition goes to the high-noise
   (motion-fine-tuned) expert and the pristine condition is restored for the low-noise one.
3. Side concat (Wan2.2 TI2V-5B), `SideConcat`: [noise 48 | M 48 | g 1] = 97 input channels, constant over
   the denoising steps; `widen_for_side_concat` inserts zero rows into a pretrained patch embedding.
4. Native-action baseline (Cosmos-Predict 2.5's action conditioning), `NativeAction`: the per-frame
   relative 6D end-effector action + gripper (10 per end effector), mean-pooled into the latent-frame
   windows, embedded by a GELU MLP whose last layer is zero-initialised and added to the time embedding
   per latent frame (the DiT's `time_bias [B, T, D]` hook).

Parametric adapters (1, 4) keep their parameters under the key "adapter" of the DiT's state
(`with_adapter`), so `lora.trainable_filter`'s adapter regex and the patch-embedding regex both select
them in one tree; `apply` is the conditioned DiT as a pure function of that tree.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.files import is_int
from hydra0_jax.models import configs, dit
from hydra0_jax.models.layers import Dense

ADAPTER_KEY = "adapter"  # matched by lora.DEFAULT_TRAINABLE's r"(^|\.)adapters?(\.|_|$)"
I2V_MASK_CHANNELS = 4  # Wan's I2V mask: one channel per pixel frame of a 4-frame latent window
ACTION_DIM = 10  # per end effector: translation 3 + 6D rotation 6 + gripper 1 (data/actions.py `frame_actions`)


@dataclasses.dataclass(frozen=True)
class SideInput:
  """Additive side input: `channels` = C of M (16 for Cosmos 2.5 / Wan2.1-VAE latents); C + 1 in all."""
  channels: int = 16

  @property
  def in_channels(self) -> int:
    return self.channels + 1


@dataclasses.dataclass(frozen=True)
class SideConcat:
  """Side concat: `channels` = C of M (48 for TI2V-5B); the DiT input widens by C + 1."""
  channels: int = 48

  @property
  def in_channels(self) -> int:
    return self.channels + 1


@dataclasses.dataclass(frozen=True)
class NativeAction:
  """Native-action baseline: `action_dim` = 10 per end effector; MLP width `hidden` (None: 4 * dim, as
  Cosmos-Predict 2.5's action embedder)."""
  action_dim: int = ACTION_DIM
  hidden: int | None = None


def _check_positive(spec, *names):
  for name in names:
    value = getattr(spec, name)
    if value is not None and (not is_int(value) or value < 1):
      raise ValueError(f"{type(spec).__name__}.{name}: expected a positive integer, got {value!r}")


# ---------------------------------------------------------------------------------------------------
# Motion inputs


def _shape(x) -> tuple[int, ...]:
  return tuple(np.shape(x))


def _check_motion(motion_feature, gate, channels: int, like_shape: tuple[int, ...] | None = None):
  """M[B, T, h, w, channels] and g[B, T, h, w] (and the latents' [B, T, h, w] when given)."""
  m_shape, g_shape = _shape(motion_feature), _shape(gate)
  if len(m_shape) != 5 or m_shape[-1] != channels:
    raise ValueError(f"motion_feature: expected M[B, T, h, w, C={channels}], got {m_shape}")
  if g_shape != m_shape[:4]:
    raise ValueError(f"gate: expected g[B, T, h, w] = {m_shape[:4]} (as motion_feature), got {g_shape}")
  if like_shape is not None and m_shape[:4] != like_shape[:4]:
    raise ValueError(f"motion_feature: expected [B, T, h, w] = {like_shape[:4]} as the latents, got "
                     f"{m_shape[:4]}")


def motion_channels(motion_feature, gate) -> jax.Array:
  """[M | g] -> `[B, T, h, w, C + 1]` float32, the side input of adapters 1 and 3."""
  return jnp.concatenate([jnp.asarray(motion_feature, jnp.float32),
                          jnp.asarray(gate, jnp.float32)[..., None]], axis=-1)


# ---------------------------------------------------------------------------------------------------
# 1. Additive side input and 4. native action: NNX modules


class SideInputAdapter(nnx.Module):
  """[M | g] -> patchify (DiT patch) -> zero-initialised Dense -> `side_tokens[B, tokens, D]`."""

  def __init__(self, config: configs.DiTConfig, spec: SideInput, *, rngs: nnx.Rngs):
    self.patch, self.channels = config.patch, spec.channels
    self.proj = Dense(math.prod(config.patch) * spec.in_channels, config.dim, axes=("patch", "embed"),
                      dtype=config.compute_dtype, param_dtype=config.storage_dtype,
                      kernel_init=nnx.initializers.zeros_init(), rngs=rngs)

  def __call__(self, motion_feature, gate) -> jax.Array:
    x = motion_channels(motion_feature, gate).astype(self.proj.dtype)
    return self.proj(dit.patchify(x, self.patch))


class ActionAdapter(nnx.Module):
  """Latent-frame actions `[B, T, A]` -> Dense -> GELU -> zero-initialised Dense -> `time_bias[B, T, D]`.

  fp32 like the rest of the time path (its output is added to the fp32 time embedding e)."""

  def __init__(self, config: configs.DiTConfig, spec: NativeAction, *, rngs: nnx.Rngs):
    hidden = spec.hidden or 4 * config.dim
    kw = dict(dtype=jnp.float32, param_dtype=config.storage_dtype, rngs=rngs)
    self.action_dim = spec.action_dim
    self.fc1 = Dense(spec.action_dim, hidden, axes=(None, "mlp"), **kw)
    self.fc2 = Dense(hidden, config.dim, axes=("mlp", "embed"), kernel_init=nnx.initializers.zeros_init(),
                     **kw)

  def __call__(self, latent_actions) -> jax.Array:
    return self.fc2(jax.nn.gelu(self.fc1(jnp.asarray(latent_actions, jnp.float32)), approximate=False))


_MODULES = {SideInput: SideInputAdapter, NativeAction: ActionAdapter}


def _module_class(spec):
  if type(spec) not in _MODULES:
    raise ValueError(f"spec: expected a parametric adapter spec {tuple(c.__name__ for c in _MODULES)}, got "
                     f"{type(spec).__name__}")
  _check_positive(spec, *(f.name for f in dataclasses.fields(spec)))
  return _MODULES[type(spec)]


@functools.lru_cache(maxsize=32)
def _graphdef(config: configs.DiTConfig, spec):
  cls = _module_class(spec)
  return nnx.graphdef(nnx.eval_shape(lambda: cls(config, spec, rngs=nnx.Rngs(0))))


@functools.lru_cache(maxsize=32)
def _init(config: configs.DiTConfig, spec):
  cls = _module_class(spec)
  return jax.jit(lambda k: nnx.state(cls(config, spec, rngs=nnx.Rngs(params=k))))


def init_adapter(config: configs.DiTConfig, spec: SideInput | NativeAction, key: jax.Array) -> nnx.State:
  """Fresh adapter parameters (zero output at init); attach with `with_adapter`."""
  return _init(config, spec)(key)


def with_adapter(params: nnx.State, adapter_params: nnx.State) -> nnx.State:
  """The DiT state with the adapter's under "adapter" (one tree for `lora.make_optimizer`)."""
  if ADAPTER_KEY in params:
    raise ValueError(f"params: already holds an {ADAPTER_KEY!r} entry")
  return nnx.State({**params, ADAPTER_KEY: adapter_params})


def split_adapter(params: nnx.State) -> tuple[nnx.State, nnx.State | None]:
  """(backbone state, adapter state or None): the inverse of `with_adapter`."""
  backbone = nnx.State({k: v for k, v in params.items() if k != ADAPTER_KEY})
  return backbone, params.get(ADAPTER_KEY)


def adapter_conditions(config: configs.DiTConfig, spec, adapter_params: nnx.State, latents_shape, *,
                       motion=None, latent_actions=None) -> dict[str, jax.Array]:
  """The DiT condition hooks an adapter produces: `{"side_tokens": ...}` (SideInput, from
  `motion = (M, g)`) or `{"time_bias": [B, T, D]}` (NativeAction, from `latent_actions[B, T, A]`)."""
  module = nnx.merge(_graphdef(config, spec), adapter_params)
  if isinstance(spec, SideInput):
    if motion is None:
      raise ValueError("motion: the SideInput adapter needs motion = (M, g)")
    _check_motion(*motion, spec.channels, tuple(latents_shape))
    return {"side_tokens": module(*motion)}
  a_shape = _shape(latent_actions)
  if latent_actions is None or a_shape != tuple(latents_shape[:2]) + (spec.action_dim,):
    raise ValueError(f"latent_actions: expected [B, T, A] = {tuple(latents_shape[:2]) + (spec.action_dim,)} "
                     f"(one pooled action per latent frame, `pool_actions`), got "
                     f"{None if latent_actions is None else a_shape}")
  return {"time_bias": module(latent_actions)}


def apply(config: configs.DiTConfig, spec, params: nnx.State, latents, timesteps, context, *, motion=None,
          latent_actions=None, **dit_kwargs):
  """The conditioned DiT as a pure function: `dit.apply` with the adapter's input.

  spec None: the plain backbone. SideInput / NativeAction: `params` = `with_adapter(dit, adapter)`;
  the adapter's `side_tokens` / `time_bias` are computed from `motion = (M, g)` / `latent_actions`.
  SideConcat: `config` and `params` are the widened ones (`widen_for_side_concat`), `latents` the
  noisy latents only; [M | g] is concatenated here. (The I2V condition is part of the latents:
  `i2v_input`.) dit_kwargs: the rest of `dit.apply`'s keywords (features, mask, cache, ...).
  """
  backbone, adapter_params = split_adapter(params)
  if spec is None or isinstance(spec, SideConcat):
    if adapter_params is not None:
      raise ValueError(f"params: holds {ADAPTER_KEY!r} parameters but spec {spec!r} has none")
    if spec is not None:
      latents = side_concat_input(latents, *(motion if motion is not None else (None, None)),
                                  channels=spec.channels)
    return dit.apply(config, backbone, latents, timesteps, context, **dit_kwargs)
  if adapter_params is None:
    raise ValueError(f"params: expected an {ADAPTER_KEY!r} entry for {type(spec).__name__} (with_adapter)")
  conditions = adapter_conditions(config, spec, adapter_params, _shape(latents), motion=motion,
                                  latent_actions=latent_actions)
  return dit.apply(config, backbone, latents, timesteps, context, **conditions, **dit_kwargs)


# ---------------------------------------------------------------------------------------------------
# 2. I2V visual condition (Wan2.2 I2V-A14B)


def _check_pristine(pristine):
  p_shape = _shape(pristine)
  if len(p_shape) != 5:
    raise ValueError(f"pristine: expected the I2V condition latent [B, T, h, w, C], got {p_shape}")
  return p_shape


def _i2v_mask(frame0_and_later: jax.Array) -> jax.Array:
  """[B, T, h, w] per-cell mask value -> `[B, T, h, w, 4]` (broadcast over the 4 mask channels)."""
  return jnp.broadcast_to(frame0_and_later[..., None], frame0_and_later.shape + (I2V_MASK_CHANNELS,))


def i2v_pristine_condition(pristine) -> jax.Array:
  """Wan's native I2V condition `[mask 4 | latent C]`: mask 1 on latent frame 0, 0 later.

  pristine: `[B, T, h, w, C]`, the VAE encoding of [image, zero frames] (not zeros after frame 0)."""
  b, t, h, w, _ = _check_pristine(pristine)
  pristine = jnp.asarray(pristine, jnp.float32)
  mask = jnp.broadcast_to((jnp.arange(t) == 0).astype(jnp.float32)[None, :, None, None], (b, t, h, w))
  return jnp.concatenate([_i2v_mask(mask), pristine], axis=-1)


def i2v_motion_condition(pristine, motion_feature, gate) -> jax.Array:
  """The motion I2V condition: frame 0 native (pristine, mask 1); frames k >= 1 latent
  M_k + (1 - g_k) * pristine_k and mask g_k on all 4 mask channels. `[B, T, h, w, 4 + C]` float32."""
  p_shape = _check_pristine(pristine)
  _check_motion(motion_feature, gate, p_shape[-1], p_shape)
  pristine = jnp.asarray(pristine, jnp.float32)
  m, g = jnp.asarray(motion_feature, jnp.float32), jnp.asarray(gate, jnp.float32)
  later = (jnp.arange(p_shape[1]) > 0)[None, :, None, None]  # [1, T, 1, 1]
  latent = jnp.where(later[..., None], m + (1.0 - g[..., None]) * pristine, pristine)
  mask = jnp.where(later, g, 1.0)
  return jnp.concatenate([_i2v_mask(mask), latent], axis=-1)


def i2v_input(noisy, condition) -> jax.Array:
  """Wan's I2V DiT input `[noise | mask 4 | latent C]` (36 channels for C = 16)."""
  n_shape, c_shape = _shape(noisy), _shape(condition)
  if len(n_shape) != 5 or len(c_shape) != 5 or n_shape[:4] != c_shape[:4]:
    raise ValueError(f"condition: expected [B, T, h, w, 4 + C] with the noisy latents' [B, T, h, w] = "
                     f"{n_shape[:4]}, got {c_shape}")
  noisy = jnp.asarray(noisy)
  return jnp.concatenate([noisy, jnp.asarray(condition, noisy.dtype)], axis=-1)


def i2v_expert_conditions(config: configs.DiTConfig, pristine, motion_feature, gate) -> dict[str, jax.Array]:
  """`{high: motion condition, low: pristine condition}` keyed by `config.experts` (paper appendix
  "Wan2.2 Implementation": the pristine condition is restored at the expert switch)."""
  configs.need_experts(config)
  high, low = config.experts
  return {high: i2v_motion_condition(pristine, motion_feature, gate), low: i2v_pristine_condition(pristine)}


def i2v_condition_for(config: configs.DiTConfig, t, conditions: Mapping[str, jax.Array]) -> jax.Array:
  """The condition of a concrete timestep's expert (`configs.expert_for`: t >= boundary -> high)."""
  return conditions[configs.expert_for(config, t)]


def i2v_two_expert(config: configs.DiTConfig, params: Mapping[str, nnx.State], context, pristine, motion_feature,
                   gate, **dit_kwargs):
  """A `diffusion.samplers.TwoExpert` for Wan2.2 I2V-A14B: each expert's velocity_fn(x, t) runs
  `dit.apply(config, params[expert], i2v_input(x, its condition), t, context)`."""
  from hydra0_jax.diffusion.samplers import TwoExpert  # noqa: PLC0415 (models need not import diffusion)

  conditions = i2v_expert_conditions(config, pristine, motion_feature, gate)
  if set(params) != set(config.experts):
    raise ValueError(f"params: expected one tree per expert {config.experts}, got {sorted(params)}")

  def velocity_fn(expert):
    return lambda x, t: dit.apply(config, params[expert], i2v_input(x, conditions[expert]), t, context,
                                  **dit_kwargs)

  return TwoExpert(velocity_fn(config.experts[0]), velocity_fn(config.experts[1]), float(config.boundary))


# ---------------------------------------------------------------------------------------------------
# 3. Side concat (Wan2.2 TI2V-5B)


def side_concat_input(noisy, motion_feature, gate, *, channels: int) -> jax.Array:
  """`[noise | M | g]` (48 + 48 + 1 = 97 channels for TI2V-5B); the side input is neither noised nor
  updated by the sampler, the caller passes the same (M, g) at every step."""
  n_shape = _shape(noisy)
  if len(n_shape) != 5:
    raise ValueError(f"latents: expected the noisy latents [B, T, h, w, C], got {n_shape}")
  if motion_feature is None or gate is None:
    raise ValueError("motion: the SideConcat adapter needs motion = (M, g)")
  _check_motion(motion_feature, gate, channels, n_shape)
  noisy = jnp.asarray(noisy)
  return jnp.concatenate([noisy, motion_channels(motion_feature, gate).astype(noisy.dtype)], axis=-1)


def _widen_rows(value: jax.Array, patch_size: int, old: int, extra: int) -> jax.Array:
  """[..., P * old, n] -> [..., P * (old + extra), n]: zero rows for the new channels of every patch
  position (patchify flattens (pt, ph, pw, C) with C fastest)."""
  *lead, rows, n = value.shape
  grouped = value.reshape(*lead, patch_size, old, n)
  zeros = jnp.zeros((*lead, patch_size, extra, n), value.dtype)
  return jnp.concatenate([grouped, zeros], axis=-2).reshape(*lead, patch_size * (old + extra), n)


def widen_patch_embedding(config: configs.DiTConfig, params, extra_channels: int):
  """(config with in_channels + extra, params whose patch embedding takes the extra input channels
  (appended after the old ones) through zero rows): the output is unchanged for any extra input.

  params: one expert's state, or a two-expert `{name: state}` (each widened). A LoRA on the patch
  embedding gets zero rows in A too."""
  if not is_int(extra_channels) or extra_channels < 1:
    raise ValueError(f"extra_channels: expected a positive integer, got {extra_channels!r}")
  if isinstance(params, Mapping) and config.experts and set(params.keys()) == set(config.experts):
    new_config = None
    out = {}
    for name, expert in params.items():
      new_config, out[name] = widen_patch_embedding(config, expert, extra_channels)
    return new_config, out
  patch_size, old = math.prod(config.patch), config.in_channels
  flat = dict(nnx.to_flat_state(params))
  key = ("patch_embedding", "kernel")
  if key not in flat or _shape(flat[key].get_value())[-2] != patch_size * old:
    found = _shape(flat[key].get_value()) if key in flat else None
    raise ValueError(f"params.patch_embedding.kernel: expected [{patch_size * old}, {config.dim}] for "
                     f"config.in_channels={old}, got {found}")
  for path in [p for p in flat if p[0] == "patch_embedding" and p[-1] in ("kernel", "a")]:
    flat[path] = flat[path].replace(value=_widen_rows(flat[path].get_value(), patch_size, old,
                                                      int(extra_channels)))
  new_config = dataclasses.replace(config, in_channels=old + int(extra_channels))
  return new_config, nnx.from_flat_state(list(flat.items()))


def widen_for_side_concat(config: configs.DiTConfig, params, spec: SideConcat = SideConcat()):
  """`widen_patch_embedding` by the side input's C + 1 channels (TI2V-5B: 48 -> 97)."""
  _check_positive(spec, "channels")
  return widen_patch_embedding(config, params, spec.in_channels)


# ---------------------------------------------------------------------------------------------------
# 4. Native action: the latent-frame pooling of the per-frame actions (`data.actions.frame_actions`)


def pool_actions(actions, temporal_stride: int = 4) -> jax.Array:
  """Per-frame actions `[..., T, A]` -> latent-frame actions `[..., K, A]` (float32), with the windows
  of `flow.motion.pool_to_latent` (architecture.md §3 "Latent time"): latent 0 <- frame 0 (the zero action of
  `data.actions.frame_actions`), latent k >= 1 <- mean of frames stride*k - (stride-1) .. stride*k."""
  if not is_int(temporal_stride) or temporal_stride < 1:
    raise ValueError(f"temporal_stride: expected an integer >= 1, got {temporal_stride!r}")
  a_shape, stride = _shape(actions), int(temporal_stride)
  if len(a_shape) < 2 or a_shape[-2] < 1 or (a_shape[-2] - 1) % stride:
    raise ValueError(f"actions: expected [..., T, A] with T = 1 + {stride} (K - 1) frames, got {a_shape}")
  actions = jnp.asarray(actions, jnp.float32)
  *lead, t, a = actions.shape
  later = actions[..., 1:, :].reshape(*lead, (t - 1) // stride, stride, a).mean(axis=-2)
  return jnp.concatenate([actions[..., :1, :], later], axis=-2)
