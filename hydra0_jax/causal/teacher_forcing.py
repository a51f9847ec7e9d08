"""Block-causal teacher forcing over paired [clean ; noisy] streams (paper §2.3, appendix "Autoregressive
Conversion Details"; architecture.md §1.6).

The causal model is trained on whole windows in one forward: the clean latents Z_0 and their noisy
version Z_t (one noise level per chunk, `Objective.chunk_frames`) are concatenated along the frame axis,
both streams at the same RoPE positions, under `masks.TeacherForcingMask`:

  clean chunk c   sees clean chunks <= c (capped to sink + window)   = the rollout's recache of chunk c
  noisy chunk c   sees clean chunks < c (same cap) and itself        = the rollout's denoising of chunk c

so the velocity of noisy chunk c equals what `causal/rollout.py` computes for it from the KV cache
(tests/causal: both against one block-causal forward per chunk). The condition (C_motion, the I2V
condition or the native actions) is the window's, given to both streams: the recache pass runs with it too.
Only the noisy stream's velocity is returned; the clean stream is context.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from hydra0_jax.models import attention, masks, world


def two_stream_condition(model: world.WorldModel, cond: Mapping[str, jax.Array]) -> dict:
  """The window's `cond` for the [clean ; noisy] input: every per-frame array repeated along frames (the
  I2V condition built over the window first: its frame 0 differs from the rest)."""
  return jax.tree.map(lambda a: jnp.concatenate([a, a], axis=1), dict(world.window_condition(model, cond)))


def velocity(model: world.WorldModel, params: nnx.State, clean, noisy, timesteps, context,
             cond: Mapping[str, jax.Array], *, chunk_frames: int, max_frames: int | None, features: bool = False):
  """The noisy stream's velocity `[B, K, h, w, C]` under the teacher-forcing mask; with `features` also the
  clean stream's final token embeddings `[B, K, h', w', D]` (its recache view at t = 0: what the world
  action model's heads read, paper §2.4).

  clean, noisy: `[B, K, h, w, C]` (K a multiple of chunk_frames); timesteps: `[B, K]` per latent frame of
  the noisy stream (the clean stream runs at t = 0); cond: the window's `world.velocity` condition;
  max_frames: the attention cap in latent frames (sink chunk included), None for none.
  """
  clean, noisy = jnp.asarray(clean), jnp.asarray(noisy)
  if clean.shape != noisy.shape or clean.ndim != 5:
    raise ValueError(f"clean, noisy: expected the same [B, K, h, w, C] shape, got {clean.shape} and {noisy.shape}")
  b, k, h, w, _ = noisy.shape
  if k % chunk_frames:
    raise ValueError(f"latents: expected a multiple of chunk_frames = {chunk_frames} latent frames, got {k}")
  t = jnp.asarray(timesteps, jnp.float32)
  if t.shape != (b, k):
    raise ValueError(f"timesteps: expected [B, K] = {(b, k)} per latent frame, got {t.shape}")
  cfg = model.dit_config
  pt, ph, pw = cfg.patch
  if pt != 1:
    raise ValueError(f"model.backbone.patch: expected a temporal patch of 1 (chunks count latent frames), got {pt}")
  grid = (k // pt, h // ph, w // pw)
  mask = masks.TeacherForcingMask(frames=grid[0], tokens_per_frame=grid[1] * grid[2], chunk_frames=chunk_frames,
                                  max_frames=max_frames)
  rope = attention.repeat_rope(attention.rope_frequencies(*grid, cfg.head_dim), 2)
  latents = jnp.concatenate([clean.astype(jnp.float32), noisy.astype(jnp.float32)], axis=1)
  both_t = jnp.concatenate([jnp.zeros_like(t), t], axis=1)
  out = world.velocity(model, params, latents, both_t, context, two_stream_condition(model, cond), mask=mask,
                       rope=rope, **({"features": (-1,)} if features else {}))
  if not features:
    return out[:, k:]
  v, feats = out
  return v[:, k:], feats["final"][:, :grid[0]]
