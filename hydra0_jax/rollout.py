"""Forward prediction: first frame + action flow (+ text) -> predicted video, as jitted pure functions.

Paper §2.2 (forward mode: "predict what a candidate command will do") and architecture.md §1.3-1.4. The
bidirectional world model denoises the whole window at once:

  1. the first frame is encoded alone (a causal codec gives the same first latent as inside a video);
  2. the pixel tracks of the window are normalised (architecture.md §3), pooled into latent frames and splatted
     from the first latent frame into C_motion = (M, g) (`models/world.py`, `flow/motion.py`), once;
  3. the latents start from noise with the first latent frame pinned as clean context (t = 0), except
     for the i2v condition whose 20 extra channels carry the image (its pristine latent is the codec's
     encoding of [image, zero frames], `codec.pristine`); a UniPC (default, Wan's solver) or Euler sampler
     integrates the flow ODE, optionally with classifier-free guidance on the text. A two-expert world
     model (Wan2.2 I2V-A14B, `WorldModel.two_expert`) routes the steps with t >= boundary to the high-noise
     expert with the motion condition and the rest to the low-noise expert with the pristine condition
     (paper appendix "Wan2.2 Implementation"; `velocity_fn`, a `samplers.TwoExpert`);
  4. the codec decodes the latents to frames in [-1, 1] (`decode`: a model that diffuses the change from
     the first frame through a linear codec adds the decoded change to the observed first frame).

`rollout(...)` is one pure function of (params, first frame, tracks, visible, context, key); jit it with
the static configuration (`jax.jit(functools.partial(rollout, model, codec, settings))`, or use
`make_rollout`). The command route composes it with `flow.command.make_command_to_flow` in
`hydra0_jax.generate`. The causal model of §2.3 samples chunk by chunk through the KV cache instead
(`SampleSettings(chunk_frames=7)`, `causal/rollout.py`); everything else is shared.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from hydra0_jax.causal import rollout as causal_rollout
from hydra0_jax.diffusion import samplers, schedule
from hydra0_jax.files import is_int
from hydra0_jax.flow.motion import pool_to_latent
from hydra0_jax.flow.tracks import to_normalized
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import world


SAMPLERS = ("unipc", "euler", "renoise")


@dataclasses.dataclass(frozen=True)
class SampleSettings:
  """num_steps / shift / grid: the inference schedule (Wan: 50 steps, shift 5); sampler "unipc" or
  "euler" (the ODE solvers), or "renoise" (a DMD-distilled few-step student, e.g. 4 steps: each step's
  clean estimate noised afresh to the next level, `samplers.renoise`); guidance: classifier-free guidance
  scale on the text (0 or 1: no unconditional pass).
  chunk_frames: None for the bidirectional model (the whole window at once), else the causal model's
  chunk in latent frames (7), sampled chunk by chunk through the KV cache (`causal/rollout.py`) with
  max_frames the attention cap in latent frames, sink chunk included (24; None: the whole window)."""
  num_steps: int = 50
  shift: float = schedule.DEFAULT_SHIFT
  sampler: str = "unipc"
  guidance: float = 0.0
  grid: str = "wan"
  chunk_frames: int | None = None
  max_frames: int | None = 24

  def __post_init__(self):
    if self.sampler not in SAMPLERS:
      raise ValueError(f"SampleSettings.sampler: expected one of {SAMPLERS}, got {self.sampler!r}")
    if not is_int(self.num_steps) or self.num_steps < 1:
      raise ValueError(f"SampleSettings.num_steps: expected an integer >= 1, got {self.num_steps!r}")
    if self.chunk_frames is not None:
      if self.chunk_frames < 1:
        raise ValueError(f"SampleSettings.chunk_frames: expected None or >= 1, got {self.chunk_frames}")
      if self.max_frames is not None and self.max_frames < 2 * self.chunk_frames:
        raise ValueError(f"SampleSettings.max_frames: expected >= 2 * chunk_frames = {2 * self.chunk_frames} "
                         f"(the sink chunk + the chunk being generated), got {self.max_frames}")
      if self.guidance not in (0.0, 1.0):
        raise ValueError(f"SampleSettings.guidance: the causal rollout samples without guidance (0), got "
                         f"{self.guidance}: an unconditional pass would need its own KV cache")


def sample_latents(model: world.WorldModel, settings: SampleSettings, params, first_latent, cond, context, key,
                   *, num_frames: int) -> jax.Array:
  """Latents `[B, K, h, w, C]` (float32) for the clean first latent `[B, h, w, C]` and a `cond` of
  `world.velocity` (K = num_frames latent frames); chunk by chunk when `settings.chunk_frames` is set."""
  if settings.chunk_frames is not None:
    y = causal_rollout.sample_latents(model, settings, params, first_latent, cond, context, key,
                                      num_frames=num_frames)
  else:
    y = _sample_window(model, settings, params, first_latent, cond, context, key, num_frames=num_frames)
  return world.from_model_space(model, y)  # the sampler runs in model space (`WorldModel.target`)


def _sample_window(model: world.WorldModel, settings: SampleSettings, params, first_latent, cond, context, key,
                   *, num_frames: int) -> jax.Array:
  """The bidirectional sampler over the whole window, in model space."""
  first = jnp.asarray(first_latent, jnp.float32)
  b = first.shape[0]
  if settings.sampler == "renoise":  # its fresh noise per step comes from a key of its own
    key, renoise_key = jax.random.split(key)
  noise = jax.random.normal(key, (b, num_frames) + first.shape[1:], jnp.float32)
  fn = velocity_fn(model, settings, params, jnp.asarray(context).astype(model.dit_config.compute_dtype), cond)
  grid = schedule.inference_schedule(settings.num_steps, settings.shift, grid=settings.grid)
  sampler = samplers.unipc if settings.sampler == "unipc" else samplers.euler
  if settings.sampler == "renoise":
    sampler = lambda fn, x, g, **kw: samplers.renoise(fn, x, g, renoise_key, **kw)  # noqa: E731
  if model.pins_first_frame:
    x_T = noise.at[:, 0].set(first)
    frame_mask = jnp.arange(num_frames) >= 1
    return sampler(fn, x_T, grid, per_frame=True, frame_mask=frame_mask)
  return sampler(fn, noise, grid)


def velocity_fn(model: world.WorldModel, settings: SampleSettings, params, context, cond):
  """The sampler's `(x, t) -> v` (guided when `settings.guidance` is not 0 or 1), or for the two-expert model a
  `samplers.TwoExpert` of one such function per expert: `params[name]` under `model.expert_model(name)`, so the
  high-noise expert sees the motion condition and the low-noise one the pristine condition."""

  def one(m, p):
    cond_fn = lambda x, t: world.velocity(m, p, x, t, context, cond)  # noqa: E731
    if settings.guidance in (0.0, 1.0):
      return cond_fn
    uncond = lambda x, t: world.velocity(m, p, x, t, jnp.zeros_like(context), cond)  # noqa: E731
    return samplers.guided(cond_fn, uncond, settings.guidance)

  if not model.two_expert:
    return one(model, params)
  if set(params) != set(model.backbone.experts):
    raise ValueError(f"params: expected one tree per expert {model.backbone.experts}, got {sorted(params)}")
  high, low = model.backbone.experts
  return samplers.TwoExpert(one(model.expert_model(high), params[high]), one(model.expert_model(low), params[low]),
                            float(model.backbone.boundary))


def latent_condition(model: world.WorldModel, first_latent, tracks_px, visible, *, width: int, height: int,
                     actions=None, num_frames: int, pristine=None):
  """The `cond` of `world.velocity` from pixel tracks `[B, T, N, 2]` of a width x height video (or
  per-frame native `actions[B, T, A]`); i2v: the codec's `pristine` latent `[B, K, h, w, C]` (None: the first
  latent then zeros, exact for the linear codecs only)."""
  batch = {} if pristine is None else {"pristine": pristine}
  if model.uses_motion:
    tracks_norm = to_normalized(jnp.asarray(tracks_px, jnp.float32), int(width), int(height))
    pooled = jax.vmap(lambda x, v: pool_to_latent(x, v, model.temporal_stride))(tracks_norm, visible)
    batch["latent_tracks"], batch["latent_visible"] = pooled
  if model.condition == "native_action":
    if actions is None:
      raise ValueError("actions: the native_action condition needs per-frame actions [B, T, action_dim]")
    batch["actions"] = actions
  first = jnp.asarray(first_latent, jnp.float32)
  x0_like = jnp.broadcast_to(first[:, None], (first.shape[0], num_frames) + first.shape[1:])
  return world.conditions(model, x0_like, batch)


def rollout(model: world.WorldModel, codec, settings: SampleSettings, params, first_frame, tracks_px, visible,
            context, key, actions=None):
  """Predicted video `[B, T, H, W, 3]` in [-1, 1] (float32; frame 0 reproduces `first_frame`).

  first_frame: `[B, H, W, 3]` uint8 or float in [-1, 1]; tracks_px `[B, T, N, 2]` pixels of that image
  size with `visible[B, T, N]` (padding rows invisible), T = 1 + 4 (K - 1); context `[B, L, text_dim]`;
  key: a typed key; actions: `[B, T, A]` for the native-action baseline.
  """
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
  pristine = codec_lib.pristine(codec, frame, num_frames) if model.condition == "i2v" else None
  cond = latent_condition(model, first_latent, tracks_px, visible, width=width, height=height, actions=actions,
                          num_frames=num_frames, pristine=pristine)
  latents = sample_latents(model, settings, params, first_latent, cond, context, key, num_frames=num_frames)
  return jnp.clip(decode(model, codec, latents, frame, first_latent), -1.0, 1.0)


def decode(model: world.WorldModel, codec, latents, first_frame, first_latent) -> jax.Array:
  """Video `[B, T, H, W, 3]` of sampled latents. A model that diffuses the change from the first frame
  (`WorldModel.target == "change"`) through a linear codec (`codec.linear`: the DCT and pixel-shuffle
  codecs) decodes that change and adds it to the observed first frame `[B, H, W, 3]` in [-1, 1]: frame 0
  and everything that does not move keep the image's own detail, which the codec's truncation would lose
  (by linearity this equals decode(latents) + first_frame - decode(first_latent)). Otherwise decode(latents).

  With `model.still_detail_tau` > 0 that detail (first_frame - decode(first_latent), what the codec loses of
  it) is kept only where the content stays: in a latent cell whose change from frame 0 has RMS r over the
  channels, with weight 1 - min(r / tau, 1) (upsampled bilinearly; a latent frame's weight holds for its
  video frames). Where the robot moved away, the first frame's edges would otherwise stay behind: no latent
  can remove what the codec cannot represent (docs/results.md, 2026-12-25)."""
  if model.target != "change" or not getattr(codec, "linear", False):
    return codec.decode(latents)
  first_latent = jnp.asarray(first_latent, jnp.float32)
  change = jnp.asarray(latents, jnp.float32) - first_latent[:, None]
  frame = jnp.asarray(first_frame, jnp.float32)
  video = frame[:, None] + codec.decode(change)
  tau = float(model.still_detail_tau)
  if tau <= 0.0:
    return video
  detail = frame - codec.decode(first_latent[:, None])[:, 0]  # [B, H, W, 3]
  moving = jnp.clip(jnp.sqrt(jnp.mean(change ** 2, axis=-1)) / tau, 0.0, 1.0)  # [B, K, h, w]
  moving = jnp.concatenate([moving[:, :1], jnp.repeat(moving[:, 1:], codec.temporal_stride, axis=1)], axis=1)
  batch, frames, height, width = video.shape[:4]
  moving = jax.image.resize(moving, (batch, frames, height, width), "linear")
  return video - moving[..., None] * detail[:, None]


def make_rollout(model: world.WorldModel, codec, settings: SampleSettings = SampleSettings()):
  """`jax.jit` of `rollout` with the static configuration bound: f(params, first_frame, tracks_px,
  visible, context, key, actions=None) -> video. The codec is a pytree argument of the jitted function
  (a VAE's weights are inputs, not constants of the program)."""
  jitted = jax.jit(lambda codec_, *args, **kwargs: rollout(model, codec_, settings, *args, **kwargs))
  return functools.partial(jitted, codec)


def to_uint8(video) -> jax.Array:
  """[-1, 1] floats -> uint8 frames (round to nearest)."""
  return jnp.clip(jnp.round((jnp.asarray(video, jnp.float32) + 1.0) * 127.5), 0, 255).astype(jnp.uint8)
