"""The train state and the jitted train step (paper §2.2 training; architecture.md §1.5 and §4).

The parameters are split once into the *trainable* part (LoRA factors, patch embedding, adapters; or
everything for full fine-tuning) and the *frozen* backbone. The train state holds only what changes:

    state = {"step": int32[], "params": trainable nnx.State, "opt_state": optax state over it,
             "ema": nnx.State of the trainable part or None, "rng": typed key}

and the frozen part is a separate, never-donated argument (one copy, checkpointed once, architecture.md §4).
Gradients are taken w.r.t. the trainable part only, so the frozen backbone costs no gradient memory and
no optimizer state (models/lora.py). The step is a pure function: `train_step(state, frozen, batch) ->
(state, metrics)`; the loop jits it with shardings and donates `state`.

NaN/inf guard: a step whose loss or gradient norm is not finite leaves the state unchanged (params,
optimizer, EMA; the step counter and RNG still advance) and reports `finite = False`; the loop then stops
with the step and the batch's episode ids (train/loop.py).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import world
from hydra0_jax.train import objective as objective_lib


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  """AdamW with linear warm-up then constant or cosine decay, global-norm clipping, optional EMA (its decay
  warmed up as min(ema_decay, (1 + t) / (10 + t)) at step t)."""
  learning_rate: float = 1e-4
  warmup_steps: int = 100
  decay: str = "constant"  # "constant" | "cosine"
  total_steps: int = 10_000  # the cosine's length
  end_factor: float = 0.1  # cosine floor as a fraction of the peak
  b1: float = 0.9
  b2: float = 0.999
  eps: float = 1e-8
  weight_decay: float = 0.0
  clip_norm: float | None = 1.0
  ema_decay: float | None = None

  def __post_init__(self):
    if self.decay not in ("constant", "cosine"):
      raise ValueError(f"OptimConfig.decay: expected 'constant' or 'cosine', got {self.decay!r}")
    if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
      raise ValueError(f"OptimConfig.ema_decay: expected None or a value in (0, 1), got {self.ema_decay!r}")


def learning_rate_schedule(config: OptimConfig) -> optax.Schedule:
  warmup = max(int(config.warmup_steps), 0)
  if config.decay == "constant":
    return optax.join_schedules([optax.linear_schedule(0.0, config.learning_rate, max(warmup, 1)),
                                 optax.constant_schedule(config.learning_rate)], [warmup])
  return optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, max(warmup, 1),
                                            max(config.total_steps, warmup + 1),
                                            end_value=config.learning_rate * config.end_factor)


def make_tx(config: OptimConfig) -> optax.GradientTransformation:
  parts = [] if config.clip_norm is None else [optax.clip_by_global_norm(config.clip_norm)]
  parts.append(optax.adamw(learning_rate_schedule(config), b1=config.b1, b2=config.b2, eps=config.eps,
                           weight_decay=config.weight_decay))
  return optax.chain(*parts)


def split_params(model: world.WorldModel, params: nnx.State) -> tuple[nnx.State, nnx.State]:
  """(trainable, frozen) by the model's filter; raises if nothing is trainable."""
  trainable, frozen = nnx.split_state(params, world.trainable_filter(model), ...)
  if not jax.tree.leaves(trainable):
    raise ValueError(f"trainable: the filter {model.trainable} (+ LoRA) selects no parameter")
  return trainable, frozen


def merge_params(trainable: nnx.State, frozen: nnx.State) -> nnx.State:
  return nnx.merge_state(trainable, frozen)


def init_state(trainable: nnx.State, tx: optax.GradientTransformation, key, *, ema: bool) -> dict:
  """The train state of module docstring at step 0 (traceable: jit it with out_shardings)."""
  return {"step": jnp.zeros((), jnp.int32), "params": trainable, "opt_state": tx.init(trainable),
          "ema": jax.tree.map(jnp.copy, trainable) if ema else None, "rng": key}


def batch_latents(codec, batch: Mapping[str, jax.Array]) -> jax.Array:
  """Clean latents Z_0 `[B, K, h, w, C]`: precomputed `latents`, or `video` uint8 `[B, T, H, W, 3]`
  encoded here, on the device (uint8 crosses the host link: 4x fewer bytes than float latents)."""
  if "latents" in batch:
    return jnp.asarray(batch["latents"], jnp.float32)
  if codec is None or "video" not in batch:
    raise ValueError(f"batch: expected 'latents', or 'video' and a codec, got keys {sorted(batch)}")
  return codec.encode(jnp.asarray(batch["video"], jnp.float32) / 127.5 - 1.0)


def batch_pristine(model: world.WorldModel, codec, batch: Mapping[str, jax.Array], num_frames: int):
  """The I2V pristine latent `[B, K, h, w, C]` of the batch (`codec.pristine` of its first video frame: the
  encoding of [image, zero frames], paper appendix "Wan2.2 Implementation"), its own "pristine", or None (no
  i2v condition, or latents without video: `world.conditions` then takes the first latent and zeros, exact
  for the linear codecs only, so a non-linear codec without the video is an error)."""
  if model.condition != "i2v":
    return None
  if "pristine" in batch:
    return jnp.asarray(batch["pristine"], jnp.float32)
  if codec is not None and "video" in batch:
    frame = jnp.asarray(batch["video"][:, 0], jnp.float32) / 127.5 - 1.0
    return codec_lib.pristine(codec, frame, num_frames)
  if codec is not None and not getattr(codec, "linear", False):
    raise ValueError(f"batch: the i2v condition under the non-linear codec {type(codec).__name__} needs 'video' "
                     f"(its first frame is encoded with zero frames) or 'pristine', got keys {sorted(batch)}")
  return None


