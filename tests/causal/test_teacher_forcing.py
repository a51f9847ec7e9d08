"""Teacher forcing (causal/teacher_forcing.py): the noisy stream's velocity of every chunk equals one
block-causal forward over [clean chunks before it (t = 0) ; the noisy chunk] under the same attention cap,
the computation the KV-cache rollout makes (tests/causal/test_causal_rollout.py checks that side)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from causal_helpers import CHUNK, FAST_COMPILE, MAX_FRAMES, K, live_params, tiny_inputs, tiny_model, window_cond

from hydra0_jax.causal import teacher_forcing
from hydra0_jax.models import masks, world
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import objective as objective_lib
from hydra0_jax.train import step as step_lib


@pytest.mark.parametrize("condition", ["side_input", "i2v"])
def test_noisy_stream_equals_the_per_chunk_block_causal_forward(condition):
  model = tiny_model(condition)
  params = live_params(model, seed=5)
  first, batch, context = tiny_inputs(seed=2)
  rng = np.random.default_rng(4)
  clean = jnp.asarray(rng.standard_normal((2, K, 4, 4, 6)), jnp.float32).at[:, 0].set(first)
  noisy = clean + jnp.asarray(rng.standard_normal(clean.shape), jnp.float32)
  t = jnp.repeat(jnp.array([[900.0, 500.0, 250.0, 700.0], [100.0, 990.0, 400.0, 10.0]]), CHUNK, axis=1)
  cond = window_cond(model, first, batch)
  got = np.asarray(jax.jit(lambda p, a, b_, tt, ctx, cd: teacher_forcing.velocity(
      model, p, a, b_, tt, ctx, cd, chunk_frames=CHUNK, max_frames=MAX_FRAMES), compiler_options=FAST_COMPILE)(
          params, clean, noisy, t, context, cond))
  assert got.shape == noisy.shape
  # The reference, one block-causal forward per chunk, jitted too (op by op, each chunk's new shapes are
  # ~5 s of CPU compiles): the same world.velocity as the rollout calls, not the teacher-forcing code.
  reference = jax.jit(lambda x, tt, sub, mask: world.velocity(model, params, x, tt, context, sub, mask=mask),
                      static_argnames="mask", compiler_options=FAST_COMPILE)
  for c in range(K // CHUNK):
    lo, hi = c * CHUNK, (c + 1) * CHUNK
    mask = masks.BlockCausalMask(frames=hi, tokens_per_frame=4, chunk_frames=CHUNK, max_frames=MAX_FRAMES)
    sub = jax.tree.map(lambda a: a[:, :hi], cond)
    x = jnp.concatenate([clean[:, :lo], noisy[:, lo:hi]], axis=1)
    tt = jnp.concatenate([jnp.zeros((2, lo)), t[:, lo:hi]], axis=1)
    want = np.asarray(reference(x, tt, sub, mask=mask))[:, lo:]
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


def test_teacher_forced_training_step_learns_and_configures_causal_sampling():
  model = dataclasses.replace(tiny_model("side_input"), trainable=(".*",))
  optim = step_lib.OptimConfig(learning_rate=1e-2, warmup_steps=0)
  tx = step_lib.make_tx(optim)
  state, frozen = step_lib.split_params(model, live_params(model, seed=4))  # live: the zero head would hide it
  state = step_lib.init_state(state, tx, jax.random.key(1), ema=False)
  first, batch, context = tiny_inputs(seed=3)
  code = jnp.linspace(-1, 1, 2)[:, None, None, None, None]  # learnable latents: a smooth per-sample code
  batch = dict(batch, latents=jnp.broadcast_to(code * jnp.linspace(-1, 1, 6), (2, K, 4, 4, 6)), context=context,
               mode=jnp.array([1, 3]), dataset=jnp.zeros((2,), jnp.int32))
  causal = objective_lib.Objective(chunk_frames=CHUNK, teacher_forcing=True, max_frames=MAX_FRAMES)
  params = step_lib.merge_params(state["params"], frozen)
  # Both losses in one fast-compiled jit (op by op, their rank-5 noise draws alone compile for seconds).
  loss_tf, loss_bi = jax.jit(lambda p, b, k: tuple(objective_lib.loss_terms(model, o, p, b, k)[0] for o in (
      causal, objective_lib.Objective(chunk_frames=CHUNK))), compiler_options=FAST_COMPILE)(params, batch,
                                                                                             jax.random.key(2))
  assert np.isfinite(float(loss_tf)) and not np.isclose(float(loss_tf), float(loss_bi))  # the two-stream forward
  step = jax.jit(step_lib.make_train_step(model, causal, tx, optim), compiler_options=FAST_COMPILE)
  losses = []
  for _ in range(30):
    state, metrics = step(state, frozen, batch)
    losses.append(float(metrics["loss"]))
  assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses
  with pytest.raises(ValueError, match=r"Objective.chunk_frames: teacher forcing needs the chunk"):
    objective_lib.Objective(teacher_forcing=True)
  with pytest.raises(ValueError, match=r"Objective.max_frames: expected >= 2 \* chunk_frames = 14 or None, got 10"):
    objective_lib.Objective(teacher_forcing=True, chunk_frames=7, max_frames=10)
  c = config_lib.base_config()
  c.objective.teacher_forcing, c.objective.chunk_frames = True, 7
  settings = config_lib.make_sample_settings(c)
  assert (settings.chunk_frames, settings.max_frames) == (7, 24)
  assert config_lib.make_objective(c).teacher_forcing
