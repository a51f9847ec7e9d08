"""Tiny world models and inputs shared by the causal tests (imported by name: pytest puts this folder on
sys.path)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.models import conditioning, configs, world

C, CHUNK, MAX_FRAMES, K = 6, 2, 6, 8  # 4 chunks; the cap (sink + 2 chunks) drops chunk 1 for chunk 3
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # the tests' own jits: the same numerics, faster CPU compiles


def flat_draw(draw, key, shape, *args, **kwargs):
  """`draw(key, shape, ...)` (jax.random.normal / uniform) drawn flat and reshaped: the same values (threefry is
  partitionable), but XLA's CPU compile of a rank >= 4 random draw takes ~15 s on the 2-core machine, flat 0.4 s."""
  return draw(key, (int(np.prod(shape)),), *args, **kwargs).reshape(shape)


BASE = configs.DiTConfig(in_channels=C, out_channels=C, dim=32, ffn_dim=64, num_heads=4, num_layers=2,
                         text_dim=16, text_len=8, dtype="float32", attention="xla")


def tiny_model(condition):
  extra = conditioning.I2V_MASK_CHANNELS + C if condition == "i2v" else 0
  return world.WorldModel(dataclasses.replace(BASE, in_channels=C + extra), condition=condition,
                          latent_channels=C, lora_spec=None)


def live_params(model, seed=0, scale=0.05):
  """A 'trained' model: every parameter perturbed, so zero-initialised heads and adapters are live. The
  perturbation is drawn in numpy: a jax.random draw per parameter shape is a ~0.5 s CPU compile each."""
  flat = nnx.to_flat_state(world.init_params(model, jax.random.key(seed)))
  rng = np.random.default_rng(seed + 1)
  return nnx.from_flat_state([(p, v.replace(jnp.asarray(np.asarray(v.get_value()) + scale * rng.standard_normal(
      v.shape).astype(v.dtype)))) if isinstance(v, nnx.Param) else (p, v) for p, v in flat])


def tiny_inputs(seed=0, b=2, n=6):
  """Random first latent frame, tracks, visibility, actions and text context, drawn in numpy (no compiles)."""
  rng = np.random.default_rng(seed)
  normal = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)  # noqa: E731
  first = normal(b, 4, 4, C)
  batch = dict(latent_tracks=jnp.asarray(rng.uniform(-0.9, 0.9, (b, K, n, 2)), jnp.float32),
               latent_visible=jnp.asarray(rng.random((b, K, n)) < 0.8), actions=normal(b, 1 + 4 * (K - 1), 20))
  return first, batch, normal(b, 5, 16)


def window_cond(model, first, batch):
  x0_like = jnp.broadcast_to(first[:, None], (first.shape[0], K) + first.shape[1:])
  return world.conditions(model, x0_like, batch)
