"""Few-step causal student by self-forcing DMD2 (paper §2.3 "Few-step distillation" and appendix "Few-Step
Distillation Details"; architecture.md §1.7; docs/architecture.md "Few-step distillation").

Three networks, all causal (the teacher-forcing forward of `causal/teacher_forcing.py`, so no score is
taken under an attention pattern the models were not trained with):

  student G   initialised from the causal checkpoint; samples each chunk with `num_steps` (4) re-noising
              steps through its KV cache (`samplers.renoise`, `causal/rollout.py`)
  real score  the frozen causal teacher (state["real"])
  fake score  the online critic (state["critic"]), initialised from the teacher, trained on G's samples

One iteration of `make_distill_step` (one batch: first frame, motion condition, text):

  1. every `critic_updates`-th iteration (5: DMD2's two time-scale rule) after the first `critic_warmup`
     (critic-only) iterations, the generator update:
     self-forcing rollout y = G(noise) chunk by chunk through the KV cache, each chunk stopping at the
     clean estimate of a random denoising step s (one s per rollout; steps before s and the recache run on
     gradient-stopped parameters: no gradient crosses the cache into earlier chunks);
     score noise: per chunk a sigma from the shift-5 distribution truncated to t in [20, 980], y_t =
     (1 - sigma) y + sigma eps, and the two clean estimates x_real = y_t - sigma v_real(y_t),
     x_fake = y_t - sigma v_fake(y_t), both under teacher forcing with clean stream y and the same
     absolute-offset condition slices (the window's condition, as in training);
     DMD direction g = (x_fake - x_real) / mean|y - x_real|, the mean per sample and chunk (the
     per-chunk normaliser of LongLive-2.0), zero on the pinned first frame;
     loss 0.5 mean (y - sg(y - g))^2, whose gradient at y is g / n: the KL gradient of DMD (eq. 7 of
     Yin et al. 2024) pushed through G's VJP;
  2. every iteration, the critic update: a fresh no-gradient rollout by the (updated) student, and the
     flow-matching loss of the critic on it (`objective.loss_terms` with the generated latents as data,
     the teacher's teacher-forcing objective, t in [20, 980]).

Guidance is 0 on both score branches (the appendix: neither evaluates an unconditional model). The two
optimizer states are separate (state["opt_state"] for the student, state["critic"]["opt_state"]), both in
the one train state the checkpointer saves, so a killed distillation resumes exactly. The student's
parameters sit at state["params"] / state["ema"], where the trainer's evaluation and `generate` look.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from hydra0_jax.causal import rollout as causal_rollout
from hydra0_jax.causal import teacher_forcing
from hydra0_jax.diffusion import schedule
from hydra0_jax.files import is_int
from hydra0_jax.models import world
from hydra0_jax.train import objective as objective_lib
from hydra0_jax.train import step as step_lib

EXIT_STEPS = ("random", "last")


@dataclasses.dataclass(frozen=True)
class DMDConfig:
  """critic_updates: critic updates per generator update (5). score_t_range: the timesteps of the score
  noise and of the critic's loss (DMD2: [0.02, 0.98] of 1000). exit_step: "random" (self-forcing: a uniform
  denoising step per rollout) or "last" (always the full 4-step sample). critic_warmup: iterations at the
  start that update the critic alone, so that the fake score has learnt the student's samples before the
  first distribution-matching direction is taken (0: none; the critic starts as the teacher, whose view of
  the student's few-step samples is the real score's, and their difference is then noise)."""
  critic_updates: int = 5
  score_t_range: tuple[float, float] = (20.0, 980.0)
  exit_step: str = "random"
  critic_warmup: int = 0

  def __post_init__(self):
    if not is_int(self.critic_updates) or self.critic_updates < 1:
      raise ValueError(f"DMDConfig.critic_updates: expected an integer >= 1, got {self.critic_updates!r}")
    if not is_int(self.critic_warmup) or self.critic_warmup < 0:
      raise ValueError(f"DMDConfig.critic_warmup: expected an integer >= 0, got {self.critic_warmup!r}")
    if self.exit_step not in EXIT_STEPS:
      raise ValueError(f"DMDConfig.exit_step: expected one of {EXIT_STEPS}, got {self.exit_step!r}")
    lo, hi = (float(v) for v in self.score_t_range)
    if not 0.0 <= lo < hi <= schedule.NUM_TRAIN_TIMESTEPS:
      raise ValueError(f"DMDConfig.score_t_range: expected 0 <= lo < hi <= 1000, got {self.score_t_range!r}")
    object.__setattr__(self, "score_t_range", (lo, hi))


def check_stage(objective: objective_lib.Objective, settings) -> None:
  """Distillation runs on the causal model: its teacher-forcing objective and a re-noising chunk sampler."""
  if not objective.teacher_forcing:
    raise ValueError("objective.teacher_forcing: the DMD stage distils the causal model (paper §2.3): expected "
                     "the causal run's teacher-forcing objective (True), got False")
  if settings.sampler != "renoise" or settings.chunk_frames != objective.chunk_frames:
    raise ValueError(f"settings: expected the student's 'renoise' sampler with chunk_frames = "
                     f"{objective.chunk_frames}, got sampler {settings.sampler!r}, chunk_frames "
                     f"{settings.chunk_frames}")


def score_objective(objective: objective_lib.Objective, dmd: DMDConfig) -> objective_lib.Objective:
  """The teacher's objective with the score timesteps truncated (no text dropout: guidance is 0)."""
  return dataclasses.replace(objective, t_range=dmd.score_t_range, text_dropout=0.0)


