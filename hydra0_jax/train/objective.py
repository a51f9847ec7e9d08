"""The flow-matching objective of the action-flow world model (paper §2.2, Eq. flow_matching_objective).

    L = E_{t, eps} || v_theta(Z_t, t, c, C_motion) - (eps - Z_0) ||^2,   Z_t = (1 - sigma_t) Z_0 + sigma_t eps

over the latent frames the model predicts. Z is the model's diffused variable (`world.to_model_space`: the
latents, or their change from the first latent frame for from-scratch recipes), and v_theta may come from a
network that predicts the clean sample (`WorldModel.prediction`); the loss is the same v-loss either way
(or, with `loss_space = "sample"`, its sigma^2-weighted form). The motion condition of each sample was drawn
by the data pipeline with the four modes none / embodiment / object / all (architecture.md §1.2), and the
splat is computed here from the *clean* first latent frame (appendix "Motion-Feature Aggregation"), so it is
identical at training and sampling time. The native-action baseline replaces it with pooled relative end-effector
actions (`models/world.py`).

Noise levels: `sample_sigmas` (diffusion/schedule.py) per sample, or per chunk of latent frames for the
block-causal stages (`chunk_frames`); with a pinned first frame (every condition but i2v) latent frame 0
gets sigma = 0 and t = 0 and is left out of the loss. With `teacher_forcing` the causal model of §2.3
is trained: the clean latents ride along as a second stream that the noisy chunks attend to causally
(`causal/teacher_forcing.py`). Metrics come per sample, so the loop can report the
loss per flow mode and per dataset without host work in the step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from hydra0_jax.causal import teacher_forcing
from hydra0_jax.diffusion import schedule
from hydra0_jax.models import world

MODE_NAMES = ("none", "embodiment", "object", "all")  # flow/sampling.py's mode ids 0..3


@dataclasses.dataclass(frozen=True)
class Objective:
  """timestep_method / shift / logit_mean / logit_std: the training noise distribution (`sample_sigmas`;
  default Wan's: uniform on the shift-5 grid). chunk_frames: one sigma per chunk of latent frames (None:
  per sample). text_dropout: probability of an empty caption (classifier-free guidance training).
  t_range: (t_lo, t_hi) truncation of the timesteps, e.g. (900, 1000) for A14B's high-noise expert.
  teacher_forcing: train the causal model (§2.3): the [clean ; noisy] two-stream forward under the
  teacher-forcing mask (`causal/teacher_forcing.py`), one noise level per chunk of chunk_frames (7), the
  attention capped to max_frames latent frames (24; 0 / None: no cap) as in the KV-cache rollout.
  loss_space: "velocity" (the paper's v-loss) or "sample" (the same error weighted by sigma^2: the squared
  error of the implied clean sample, every noise level alike)."""
  timestep_method: str = "shifted"
  shift: float = schedule.DEFAULT_SHIFT
  logit_mean: float = 0.0
  logit_std: float = 1.0
  chunk_frames: int | None = None
  text_dropout: float = 0.0
  t_range: tuple[float, float] | None = None
  teacher_forcing: bool = False
  max_frames: int | None = 24
  loss_space: str = "velocity"  # "velocity": || v - (eps - Z_0) ||^2 (Wan); "sample": sigma^2 times it

  def __post_init__(self):
    if self.loss_space not in ("velocity", "sample"):
      raise ValueError(f"Objective.loss_space: expected 'velocity' or 'sample', got {self.loss_space!r}")
    if self.timestep_method not in schedule.METHODS:
      raise ValueError(f"Objective.timestep_method: expected one of {schedule.METHODS}, got "
                       f"{self.timestep_method!r}")
    if not 0.0 <= float(self.text_dropout) < 1.0:
      raise ValueError(f"Objective.text_dropout: expected a probability in [0, 1), got {self.text_dropout!r}")
    if self.teacher_forcing and not self.chunk_frames:
      raise ValueError("Objective.chunk_frames: teacher forcing needs the chunk in latent frames (7), got "
                       f"{self.chunk_frames!r}")
    if self.teacher_forcing and self.max_frames and self.max_frames < 2 * self.chunk_frames:
      raise ValueError(f"Objective.max_frames: expected >= 2 * chunk_frames = {2 * self.chunk_frames} or None, "
                       f"got {self.max_frames}")


def training_sigmas(objective: Objective, key, batch_size: int, num_frames: int) -> jax.Array:
  """sigma `[B, K]`: per sample (repeated over frames) or per chunk of `chunk_frames` latent frames."""
  kw = dict(method=objective.timestep_method, shift=objective.shift, mean=objective.logit_mean,
            std=objective.logit_std, t_range=objective.t_range)
  if objective.chunk_frames is None:
    sigma = schedule.sample_sigmas(key, batch_size, **kw)
    return jnp.broadcast_to(sigma[:, None], (batch_size, num_frames))
  return schedule.sample_sigmas(key, batch_size, num_frames=num_frames, chunk_size=objective.chunk_frames, **kw)


def loss_terms(model: world.WorldModel, objective: Objective, params, batch: Mapping[str, jax.Array], key, *,
               cond: Mapping[str, jax.Array] | None = None, features: bool = False):
  """(mean loss, per-sample metrics) of one batch.

  batch: `latents[B, K, h, w, C]` (clean Z_0), `context[B, L, D]`, and what the condition needs
  (`latent_tracks`, `latent_visible`; or `actions`). cond: the `world.velocity` condition, when not the
  one of these latents (the DMD critic trains on generated latents under the data's condition).
  Per-sample metrics: `loss[B]`, `sigma[B]` (of the first predicted frame). With `features`, also
  "features" `[B, K, h', w', D]`: the final token embeddings of the clean latents (the world action model's
  input, §2.4): the clean stream's under teacher forcing (no extra forward), else a forward at t = 0.
  """
  latents = jnp.asarray(batch["latents"], jnp.float32)
  x0 = world.to_model_space(model, latents)  # what is diffused (the latents, or their change from frame 0)
  b, k = x0.shape[:2]
  k_sigma, k_eps, k_text = jax.random.split(key, 3)
  sigma = training_sigmas(objective, k_sigma, b, k)
  if model.pins_first_frame:
    sigma = sigma.at[:, 0].set(0.0)
  eps = jax.random.normal(k_eps, x0.shape, jnp.float32)
  noisy = schedule.add_noise(x0, eps, sigma)
  context = jnp.asarray(batch["context"])
  if objective.text_dropout > 0:
    keep = jax.random.bernoulli(k_text, 1.0 - objective.text_dropout, (b,))
    context = jnp.where(keep[:, None, None], context, jnp.zeros_like(context))
  if cond is None:
    cond = world.conditions(model, latents, batch)
  dtype = model.dit_config.compute_dtype
  t = schedule.sigma_to_t(sigma)
  clean_features = None
  if objective.teacher_forcing:
    v = teacher_forcing.velocity(model, params, x0, noisy, t, context.astype(dtype), cond,
                                 chunk_frames=objective.chunk_frames, max_frames=objective.max_frames or None,
                                 features=features)
    if features:
      v, clean_features = v
  else:
    v = world.velocity(model, params, noisy, t, context.astype(dtype), cond)
    if features:
      clean_features = world.final_features(model, params, x0, context.astype(dtype), cond)

  predicted = jnp.arange(k) >= (1 if model.pins_first_frame else 0)  # [K]: the pinned first frame is context
  weights = None
  if objective.loss_space == "sample":
    # sigma^2 || v - v* ||^2 = || Z_0-hat - Z_0 ||^2 for a sample-predicting network (the x-loss: every noise
    # level weighted alike instead of 1 / sigma^2), sigma floored as in the velocity it implies.
    weights = jnp.square(jnp.maximum(sigma, model.min_sigma))  # [B, K]
  per_sample = schedule.flow_matching_loss(v, x0, eps, weights=weights, mask=jnp.broadcast_to(predicted, (b, k)),
                                           per_sample=True)
  first = 1 if model.pins_first_frame else 0
  aux = {"loss": per_sample, "sigma": sigma[:, first]}
  if features:
    aux["features"] = clean_features
  return jnp.mean(per_sample), aux


def by_group(values, groups, num_groups: int):
  """(sum, count) of `values[B]` per integer group id in [0, num_groups) (e.g. the flow mode), traceable."""
  onehot = jax.nn.one_hot(groups, num_groups, dtype=jnp.float32)
  return jnp.einsum("b,bg->g", values, onehot), jnp.sum(onehot, axis=0)
