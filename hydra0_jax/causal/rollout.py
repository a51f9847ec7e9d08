"""Chunk-by-chunk (causal) rollout through the KV cache (paper §2.3, appendix "Autoregressive Conversion
Details"; architecture.md §1.6).

The causal world model generates the latent video in chunks of `chunk_frames` latent frames (7 in the
paper: 21 latent frames = 3 chunks). One `jax.lax.scan` over the chunks carries the stacked KV cache:

  chunk c:  x <- noise (chunk 0: its first latent frame pinned to the clean image latent, t = 0)
            denoise x with the sampler; every velocity call writes chunk c's K/V into its own cache
              slots (overwritten by the next call) and attends to the cache's visible keys: the clean
              history (sink chunk + the most recent window, `max_frames` latent frames in all, 24 in the
              paper) and chunk c itself
            recache: one forward of the clean chunk at t = 0 writes its K/V, the history of chunk c + 1
  the motion condition C_motion = (M, g) (or the native actions) is computed once in full-window
  coordinates from the first latent frame and sliced at each chunk's absolute frame offset; RoPE
  positions are absolute (`frame_offset = c * chunk_frames`), so the cache ring needs no re-rotation.
  A clip of K latent frames that is not a whole number of chunks (241 video frames = 61 latents) is generated
  with its last chunk whole, the extra frames conditioned as the last one, and cut to K: causality makes
  the kept frames exactly those of the longer rollout.

The distilled student (`distill/`, paper §2.3 "Few-step distillation") samples each chunk with the
re-noising sampler (`settings.sampler = "renoise"`, 4 steps). Its self-forcing training rollout is this
same function with `exit_step` set: each chunk stops at the clean estimate of that denoising step, only
that call is differentiated (the earlier steps and the recache run on gradient-stopped parameters), so
no gradient crosses the KV cache into earlier chunks and memory stays one forward per chunk.

`rollout.rollout` / `make_rollout` run it when `SampleSettings.chunk_frames` is set; the model is trained
with the two-stream teacher-forcing forward (`causal/teacher_forcing.py`), under which noisy chunk c sees
exactly what it sees here. Classifier-free guidance is not offered (`SampleSettings` refuses it): the
unconditional pass would need a cache of its own; the paper's causal and distilled models sample with
guidance 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydra0_jax.diffusion import samplers, schedule
from hydra0_jax.models import dit, world


def _check(model: world.WorldModel, settings, num_frames: int):
  if settings.chunk_frames is None:
    raise ValueError("settings.chunk_frames: expected the causal model's chunk in latent frames, got None")
  if num_frames < 1:
    raise ValueError(f"num_frames: expected at least one latent frame, got {num_frames}")
  if model.backbone.experts:
    raise ValueError(f"model.backbone: the causal rollout runs one single-expert network (the paper's causal "
                     f"model is of the TI2V-5B family, §2.3), got the two-expert backbone {model.backbone.experts} "
                     f"(expert {model.expert!r}); sample a two-expert model bidirectionally (chunk_frames None)")


def sample_latents(model: world.WorldModel, settings, params, first_latent, cond, context, key, *,
                   num_frames: int, exit_step=None) -> jax.Array:
  """Latents `[B, K, h, w, C]` (float32, model space), chunk by chunk through the KV cache, for the clean
  first latent `[B, h, w, C]` and a full-window `cond` of `world.velocity` (K = num_frames latent frames).
  settings: a `rollout.SampleSettings` with chunk_frames set (`rollout.sample_latents` dispatches here).

  exit_step: None (sampling), or the self-forcing training rollout of a "renoise" student (module
  docstring): an int or traced int32 in [0, num_steps), the denoising step whose clean estimate each
  chunk returns (the same for every chunk); gradients reach `params` through those calls only."""
  _check(model, settings, num_frames)
  if exit_step is not None and settings.sampler != "renoise":
    raise ValueError(f"settings.sampler: exit_step (the self-forcing rollout) needs 'renoise', got "
                     f"{settings.sampler!r}")
  cfg = model.dit_config
  first = jnp.asarray(first_latent, jnp.float32)
  b, h, w, c = first.shape
  cf = settings.chunk_frames
  num_chunks = -(-num_frames // cf)
  padded = num_chunks * cf  # a clip that is not whole chunks: its last chunk is generated whole, then cut
  _, ph, pw = cfg.patch
  # No cap: a cache of the whole window (at least the sink and one more chunk, as the cache requires).
  max_frames = settings.max_frames or max(padded, 2 * cf)
  cache = dit.init_cache(cfg, b, tokens_per_frame=(h // ph) * (w // pw), chunk_frames=cf, max_frames=max_frames)
  dtype = cfg.compute_dtype
  ctx = jnp.asarray(context).astype(dtype)
  grid = schedule.inference_schedule(settings.num_steps, settings.shift, grid=settings.grid)
  sampler = samplers.unipc if settings.sampler == "unipc" else samplers.euler
  if settings.sampler == "renoise":  # fresh noise per step and chunk, from a key of its own
    key, renoise_key = jax.random.split(key)
    chunk_keys = jax.random.split(renoise_key, num_chunks)
  else:
    chunk_keys = jnp.zeros((num_chunks,), jnp.uint32)  # unused
  noise = jax.random.normal(key, (num_chunks, b, cf, h, w, c), jnp.float32)
  frame_in_chunk = jnp.arange(cf)
  cond = world.window_condition(model, cond)  # then sliced at each chunk's absolute offset
  if padded != num_frames:
    # The last chunk's extra frames take the last frame's condition. Attention is causal, so they change
    # none of the kept frames: those are the first num_frames of a padded-length rollout.
    cond = jax.tree.map(lambda a: jnp.pad(a, [(0, 0), (0, padded - num_frames)] + [(0, 0)] * (a.ndim - 2),
                                          mode="edge"), cond)
  # The self-forcing rollout: earlier steps and the recache run on gradient-stopped parameters.
  frozen_params = params if exit_step is None else jax.lax.stop_gradient(params)

  def chunk_step(cache, xs):
    index, chunk_noise, chunk_key = xs
    start = index * cf
    chunk_cond = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, cf, axis=1), cond)

    def call(p, x, t, cache):
      return world.velocity(model, p, x, t, ctx, chunk_cond, cache=cache, cache_write=index)

    pinned = (index == 0) & (frame_in_chunk == 0) if model.pins_first_frame else jnp.zeros((cf,), bool)
    x_T = jnp.where(pinned[None, :, None, None, None], first[:, None], chunk_noise)
    # The cache a denoising call writes holds this chunk's noisy K/V; the recache below replaces them.
    velocity_fn = lambda x, t: call(params, x, t, cache)[0]  # noqa: E731
    if settings.sampler == "renoise":
      no_grad_fn = lambda x, t: call(frozen_params, x, t, cache)[0]  # noqa: E731
      x0 = samplers.renoise(velocity_fn, x_T, grid, chunk_key, per_frame=True, frame_mask=~pinned,
                            exit_step=exit_step, no_grad_fn=no_grad_fn)
    else:
      x0 = sampler(velocity_fn, x_T, grid, per_frame=True, frame_mask=~pinned)
    _, cache = call(frozen_params, jax.lax.stop_gradient(x0), jnp.zeros((b, cf), jnp.float32), cache)
    return cache, x0

  _, chunks = jax.lax.scan(chunk_step, cache, (jnp.arange(num_chunks), noise, chunk_keys))
  return jnp.moveaxis(chunks, 0, 1).reshape(b, padded, h, w, c)[:, :num_frames]
