"""The world action model's heads (models/action_heads.py, paper §2.4) against a numpy float64 reference:
mean + single-query attention pooling per latent frame, LayerNorm, the 2-layer GELU MLP, the slot-to-frame
alignment and the normalisation round trip."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax.models import action_heads

# The widths of the world action model stage's tiny test run (tests/train/test_wam.py): one compiled init.
SPEC = action_heads.HeadsSpec(action_dim=12, state_dim=16, hidden=32, slots=4)
DIM = 32
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # the same numerics, much faster CPU compiles


def _erf(x):
  return np.vectorize(math.erf)(x)


def _numpy_readout(p, tokens):
  """float64 reference of one head on tokens [B, K, L, D] -> [B, K, slots, out]."""
  get = lambda *name: np.asarray(p[name], np.float64)  # noqa: E731
  mean = tokens.mean(axis=-2)
  keys = tokens @ get("attention_pool", "key", "kernel") + get("attention_pool", "key", "bias")
  values = tokens @ get("attention_pool", "value", "kernel") + get("attention_pool", "value", "bias")
  scores = keys @ get("attention_pool", "query") / math.sqrt(tokens.shape[-1])
  w = np.exp(scores - scores.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  pooled = np.concatenate([mean, np.einsum("bkl,bkld->bkd", w, values)], axis=-1)
  mu, var = pooled.mean(-1, keepdims=True), pooled.var(-1, keepdims=True)
  normed = (pooled - mu) / np.sqrt(var + 1e-5) * get("norm", "scale") + get("norm", "bias")
  h = normed @ get("fc1", "kernel") + get("fc1", "bias")
  h = 0.5 * h * (1 + _erf(h / math.sqrt(2)))  # exact GELU
  out = h @ get("fc2", "kernel") + get("fc2", "bias")
  return out.reshape(out.shape[:-1] + (SPEC.slots, -1))


def test_heads_pool_and_predict_like_a_numpy_reference():
  # Randomised parameters (the output layer is zero-initialised), tokens with distinct frames.
  rng = np.random.default_rng(0)
  fresh = nnx.to_flat_state(action_heads.init_heads(SPEC, DIM, jax.random.key(0)))
  heads = nnx.from_flat_state([  # randomised (the output layer is zero-initialised), numpy draws
      (p, v.replace(jnp.asarray(np.asarray(v.get_value()) + 0.3 * rng.normal(size=v.shape), jnp.float32)))
      if isinstance(v, nnx.Param) else (p, v) for p, v in fresh])
  features = rng.normal(size=(2, 3, 2, 3, DIM)).astype(np.float32)  # [B, K, h', w', D]
  apply = jax.jit(lambda h, f: action_heads.apply(SPEC, h, f), compiler_options=FAST_COMPILE)
  actions, states = apply(heads, features)
  assert actions.shape == (2, 3, 4, 12) and states.shape == (2, 3, 4, 16)
  flat = {tuple(map(str, p)): v.get_value() for p, v in nnx.to_flat_state(heads)}
  tokens = features.astype(np.float64).reshape(2, 3, 6, DIM)
  for name, got in (("action", actions), ("state", states)):
    params = {p[1:]: v for p, v in flat.items() if p[0] == name}
    np.testing.assert_allclose(np.asarray(got, np.float64), _numpy_readout(params, tokens), rtol=2e-5, atol=2e-5)
  # The two heads pool with their own parameters: each frame's readout depends on its own tokens only.
  moved = features.copy()
  moved[:, 1] += 1.0
  again, _ = apply(heads, moved)
  np.testing.assert_array_equal(np.asarray(again)[:, [0, 2]], np.asarray(actions)[:, [0, 2]])
  assert not np.allclose(np.asarray(again)[:, 1], np.asarray(actions)[:, 1])


def test_slots_map_to_video_frames_and_statistics_round_trip():
  k, slots = 3, SPEC.slots
  per_slot = np.arange(2 * k * slots * 2, dtype=np.float32).reshape(2, k, slots, 2)
  frames = np.asarray(action_heads.to_frames(jnp.asarray(per_slot)))
  assert frames.shape == (2, 1 + slots * (k - 1), 2)
  for f in range(frames.shape[1]):  # architecture.md §3: latent 0 <- frame 0, latent k <- frames 4k-3 .. 4k
    latent = 0 if f == 0 else (f + slots - 1) // slots
    slot = f - (slots * latent - (slots - 1))
    np.testing.assert_array_equal(frames[:, f], per_slot[:, latent, slot])
  heads = action_heads.init_heads(SPEC, DIM, jax.random.key(0))
  rng = np.random.default_rng(0)
  stats = dict(action_mean=rng.normal(size=12), action_std=rng.uniform(0.5, 2, 12), state_mean=rng.normal(size=16),
               state_std=rng.uniform(0.5, 2, 16))
  got = action_heads.statistics(action_heads.with_statistics(heads, stats))
  values = rng.normal(size=(4, 12))
  normalised = np.asarray(action_heads.normalise(got, "action", values), np.float64)
  np.testing.assert_allclose(normalised, (values - stats["action_mean"]) / stats["action_std"], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(action_heads.denormalise(got, "action", normalised)), values, rtol=1e-5,
                             atol=1e-5)
  with pytest.raises(ValueError, match=r"stats.state_std: expected shape \(16,\)"):
    action_heads.with_statistics(heads, {"state_std": np.ones(4)})
  with pytest.raises(ValueError, match="features: expected width D = 32"):
    action_heads.apply(SPEC, heads, jnp.zeros((1, 2, 2, 2, 4)))
