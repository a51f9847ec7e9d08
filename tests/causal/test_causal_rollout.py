"""The chunked KV-cache rollout (causal/rollout.py) against an independent reference: each chunk sampled
with the full-sequence block-causal forward (no cache; history recomputed at t = 0 every call, the
attention cap as a mask), for the motion and i2v conditions; plus causality (a later
chunk's condition never changes an earlier chunk) and the checks on bad settings."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from causal_helpers import (CHUNK, FAST_COMPILE, MAX_FRAMES, C, K, flat_draw, live_params, tiny_inputs, tiny_model,
                            window_cond)

from hydra0_jax import rollout
from hydra0_jax.causal import rollout as causal
from hydra0_jax.diffusion import samplers, schedule
from hydra0_jax.models import masks, world

SETTINGS = rollout.SampleSettings(num_steps=3, sampler="unipc", chunk_frames=CHUNK, max_frames=MAX_FRAMES)


def _reference(model, params, first, cond, context, key):
  """Chunk by chunk without a cache: the velocity of chunk c comes from one forward over [clean chunks
  < c (t = 0) ; x (t)] under the capped block-causal mask, with the condition of those frames."""
  b = first.shape[0]
  noise = np.asarray(flat_draw(jax.random.normal, key, (K // CHUNK, b, CHUNK, 4, 4, C), jnp.float32))
  grid = schedule.inference_schedule(SETTINGS.num_steps, SETTINGS.shift, grid=SETTINGS.grid)
  done = []
  for c in range(K // CHUNK):
    frames = (c + 1) * CHUNK
    mask = masks.BlockCausalMask(frames=frames, tokens_per_frame=4, chunk_frames=CHUNK, max_frames=MAX_FRAMES)
    sub = jax.tree.map(lambda a: a[:, :frames], cond)
    history = jnp.concatenate(done, axis=1) if done else jnp.zeros((b, 0, 4, 4, C))

    def velocity_fn(x, t, history=history, mask=mask, sub=sub):
      full_t = jnp.concatenate([jnp.zeros((b, history.shape[1])), t], axis=1)
      v = world.velocity(model, params, jnp.concatenate([history, x], axis=1), full_t, context, sub, mask=mask)
      return v[:, history.shape[1]:]

    pin = np.zeros(CHUNK, bool)
    pin[0] = c == 0 and model.pins_first_frame
    x_T = np.where(pin[None, :, None, None, None], np.asarray(first)[:, None], noise[c])
    # Each chunk's sampler jitted (op by op, each chunk's new shapes are seconds of CPU compiles).
    chunk = jax.jit(lambda x, fn=velocity_fn, pin=pin: samplers.unipc(fn, x, grid, per_frame=True, frame_mask=~pin),
                    compiler_options=FAST_COMPILE)
    done.append(chunk(jnp.asarray(x_T)))
  return np.asarray(jnp.concatenate(done, axis=1))


# native_action's per-frame condition is sliced at the chunk offsets by the same code as side_input's (M, g).
@pytest.mark.parametrize("condition", ["side_input", "i2v"])
def test_cached_rollout_equals_the_masked_full_sequence_reference(condition):
  model = tiny_model(condition)
  params = live_params(model)
  first, batch, context = tiny_inputs()
  cond = window_cond(model, first, batch)
  key = jax.random.key(7)
  # Through rollout.sample_latents: SampleSettings.chunk_frames selects the causal sampler.
  sample = jax.jit(lambda p, f, cd, ctx, k: rollout.sample_latents(model, SETTINGS, p, f, cd, ctx, k, num_frames=K),
                   compiler_options=FAST_COMPILE)
  got = np.asarray(sample(params, first, cond, context, key))
  want = _reference(model, params, first, cond, context, key)
  assert got.shape == (2, K, 4, 4, C) and np.isfinite(got).all()
  np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
  if model.pins_first_frame:
    np.testing.assert_array_equal(got[:, 0], np.asarray(first))


def test_a_later_condition_never_changes_an_earlier_chunk():
  model = tiny_model("side_input")
  params = live_params(model, seed=3)
  first, batch, context = tiny_inputs(seed=1)
  moved = dict(batch, latent_tracks=batch["latent_tracks"].at[:, 2 * CHUNK:].add(0.3))  # chunks 2, 3 only
  key = jax.random.key(0)
  sample = jax.jit(lambda cd: causal.sample_latents(model, SETTINGS, params, first, cd, context, key, num_frames=K),
                   compiler_options=FAST_COMPILE)  # one compile for both runs
  runs = [np.asarray(sample(window_cond(model, first, b))) for b in (batch, moved)]
  np.testing.assert_array_equal(runs[0][:, :2 * CHUNK], runs[1][:, :2 * CHUNK])
  assert not np.allclose(runs[0][:, 2 * CHUNK:], runs[1][:, 2 * CHUNK:], atol=1e-4)


def test_a_clip_of_part_of_a_chunk_is_the_start_of_the_whole_chunks_rollout():
  # K - 1 frames (the last chunk one frame short): generated as K frames with the last frame's condition held
  # for the extra one, then cut; the independent run samples K frames from that padded condition itself.
  model = tiny_model("side_input")
  params = live_params(model, seed=2)
  first, batch, context = tiny_inputs(seed=4)
  cond = window_cond(model, first, batch)
  short = jax.tree.map(lambda a: a[:, :K - 1], cond)
  padded = jax.tree.map(lambda a: np.concatenate([np.asarray(a), np.asarray(a)[:, -1:]], axis=1), short)
  key = jax.random.key(5)
  got = causal.sample_latents(model, SETTINGS, params, first, short, context, key, num_frames=K - 1)
  whole = causal.sample_latents(model, SETTINGS, params, first, padded, context, key, num_frames=K)
  assert got.shape == (2, K - 1, 4, 4, C)
  np.testing.assert_allclose(np.asarray(got), np.asarray(whole)[:, :K - 1], rtol=1e-6, atol=1e-6)


def test_bad_settings_name_the_field():
  model = tiny_model("side_input")
  params = live_params(model)
  first, batch, context = tiny_inputs()
  cond = window_cond(model, first, batch)
  with pytest.raises(ValueError, match=r"num_frames: expected at least one latent frame, got 0"):
    causal.sample_latents(model, SETTINGS, params, first, cond, context, jax.random.key(0), num_frames=0)
  with pytest.raises(ValueError, match=r"guidance: the causal rollout samples without guidance"):
    dataclasses.replace(SETTINGS, guidance=3.0)
  with pytest.raises(ValueError, match=r"max_frames: expected >= 2 \* chunk_frames = 14"):
    rollout.SampleSettings(chunk_frames=7, max_frames=10)
