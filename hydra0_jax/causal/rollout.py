"""Chunk-by-chunk (causal) rollout through the KV cache (paper §2.3, appendix "Autoregressive Conversion
Details"; DESIGN §1.6; notes/causal_dmd.md).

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

This is the inference half of §2.3; the model it runs is trained with the two-stream teacher-forcing
mask (`models/masks.TeacherForcingMask`), under which noisy chunk c sees exactly what it sees here.
Classifier-free guidance is not offered: the unconditional pass would need a cache of its own (the
paper's causal and distilled models sample with guidance 0).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from hydra0_jax.diffusion import samplers, schedule
from hydra0_jax.models import conditioning, dit, world
from hydra0_jax.rollout import SampleSettings, latent_condition


@dataclasses.dataclass(frozen=True)
class CausalSettings:
  """chunk_frames: latent frames per chunk (7); max_frames: the attention cap in latent frames, sink
  chunk included (24); both static."""
  chunk_frames: int = 7
  max_frames: int = 24

  def __post_init__(self):
    if self.chunk_frames < 1:
      raise ValueError(f"CausalSettings.chunk_frames: expected >= 1, got {self.chunk_frames}")
    if self.max_frames < 2 * self.chunk_frames:
      raise ValueError(f"CausalSettings.max_frames: expected >= 2 * chunk_frames = {2 * self.chunk_frames} "
                       f"(the sink chunk + the chunk being generated), got {self.max_frames}")


def _chunk_slice(x, start, size: int):
  """x[:, start:start + size] for a traced start (every condition array is [B, K, ...])."""
  return jax.lax.dynamic_slice_in_dim(x, start, size, axis=1)


def _check(model: world.WorldModel, settings: SampleSettings, num_frames: int, causal: CausalSettings):
  if settings.guidance not in (0.0, 1.0):
    raise ValueError(f"SampleSettings.guidance: the causal rollout samples without guidance (0), got "
                     f"{settings.guidance}: an unconditional pass would need its own KV cache")
  if num_frames % causal.chunk_frames:
    raise ValueError(f"num_frames: expected a multiple of chunk_frames = {causal.chunk_frames} latent frames, "
                     f"got {num_frames}")
  if model.dit_config.experts:
    raise ValueError("model.backbone: the causal rollout runs one expert (a two-expert config was given)")


def causal_sample_latents(model: world.WorldModel, settings: SampleSettings, causal: CausalSettings, params,
                          first_latent, cond, context, key, *, num_frames: int) -> jax.Array:
  """Latents `[B, K, h, w, C]` (float32), chunk by chunk through the KV cache, for the clean first latent
  `[B, h, w, C]` and a full-window `cond` of `world.velocity` (K = num_frames latent frames)."""
  _check(model, settings, num_frames, causal)
  cfg = model.dit_config
  first = jnp.asarray(first_latent, jnp.float32)
  b, h, w, c = first.shape
  cf = causal.chunk_frames
  num_chunks = num_frames // cf
  _, ph, pw = cfg.patch
  cache = dit.init_cache(cfg, b, tokens_per_frame=(h // ph) * (w // pw), chunk_frames=cf,
                         max_frames=causal.max_frames)
  dtype = cfg.compute_dtype
  ctx = jnp.asarray(context).astype(dtype)
  grid = schedule.inference_schedule(settings.num_steps, settings.shift, grid=settings.grid)
  sampler = samplers.unipc if settings.sampler == "unipc" else samplers.euler
  noise = jax.random.normal(key, (num_chunks, b, cf, h, w, c), jnp.float32)
  frame_in_chunk = jnp.arange(cf)
  if model.condition == "i2v" and "i2v_condition" not in cond:  # built over the window, then sliced
    cond = {"i2v_condition": conditioning.i2v_motion_condition(cond["pristine"], *cond["motion"])}

  def chunk_step(cache, xs):
    index, chunk_noise = xs
    start = index * cf
    chunk_cond = {name: (tuple(_chunk_slice(a, start, cf) for a in value) if isinstance(value, tuple)
                         else _chunk_slice(value, start, cf)) for name, value in cond.items()}

    def call(x, t, cache):
      return world.velocity(model, params, x.astype(dtype), t, ctx, chunk_cond, cache=cache, cache_write=index)

    pinned = (index == 0) & (frame_in_chunk == 0) if model.pins_first_frame else jnp.zeros((cf,), bool)
    x_T = jnp.where(pinned[None, :, None, None, None], first[:, None], chunk_noise)
    # The cache a denoising call writes holds this chunk's noisy K/V; the recache below replaces them.
    velocity_fn = lambda x, t: call(x, t, cache)[0]  # noqa: E731
    x0 = sampler(velocity_fn, x_T, grid, per_frame=True, frame_mask=~pinned)
    _, cache = call(x0, jnp.zeros((b, cf), jnp.float32), cache)
    return cache, x0

  _, chunks = jax.lax.scan(chunk_step, cache, (jnp.arange(num_chunks), noise))
  return jnp.moveaxis(chunks, 0, 1).reshape(b, num_frames, h, w, c)


def causal_rollout(model: world.WorldModel, codec, settings: SampleSettings, causal: CausalSettings, params,
                   first_frame, tracks_px, visible, context, key, actions=None):
  """Predicted video `[B, T, H, W, 3]` in [-1, 1] from the causal model, chunk by chunk; the arguments
  and checks of `rollout.rollout`, with K = 1 + (T - 1) / 4 latent frames a multiple of chunk_frames."""
  frame = jnp.asarray(first_frame)
  if frame.ndim != 4 or frame.shape[-1] != 3:
    raise ValueError(f"first_frame: expected [B, H, W, 3], got {frame.shape}")
  if frame.dtype == jnp.uint8:
    frame = frame.astype(jnp.float32) / 127.5 - 1.0
  t = jnp.shape(tracks_px)[1]
  if jnp.ndim(tracks_px) != 4 or (t - 1) % codec.temporal_stride:
    raise ValueError(f"tracks_px: expected [B, T, N, 2] with T = 1 + {codec.temporal_stride} (K - 1), got "
                     f"{jnp.shape(tracks_px)}")
  num_frames = 1 + (t - 1) // codec.temporal_stride
  first_latent = codec.encode(frame[:, None])[:, 0]
  height, width = frame.shape[1:3]
  cond = latent_condition(model, first_latent, tracks_px, visible, width=width, height=height, actions=actions,
                          num_frames=num_frames)
  latents = causal_sample_latents(model, settings, causal, params, first_latent, cond, context, key,
                                  num_frames=num_frames)
  return jnp.clip(codec.decode(latents), -1.0, 1.0)


def make_causal_rollout(model: world.WorldModel, codec, settings: SampleSettings = SampleSettings(),
                        causal: CausalSettings = CausalSettings()):
  """`jax.jit` of `causal_rollout` with the static configuration bound (the codec a pytree argument):
  f(params, first_frame, tracks_px, visible, context, key, actions=None) -> video."""
  jitted = jax.jit(lambda codec_, *args, **kwargs: causal_rollout(model, codec_, settings, causal, *args, **kwargs))
  return functools.partial(jitted, codec)