def make_init(model: world.WorldModel, tx: optax.GradientTransformation, *, ema: bool, frozen_dtype=None):
  """`init(key, backbone=None) -> (train state, frozen)`: fresh (or pretrained-backbone) parameters split
  by the model's filter, the frozen base optionally stored in `frozen_dtype` (a bf16 base under fp32 LoRA,
  architecture.md §4 "Numerics"). Traceable: `jax.eval_shape` it for the abstract state, jit it with out_shardings."""

  def init(key, backbone=None):
    trainable, frozen = split_params(model, world.init_params(model, key, backbone))
    if frozen_dtype:
      frozen = jax.tree.map(lambda x: x.astype(frozen_dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, frozen)
    return init_state(trainable, tx, key, ema=ema), frozen

  return init


def make_train_step(model: world.WorldModel, objective: objective_lib.Objective, tx: optax.GradientTransformation,
                    config: OptimConfig, *, num_datasets: int = 1, codec=None, loss_terms=None):
  """`train_step(state, frozen, batch) -> (state, metrics)`, pure; jit it in the loop. The batch holds
  `latents`, or uint8 `video` that `codec` encodes inside the step (`batch_latents`). `loss_terms(params,
  batch, key) -> (loss, per)` replaces the flow objective's (the world action model's, train/wam.py); entries
  of `per` other than `loss[B]` and `sigma[B]` (the flow loss and noise level per sample) are reported as
  metrics unchanged.

  metrics (all device arrays): loss, grad_norm, learning_rate, finite (bool), and per-sample `loss_per`
  [B]; `mode_loss_sum` / `mode_count` [4] per flow mode and `dataset_loss_sum` / `dataset_count`
  [num_datasets] so the host can average over log intervals exactly.
  """
  lr_schedule = learning_rate_schedule(config)

  def train_step(state: dict, frozen: nnx.State, batch: Mapping[str, jax.Array]):
    rng, key = jax.random.split(state["rng"])
    latents = batch_latents(codec, batch)
    pristine = batch_pristine(model, codec, batch, latents.shape[1])
    batch = {**{k: v for k, v in batch.items() if k != "video"}, "latents": latents}
    if pristine is not None:
      batch["pristine"] = pristine

    def loss_fn(trainable):
      if loss_terms is not None:
        return loss_terms(merge_params(trainable, frozen), batch, key)
      return objective_lib.loss_terms(model, objective, merge_params(trainable, frozen), batch, key)

    (loss, per), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
    params = optax.apply_updates(state["params"], updates)
    ema = None if state["ema"] is None else ema_update(config.ema_decay, state["step"], state["ema"], params)
    keep = functools.partial(keep_if, finite)
    new_state = {"step": state["step"] + 1, "params": keep(params, state["params"]),
                 "opt_state": keep(opt_state, state["opt_state"]),
                 "ema": None if ema is None else keep(ema, state["ema"]), "rng": rng}
    mode_sum, mode_count = objective_lib.by_group(per["loss"], batch["mode"], len(objective_lib.MODE_NAMES))
    data_sum, data_count = objective_lib.by_group(per["loss"], batch["dataset"], num_datasets)
    metrics = {"loss": loss, "grad_norm": grad_norm, "learning_rate": lr_schedule(state["step"]),
               "finite": finite, "loss_per": per["loss"], "sigma_per": per["sigma"],
               "mode_loss_sum": mode_sum, "mode_count": mode_count, "dataset_loss_sum": data_sum,
               "dataset_count": data_count}
    metrics.update({k: v for k, v in per.items() if k not in ("loss", "sigma")})
    return new_state, metrics

  return train_step


def ema_update(decay: float, step, ema, params):
  """The EMA after one update at step t with the warmed-up decay min(decay, (1 + t) / (10 + t)) (architecture.md §1.5).

  A fixed decay from a copy of the random init leaves decay^t of it in the evaluated weights (5% at step
  3000 for 0.999); the warm-up lets the EMA follow the live weights early and reach the configured decay
  later."""
  t = jnp.asarray(step).astype(jnp.float32)
  d = jnp.minimum(decay, (1.0 + t) / (10.0 + t))
  return jax.tree.map(lambda e, p: (d * e.astype(jnp.float32) + (1 - d) * p.astype(jnp.float32)).astype(e.dtype),
                      ema, params)


def keep_if(finite, new, old):
  """`new` where the step was finite, else `old`, leaf by leaf (the NaN/inf guard)."""
  return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)


def eval_params(state: dict, frozen: nnx.State, *, use_ema: bool = True) -> nnx.State:
  """The full parameters for sampling: EMA weights when kept (and asked for), else the live ones."""
  trainable = state["ema"] if use_ema and state.get("ema") is not None else state["params"]
  return merge_params(trainable, frozen)
