"""Teacher forcing (causal/teacher_forcing.py): the noisy stream's velocity of every chunk equals one
block-causal forward over [clean chunks before it (t = 0) ; the noisy chunk] under the same attention cap,
the computation the KV-cache rollout makes (tests/causal/test_causal_rollout.py checks that side)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from causal_helpers import CHUNK, MAX_FRAMES, K, window_cond, tiny_inputs, tiny_model, live_params

from hydra0_jax.causal import teacher_forcing
from hydra0_jax.models import masks, world


@pytest.mark.parametrize("condition", ["side_input", "i2v"])
def test_noisy_stream_equals_the_per_chunk_block_causal_forward(condition):
  model = tiny_model(condition)
  params = live_params(model, seed=5)
  first, batch, context = tiny_inputs(seed=2)
  keys = jax.random.split(jax.random.key(4), 2)
  clean = jax.random.normal(keys[0], (2, K, 4, 4, 6)).at[:, 0].set(first)
  noisy = clean + jax.random.normal(keys[1], clean.shape)
  t = jnp.repeat(jnp.array([[900.0, 500.0, 250.0, 700.0], [100.0, 990.0, 400.0, 10.0]]), CHUNK, axis=1)
  cond = window_cond(model, first, batch)
  got = np.asarray(jax.jit(lambda p, a, b_, tt, ctx, cd: teacher_forcing.velocity(
      model, p, a, b_, tt, ctx, cd, chunk_frames=CHUNK, max_frames=MAX_FRAMES))(params, clean, noisy, t, context, cond))
  assert got.shape == noisy.shape
  for c in range(K // CHUNK):
    lo, hi = c * CHUNK, (c + 1) * CHUNK
    mask = masks.BlockCausalMask(frames=hi, tokens_per_frame=4, chunk_frames=CHUNK, max_frames=MAX_FRAMES)
    sub = {k: (tuple(a[:, :hi] for a in v) if isinstance(v, tuple) else v[:, :hi]) for k, v in cond.items()}
    x = jnp.concatenate([clean[:, :lo], noisy[:, lo:hi]], axis=1)
    tt = jnp.concatenate([jnp.zeros((2, lo)), t[:, lo:hi]], axis=1)
    want = np.asarray(world.velocity(model, params, x, tt, context, sub, mask=mask))[:, lo:]
    np.testing.assert_allclose(got[:, lo:hi], want, rtol=1e-4, atol=1e-4, err_msg=f"chunk {c}")


def test_bad_shapes_name_the_field():
  model = tiny_model("side_input")
  params = live_params(model)
  first, batch, context = tiny_inputs()
  cond = window_cond(model, first, batch)
  x = jnp.zeros((2, K, 4, 4, 6))
  with pytest.raises(ValueError, match=r"timesteps: expected \[B, K\] = \(2, 8\) per latent frame, got \(2,\)"):
    teacher_forcing.velocity(model, params, x, x, jnp.zeros(2), context, cond, chunk_frames=CHUNK, max_frames=None)
  with pytest.raises(ValueError, match=r"latents: expected a multiple of chunk_frames = 3 latent frames, got 8"):
    teacher_forcing.velocity(model, params, x, x, jnp.zeros((2, K)), context, cond, chunk_frames=3, max_frames=None)
