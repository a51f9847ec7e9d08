"""The world action model stage (paper §2.4 "Inverse mode: world action model", Eq. world_action_objective;
architecture.md §1.8): `--config.stage=wam`, configs/small_wam.py.

Starting from the causal model (`init_from`), the world model is conditioned on *object* flow only (no
gripper / embodiment flow: `object_only`), and two readout heads (models/action_heads.py) read the final DiT
token embeddings of the clean latents and predict, per latent frame, the robot's actions and states of the
video frames it encodes. Trained: rank-32 LoRA on the self-attention q, k, v, o, the motion input projection
(the side-input adapter's patch projection; `model.trainable`) and the heads; everything else stays frozen.

    L_WAM = L_flow + head_weight (L_act + L_state + vel_weight L_vel),   head_weight = vel_weight = 0.1

- L_flow: the stage's flow-matching loss (train/objective.py; teacher-forced for the causal model, whose
  clean stream then provides the heads' features in the same forward: the rollout's recache view);
- L_act, L_state: masked Huber (`masked_huber`) of the predictions against the per-dimension normalised
  targets (data/targets.py; the statistics are frozen in the heads' state);
- L_vel: masked L1 between the first differences of predicted and target normalised actions, over
  consecutive pairs of valid action slots only (`masked_diff_l1`).

The masked means run over every valid (sample, frame, dimension) entry of the batch. `start_from` builds the
stage's first state from the source run (its EMA when `init_from_ema`), any LoRA it had merged into the base,
fresh rank-32 LoRA and heads, and the target statistics of the training windows' episodes; `predict` is the
inverse model at deployment: de-normalised actions and states per video frame from clean (or generated)
latents and the object-flow condition, without decoding pixels.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.flow import motion as motion_lib
from hydra0_jax.models import action_heads, lora, masks, world
from hydra0_jax.train import objective as objective_lib
from hydra0_jax.train import step as step_lib

METRICS = ("flow_loss", "act_loss", "state_loss", "vel_loss")


@dataclasses.dataclass(frozen=True)
class WAMConfig:
  """head_weight: lambda_h; vel_weight: lambda_v (both 0.1, paper §2.4); huber_delta: the Huber threshold in
  normalised units; object_only: condition on object tracks alone."""
  head_weight: float = 0.1
  vel_weight: float = 0.1
  huber_delta: float = 1.0
  object_only: bool = True

  def __post_init__(self):
    for name in ("head_weight", "vel_weight", "huber_delta"):
      value = getattr(self, name)
      if not np.isfinite(value) or value < 0 or (name == "huber_delta" and value == 0):
        raise ValueError(f"WAMConfig.{name}: expected a finite value {'> 0' if name == 'huber_delta' else '>= 0'}, "
                         f"got {value!r}")


# ------------------------------------------------------------------------------------------------ losses


def masked_huber(pred, target, mask, delta: float = 1.0) -> jax.Array:
  """Mean Huber loss (0.5 e^2 for |e| <= delta, else delta (|e| - delta / 2)) over the True entries of
  `mask` (0 when there are none)."""
  err = jnp.asarray(pred, jnp.float32) - jnp.asarray(target, jnp.float32)
  a = jnp.abs(err)
  huber = jnp.where(a <= delta, 0.5 * jnp.square(err), delta * (a - 0.5 * delta))
  mask = jnp.asarray(mask, jnp.float32)
  return jnp.sum(huber * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def masked_diff_l1(pred, target, mask) -> jax.Array:
  """Mean |(pred[t+1] - pred[t]) - (target[t+1] - target[t])| over the time axis (-2) of `[..., T, D]`
  arrays, for the pairs whose two entries are both valid in `mask` (0 when there are none)."""
  pred, target = jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32)
  mask = jnp.asarray(mask, bool)
  pairs = (mask[..., 1:, :] & mask[..., :-1, :]).astype(jnp.float32)
  diff = jnp.abs(jnp.diff(pred, axis=-2) - jnp.diff(target, axis=-2))
  return jnp.sum(diff * pairs) / jnp.maximum(jnp.sum(pairs), 1.0)


# ------------------------------------------------------------------------------------------------ condition


def object_only(batch: Mapping[str, jax.Array]) -> dict:
  """The batch with `latent_visible` restricted to object tracks (`category` == OBJECT): the world action
  model's condition (§2.4, desired object flow without gripper flow)."""
  if "category" not in batch:
    raise ValueError(f"batch: the object-only condition needs 'category' [B, N], got keys {sorted(batch)}")
  return {**batch, "latent_visible": motion_lib.only_category(batch["latent_visible"], batch["category"])}