def init_state(student: nnx.State, student_tx: optax.GradientTransformation,
               critic_tx: optax.GradientTransformation, key, *, ema: bool) -> dict:
  """Step 0 of a distillation from the causal model's trainable parameters `student` (its EMA): the
  student, the critic and the frozen real score all start as copies of them (traceable: jit it with
  out_shardings)."""
  copy = lambda tree: jax.tree.map(jnp.copy, tree)  # noqa: E731
  critic = copy(student)
  return {"step": jnp.zeros((), jnp.int32), "params": student, "opt_state": student_tx.init(student),
          "ema": copy(student) if ema else None, "rng": key,
          "critic": {"params": critic, "opt_state": critic_tx.init(critic)}, "real": copy(student)}


def student_rollout(model: world.WorldModel, settings, params, latents, cond, context, key, exit_step=None):
  """The student's latents `[B, K, h, w, C]` in model space from the clean first latent frame of `latents`
  (the self-forcing rollout when `exit_step` is given; `causal/rollout.py`)."""
  return causal_rollout.sample_latents(model, settings, params, latents[:, 0], cond, context, key,
                                       num_frames=latents.shape[1], exit_step=exit_step)


def predicted_frames(model: world.WorldModel, num_frames: int) -> jax.Array:
  """`[K]` bool: the frames a loss sees (all but a pinned first frame)."""
  return jnp.arange(num_frames) >= (1 if model.pins_first_frame else 0)


def score_noise(model: world.WorldModel, objective: objective_lib.Objective, key, shape) -> tuple[jax.Array, jax.Array]:
  """(sigma `[B, K]`, eps `[B, K, h, w, C]`) of the score branches: one sigma per chunk from the score
  objective (the shift-5 distribution truncated to `score_t_range`), 0 on a pinned first frame."""
  b, k = shape[:2]
  k_sigma, k_eps = jax.random.split(key)
  sigma = objective_lib.training_sigmas(objective, k_sigma, b, k)
  sigma = jnp.where(predicted_frames(model, k)[None], sigma, 0.0)
  return sigma, jax.random.normal(k_eps, shape, jnp.float32)


def dmd_direction(model: world.WorldModel, objective: objective_lib.Objective, real_params, fake_params, y, cond,
                  context, sigma, eps):
  """(g, aux): the normalised DMD direction `g[B, K, h, w, C]` at the student's sample `y` (model space,
  gradient-stopped by the caller) for the score noise (sigma, eps) of `score_noise`, module docstring step 1.
  aux: per-sample `sigma[B]` (first predicted frame), the normaliser's mean and the mean |g|."""
  y = jnp.asarray(y, jnp.float32)
  b, k = y.shape[:2]
  predicted = predicted_frames(model, k)
  noisy = schedule.add_noise(y, eps, sigma)
  t = schedule.sigma_to_t(sigma)
  ctx = jnp.asarray(context).astype(model.dit_config.compute_dtype)
  s = sigma[:, :, None, None, None]

  def clean_estimate(params):
    v = teacher_forcing.velocity(model, params, y, noisy, t, ctx, cond, chunk_frames=objective.chunk_frames,
                                 max_frames=objective.max_frames or None)
    return noisy - s * v.astype(jnp.float32)

  x_real, x_fake = clean_estimate(real_params), clean_estimate(fake_params)
  frame_mask = predicted[None, :, None, None, None].astype(jnp.float32)
  # Per sample and chunk: mean |y - x_real| over the chunk's predicted elements (LongLive-2.0's normaliser).
  cf = objective.chunk_frames
  per_frame_abs = jnp.sum(jnp.abs(y - x_real) * frame_mask, axis=(2, 3, 4))  # [B, K]
  elements = jnp.float32(y.shape[2] * y.shape[3] * y.shape[4])
  chunk_abs = per_frame_abs.reshape(b, k // cf, cf).sum(-1)
  chunk_count = predicted.reshape(k // cf, cf).sum(-1).astype(jnp.float32) * elements
  normaliser = chunk_abs / jnp.maximum(chunk_count, 1.0)  # [B, chunks]
  norm_frames = jnp.repeat(normaliser, cf, axis=1)[:, :, None, None, None]
  g = (x_fake - x_real) / jnp.maximum(norm_frames, 1e-8) * frame_mask
  first = 1 if model.pins_first_frame else 0
  aux = {"sigma": sigma[:, first], "normaliser": jnp.mean(normaliser), "direction_abs": jnp.sum(jnp.abs(g)) /
         (b * jnp.sum(predicted) * elements)}
  return g, aux


def dmd_loss(model: world.WorldModel, y, g):
  """0.5 mean over predicted elements of (y - sg(y - g))^2: its gradient at y is g / n (module docstring)."""
  predicted = predicted_frames(model, y.shape[1])[None, :, None, None, None].astype(jnp.float32)
  count = y.shape[0] * jnp.sum(predicted) * y.shape[2] * y.shape[3] * y.shape[4]
  target = jax.lax.stop_gradient(y - g)
  return 0.5 * jnp.sum(jnp.square(y - target) * predicted) / count


def generator_loss(model: world.WorldModel, objective: objective_lib.Objective, settings, student, real, fake,
                   latents, cond, context, key, exit_step, noise):
  """(DMD loss, aux) of the student's full parameters `student`: its self-forcing rollout from the first
  latent frame of `latents` (exit step `exit_step`, rollout noise from `key`), scored by the real and fake
  score parameters under the score noise `noise` = (sigma, eps)."""
  y = student_rollout(model, settings, student, latents, cond, context, key, exit_step)
  g, aux = dmd_direction(model, objective, real, fake, jax.lax.stop_gradient(y), cond, context, *noise)
  return dmd_loss(model, y, jax.lax.stop_gradient(g)), aux


def _exit(dmd: DMDConfig, settings, key):
  if dmd.exit_step == "last":
    return settings.num_steps - 1
  return jax.random.randint(key, (), 0, settings.num_steps, jnp.int32)


def generator_schedule(step, ratio: int, warmup: int = 0):
  """(whether iteration `step` makes a generator update, the generator updates made before it): after
  `warmup` critic-only iterations, iterations warmup, warmup + ratio, warmup + 2 ratio, ... update the student
  (works on ints and traced int32)."""
  after = step - warmup
  return (after >= 0) & (after % ratio == 0), jnp.maximum(after, 0) // ratio


def make_distill_step(model: world.WorldModel, objective: objective_lib.Objective, settings, dmd: DMDConfig,
                      student_tx: optax.GradientTransformation, critic_tx: optax.GradientTransformation,
                      optim: step_lib.OptimConfig, *, num_datasets: int = 1, codec=None):
  """`distill_step(state, frozen, batch) -> (state, metrics)`, pure (module docstring); jit it in the loop.

  settings: the student's `rollout.SampleSettings` (sampler "renoise", the causal chunk and cap).
  metrics: the trainer's keys for the critic's loss (loss, grad_norm, finite, per-sample and per-mode /
  dataset sums), `learning_rate` of the student, and for the generator update `generator_updates` (1 on
  iterations that made one, else 0), `dmd_loss`, `generator_grad_norm`, `dmd_direction` (mean |g|) and
  `dmd_normaliser`, zero when no update was made.
  """
  check_stage(objective, settings)
  scores = score_objective(objective, dmd)
  lr_schedule = step_lib.learning_rate_schedule(optim)
  ratio, warmup = int(dmd.critic_updates), int(dmd.critic_warmup)

  def distill_step(state: dict, frozen: nnx.State, batch: Mapping[str, jax.Array]):
    rng, k_gen, k_critic = jax.random.split(state["rng"], 3)
    latents = step_lib.batch_latents(codec, batch)
    pristine = step_lib.batch_pristine(model, codec, batch, latents.shape[1])
    batch = {**{k: v for k, v in batch.items() if k != "video"}, "latents": latents}
    cond = world.conditions(model, latents, {**batch, "pristine": pristine})
    context = jnp.asarray(batch["context"])
    real = step_lib.merge_params(state["real"], frozen)
    updating, student_updates = generator_schedule(state["step"], ratio, warmup)

    def generator_update(_):
      k_roll, k_exit, k_score = jax.random.split(k_gen, 3)
      exit_step = _exit(dmd, settings, k_exit)
      fake = step_lib.merge_params(jax.lax.stop_gradient(state["critic"]["params"]), frozen)

      noise = score_noise(model, scores, k_score, latents.shape)

      def loss_fn(student):
        return generator_loss(model, scores, settings, step_lib.merge_params(student, frozen), real, fake, latents,
                              cond, context, k_roll, exit_step, noise)

      (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
      grad_norm = optax.tree.norm(grads)
      updates, opt_state = student_tx.update(grads, state["opt_state"], state["params"])
      params = optax.apply_updates(state["params"], updates)
      ema = None if state["ema"] is None else step_lib.ema_update(optim.ema_decay, student_updates, state["ema"],
                                                                    params)
      finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
      return (params, opt_state, ema), {"generator_updates": jnp.float32(1.0), "dmd_loss": loss,
                                        "generator_grad_norm": grad_norm, "dmd_direction": aux["direction_abs"],
                                        "dmd_normaliser": aux["normaliser"], "generator_finite": finite}

    def no_update(_):
      zero = jnp.float32(0.0)
      return (state["params"], state["opt_state"], state["ema"]), {
          "generator_updates": zero, "dmd_loss": zero, "generator_grad_norm": zero, "dmd_direction": zero,
          "dmd_normaliser": zero, "generator_finite": jnp.bool_(True)}

    (params, opt_state, ema), gen = jax.lax.cond(updating, generator_update, no_update, None)

    # The critic on a fresh sample of the (updated) student: no gradient reaches the student.
    k_roll, k_exit, k_loss = jax.random.split(k_critic, 3)
    student = jax.lax.stop_gradient(step_lib.merge_params(params, frozen))
    y = jax.lax.stop_gradient(student_rollout(model, settings, student, latents, cond, context, k_roll,
                                              _exit(dmd, settings, k_exit)))
    generated = {**batch, "latents": world.from_model_space(model, y)}

    def critic_loss(critic):
      return objective_lib.loss_terms(model, scores, step_lib.merge_params(critic, frozen), generated, k_loss,
                                      cond=cond)

    (loss, per), grads = jax.value_and_grad(critic_loss, has_aux=True)(state["critic"]["params"])
    grad_norm = optax.tree.norm(grads)
    updates, critic_opt = critic_tx.update(grads, state["critic"]["opt_state"], state["critic"]["params"])
    critic_params = optax.apply_updates(state["critic"]["params"], updates)

    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & gen["generator_finite"]
    keep = functools.partial(step_lib.keep_if, finite)
    new_state = {"step": state["step"] + 1, "params": keep(params, state["params"]),
                 "opt_state": keep(opt_state, state["opt_state"]),
                 "ema": None if ema is None else keep(ema, state["ema"]), "rng": rng,
                 "critic": {"params": keep(critic_params, state["critic"]["params"]),
                            "opt_state": keep(critic_opt, state["critic"]["opt_state"])},
                 "real": state["real"]}
    mode_sum, mode_count = objective_lib.by_group(per["loss"], batch["mode"], len(objective_lib.MODE_NAMES))
    data_sum, data_count = objective_lib.by_group(per["loss"], batch["dataset"], num_datasets)
    metrics = {"loss": loss, "grad_norm": grad_norm, "learning_rate": lr_schedule(student_updates),
               "finite": finite, "loss_per": per["loss"], "sigma_per": per["sigma"], "mode_loss_sum": mode_sum,
               "mode_count": mode_count, "dataset_loss_sum": data_sum, "dataset_count": data_count,
               **{k: v for k, v in gen.items() if k != "generator_finite"}}
    return new_state, metrics

  return distill_step