# ------------------------------------------------------------------------------------------------ objective


def head_predictions(model: world.WorldModel, params: nnx.State, features) -> tuple[jax.Array, jax.Array]:
  """(actions `[B, T, A]`, states `[B, T, S]`) per video frame, normalised units, from the final token features."""
  _, heads = action_heads.split_heads(params)
  if model.heads is None or heads is None:
    raise ValueError("model.heads: the world action model needs a WorldModel with heads and their parameters "
                     "(stage 'wam'), got none")
  actions, states = action_heads.apply(model.heads, heads, features)
  return action_heads.to_frames(actions), action_heads.to_frames(states)


def head_losses(model: world.WorldModel, wam: WAMConfig, params: nnx.State, features,
                batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """{"act_loss", "state_loss", "vel_loss"} of the heads on `features` against the batch's targets."""
  actions, states = head_predictions(model, params, features)
  stats = action_heads.statistics(action_heads.split_heads(params)[1])
  for name, pred in (("target_actions", actions), ("target_states", states)):
    if name not in batch or tuple(np.shape(batch[name])) != tuple(pred.shape):
      got = tuple(np.shape(batch[name])) if name in batch else None
      raise ValueError(f"batch.{name}: expected {tuple(pred.shape)} (per video frame, padded width), got {got}")
  target_a = action_heads.normalise(stats, "action", batch["target_actions"])
  target_s = action_heads.normalise(stats, "state", batch["target_states"])
  mask_a, mask_s = batch["target_action_mask"], batch["target_state_mask"]
  return {"act_loss": masked_huber(actions, target_a, mask_a, wam.huber_delta),
          "state_loss": masked_huber(states, target_s, mask_s, wam.huber_delta),
          "vel_loss": masked_diff_l1(actions, target_a, mask_a)}


def loss_terms(model: world.WorldModel, objective: objective_lib.Objective, wam: WAMConfig, params, batch, key):
  """(L_WAM, per-sample flow metrics + the four loss terms) of one batch (module docstring)."""
  if wam.object_only:
    batch = object_only(batch)
  flow, aux = objective_lib.loss_terms(model, objective, params, batch, key, features=True)
  features = aux.pop("features")
  heads = head_losses(model, wam, params, features, batch)
  total = flow + wam.head_weight * (heads["act_loss"] + heads["state_loss"] + wam.vel_weight * heads["vel_loss"])
  return total, {**aux, "flow_loss": flow, **heads}


def make_train_step(model: world.WorldModel, objective: objective_lib.Objective, wam: WAMConfig, tx, optim, *,
                    num_datasets: int = 1, codec=None):
  """`train_step(state, frozen, batch) -> (state, metrics)`: train/step.py's step on L_WAM; metrics add
  flow_loss, act_loss, state_loss and vel_loss (loss is L_WAM)."""
  return step_lib.make_train_step(model, objective, tx, optim, num_datasets=num_datasets, codec=codec,
                                  loss_terms=lambda p, b, k: loss_terms(model, objective, wam, p, b, k))


# ------------------------------------------------------------------------------------------------ inference


def predict(model: world.WorldModel, params: nnx.State, latents, context, batch: Mapping[str, jax.Array], *,
            chunk_frames: int | None = None, max_frames: int | None = None, object_only_condition: bool = True
            ) -> dict[str, jax.Array]:
  """The inverse model (paper §2.4, deployment): {"actions" `[B, T, A]`, "states" `[B, T, S]`} per video frame,
  de-normalised (the padded dimensions beyond an embodiment's width are meaningless), from clean latents
  `[B, K, h, w, C]` (a recorded window's, or a generated rollout's) and the batch's flow condition
  (`latent_tracks`, `latent_visible`, `category`; restricted to object tracks unless told otherwise).

  The heads read the final token embeddings of the latents at t = 0; a causal model (chunk_frames) sees them
  under the block-causal mask capped at max_frames, its rollout's recache view (= the teacher-forced clean
  stream the heads were trained on). Traceable: jit it with the model static."""
  latents = jnp.asarray(latents, jnp.float32)
  if object_only_condition:
    batch = object_only(batch)
  cond = world.conditions(model, latents, batch)
  x0 = world.to_model_space(model, latents)
  kwargs = {}
  if chunk_frames:
    _, k, h, w, _ = x0.shape
    _, ph, pw = model.dit_config.patch
    kwargs["mask"] = masks.BlockCausalMask(frames=k, tokens_per_frame=(h // ph) * (w // pw),
                                           chunk_frames=int(chunk_frames), max_frames=max_frames or None)
  features = world.final_features(model, params, x0, jnp.asarray(context).astype(model.dit_config.compute_dtype),
                                  cond, **kwargs)
  actions, states = head_predictions(model, params, features)
  stats = action_heads.statistics(action_heads.split_heads(params)[1])
  return {"actions": action_heads.denormalise(stats, "action", actions),
          "states": action_heads.denormalise(stats, "state", states)}


# ------------------------------------------------------------------------------------------------ the start


def transfer(source: nnx.State, target: nnx.State, *, where: str) -> nnx.State:
  """`target` (a fresh WAM model's full parameters) with every entry the source run also has taken from it
  (cast to the target's dtype); the source's LoRA is merged into its base first. Only LoRA entries and the
  heads may be missing from the source; anything else missing or extra, or a shape that differs, raises."""
  src = {p: v.get_value() for p, v in nnx.to_flat_state(lora.strip_lora(source))}
  out, used = [], set()
  for path, leaf in nnx.to_flat_state(target):
    value = leaf.get_value()
    name = ".".join(map(str, path))
    if path in src:
      if tuple(np.shape(src[path])) != tuple(value.shape):
        raise ValueError(f"{where}: parameter {name!r} shape: expected {tuple(value.shape)} (this model's), got "
                         f"{tuple(np.shape(src[path]))}")
      value = jnp.asarray(src[path]).astype(value.dtype)
      used.add(path)
    elif "lora" not in path and path[0] != action_heads.HEADS_KEY:
      raise ValueError(f"{where}: parameter {name!r}: expected in the source run (only LoRA and the heads start "
                       f"fresh), got none there: init_from must be the same backbone and condition")
    out.append((path, leaf.replace(value=value)))
  extra = sorted(".".join(map(str, p)) for p in set(src) - used)
  if extra:
    raise ValueError(f"{where}: parameters: expected none beyond this model's, got {extra[:5]} ({len(extra)})")
  return nnx.from_flat_state(out)


def training_episodes(c) -> list[tuple[str, str]]:
  """(root, episode_id) of every episode with a training window the run reads (the statistics' population)."""
  from hydra0_jax.data import pipeline  # noqa: PLC0415
  from hydra0_jax.train import data as data_lib  # noqa: PLC0415

  seen = {}
  for spec in data_lib.specs(c, "train"):
    for _, record in pipeline.load_records(spec):
      seen[(spec.root, record["episode_id"])] = None
  return list(seen)


def start_from(job, plan, key) -> tuple[dict, nnx.State]:
  """(step-0 train state, frozen) of the WAM stage from `init_from` (resume.resume_plan's "init" plan:
  another run's checkpoint directory or a shipped weights folder), straight into the job's shardings
  (`loop._abstract` sets them). The source is loaded with train/inference.py's `load_run` on this host."""
  from hydra0_jax import checkpoint  # noqa: PLC0415
  from hydra0_jax.data import targets  # noqa: PLC0415
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415
  from hydra0_jax.train import inference  # noqa: PLC0415 (inference imports the loop, which imports this lazily)

  c = job.config
  weights = checkpoint.is_weights_dir(plan.path)
  run = plan.path if weights else os.path.dirname(plan.path)
  source = inference.load_run(run, step=None if weights else plan.step,
                              use_ema=weights or bool(c.init_from_ema))
  full = transfer(source.params, world.init_params(job.model, key), where=f"init_from {run}")
  stats = targets.target_statistics(training_episodes(c), config_lib.robot_targets(c))
  base, heads = action_heads.split_heads(full)
  full = nnx.State({**base, action_heads.HEADS_KEY: action_heads.with_statistics(heads, stats)})
  # Through the host: the source sits on load_run's mesh, the fresh parts on one device; the jit below places all.
  trainable, frozen = jax.device_get(step_lib.split_params(job.model, full))
  ema, frozen_dtype = job.optim.ema_decay is not None, c.model.frozen_dtype or None

  def init(trainable, frozen, key):
    if frozen_dtype:  # as step.make_init stores the frozen base
      frozen = jax.tree.map(lambda x: x.astype(frozen_dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, frozen)
    return step_lib.init_state(trainable, job.tx, key, ema=ema), frozen

  return jax.jit(init, out_shardings=(job.state_shardings, job.frozen_shardings))(trainable, frozen, key)
