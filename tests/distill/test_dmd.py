"""Self-forcing DMD2 (distill/dmd.py, samplers.renoise) against independent references: the re-noising
sampler and its exit-step gradient against numpy float64; the self-forcing rollout against the sampler and,
for its gradient, against the exit-step calls alone (no gradient through the history); the DMD gradient
against the explicit score difference pushed through the rollout's VJP. The separate optimizer states and
kill-and-resume of a distillation are tests/causal/test_causal_stage.py's (through the trainer)."""

from __future__ import annotations

import functools
import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "causal"))
from causal_helpers import CHUNK, C, live_params, tiny_inputs, tiny_model  # noqa: E402

from hydra0_jax import rollout  # noqa: E402
from hydra0_jax.causal import rollout as causal  # noqa: E402
from hydra0_jax.causal import teacher_forcing  # noqa: E402
from hydra0_jax.diffusion import samplers, schedule  # noqa: E402
from hydra0_jax.distill import dmd  # noqa: E402
from hydra0_jax.models import dit, masks, world  # noqa: E402
from hydra0_jax.train import objective as objective_lib  # noqa: E402

K = 2 * CHUNK  # two chunks
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # the same numerics, much faster CPU compiles


def fast_jit(fn, **kwargs):
  return jax.jit(fn, compiler_options=FAST_COMPILE, **kwargs)


MAX_FRAMES = 2 * CHUNK
SETTINGS = rollout.SampleSettings(num_steps=3, sampler="renoise", chunk_frames=CHUNK, max_frames=MAX_FRAMES)
OBJECTIVE = objective_lib.Objective(chunk_frames=CHUNK, teacher_forcing=True, max_frames=MAX_FRAMES,
                                    t_range=(20.0, 980.0))


def _inputs(seed=0):
  first, batch, context = tiny_inputs(seed)
  batch = {k: v[:, :K] for k, v in batch.items() if k != "actions"}
  model = tiny_model("side_input")
  latents = jnp.broadcast_to(first[:, None], (first.shape[0], K) + first.shape[1:])
  return model, first, world.conditions(model, latents, batch), context, latents, batch


# ----------------------------------------------------------------------------------------- the sampler

def _numpy_renoise(theta, x_T, sigmas, timesteps, eps, mask, exit_step):
  """float64 reference of samplers.renoise for v(x, t) = theta * x + t / 1000; also d(sum out)/d theta with
  every step before the exit held fixed."""
  x = x_T.astype(np.float64)
  for i in range(exit_step):
    m = x - sigmas[i] * (theta * x + timesteps[i] / 1000)
    x = np.where(mask, (1 - sigmas[i + 1]) * m + sigmas[i + 1] * eps[i], x_T)
  s = exit_step
  out = np.where(mask, x - sigmas[s] * (theta * x + timesteps[s] / 1000), x_T)
  return out, float(np.sum(np.where(mask, -sigmas[s] * x, 0.0)))


@pytest.mark.parametrize("exit_step", [None, 1, "traced"])
def test_renoise_sampler_and_its_exit_gradient_against_numpy(exit_step):
  grid = schedule.inference_schedule(4, 5.0, grid="wan_exact")
  x_T = np.array(jax.random.normal(jax.random.key(0), (2, 3, 2, 2, 1)))
  x_T[:, 0] = 0.5  # a pinned context frame
  mask = np.array([False, True, True])[None, :, None, None, None]
  key = jax.random.key(1)
  eps = np.asarray(jax.random.normal(key, (3,) + x_T.shape), np.float64)
  s = {None: 3, 1: 1, "traced": 2}[exit_step]

  def run(theta, s_arg):
    fn = lambda x, t: theta * x + t[:, :, None, None, None] / 1000  # noqa: E731
    frozen = lambda x, t: jax.lax.stop_gradient(theta) * x + t[:, :, None, None, None] / 1000  # noqa: E731
    return samplers.renoise(fn, jnp.asarray(x_T), grid, key, per_frame=True, frame_mask=mask[0, :, 0, 0, 0],
                            exit_step=s_arg, no_grad_fn=frozen)

  s_arg = jnp.int32(s) if exit_step == "traced" else exit_step
  f = fast_jit(run)
  got, grad = f(0.3, s_arg), jax.grad(lambda th: jnp.sum(run(th, s_arg)))(0.3)
  want, want_grad = _numpy_renoise(0.3, x_T, grid.sigmas.astype(np.float64), grid.timesteps, eps, mask, s)
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(float(grad), want_grad, rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(got)[:, 0], x_T[:, 0])


# ------------------------------------------------------------------------------ the self-forcing rollout

def test_self_forcing_rollout_its_gradient_and_the_dmd_gradient():
  """The training rollout against the sampler and a cache-free reference; its gradient against the exit-step
  calls alone (no path through the history); the DMD gradient against the explicit score difference."""
  model, first, cond, context, latents, _ = _inputs()
  params = live_params(model)
  key = jax.random.key(5)
  # The training rollout ending at the last step is the student's sampler (rollout.sample_latents).
  sample = fast_jit(lambda p: rollout.sample_latents(model, SETTINGS, p, first, cond, context, key, num_frames=K))(params)
  exit_last = fast_jit(lambda p, s: causal.sample_latents(model, SETTINGS, p, first, cond, context, key, num_frames=K,
                                                         exit_step=s))
  np.testing.assert_allclose(np.asarray(exit_last(params, jnp.int32(2))), np.asarray(sample), rtol=1e-5, atol=1e-5)

  # Its values at exit step 1 against a cache-free reference: chunk c's estimate recomputed from the input
  # of its exit step with one block-causal forward over [history at t = 0 ; chunk]. Its gradient against
  # the exit-step calls alone: chunk c's exit call on a cache into which the history was written with
  # gradient-stopped parameters (Self-Forcing's no-grad recache), the exit input held constant, so the
  # reference has no path into earlier chunks or earlier denoising steps by construction.
  weights = jax.random.normal(jax.random.key(8), (2, K, 4, 4, C))
  y = exit_last(params, jnp.int32(1))
  rollout_fn = lambda p: dmd.student_rollout(model, SETTINGS, p, latents, cond, context, key, jnp.int32(1))  # noqa: E731
  vjp = fast_jit(lambda p, ct: jax.vjp(rollout_fn, p)[1](ct)[0])
  values, want = fast_jit(functools.partial(_exit_reference, model, first, cond, context, key, weights))(params, y)
  np.testing.assert_allclose(np.asarray(values), np.asarray(y), rtol=2e-4, atol=2e-4)
  _assert_trees_close(vjp(params, weights), want, rtol=2e-3, atol=2e-5)

  # The DMD gradient (generator_loss through jax.grad) against the normalised score difference computed here
  # in float64 from the two scores' clean estimates, pushed through the same rollout VJP.
  real, fake = live_params(model, seed=10), live_params(model, seed=20)
  sigma, eps = dmd.score_noise(model, OBJECTIVE, jax.random.key(4), latents.shape)
  assert np.all(np.asarray(sigma)[:, 0] == 0) and np.all((np.asarray(sigma)[:, 1:] >= 0.02 - 1e-6))
  got = fast_jit(jax.grad(lambda p: dmd.generator_loss(model, OBJECTIVE, SETTINGS, p, real, fake, latents, cond, context,
                                                      key, jnp.int32(1), (sigma, eps))[0]))(params)
  g = _dmd_direction_reference(model, real, fake, y, cond, context, sigma, eps)
  want = vjp(params, jnp.asarray(g / (2 * (K - 1) * 4 * 4 * C), jnp.float32))
  assert float(optax.tree.norm(want)) > 0
  _assert_trees_close(got, want, rtol=1e-3, atol=1e-7)


def _assert_trees_close(got, want, **tolerance):
  for (path, a), (_, b) in zip(nnx.to_flat_state(got), nnx.to_flat_state(want)):
    np.testing.assert_allclose(np.asarray(a.get_value()), np.asarray(b.get_value()), err_msg=str(path), **tolerance)


def _dmd_direction_reference(model, real, fake, y, cond, context, sigma, eps):
  """float64 (x_fake - x_real) / mean|y - x_real| per sample and chunk, zero on the pinned frame 0."""
  noisy = schedule.add_noise(y, eps, sigma)
  t = schedule.sigma_to_t(sigma)
  s64 = np.asarray(sigma, np.float64)[:, :, None, None, None]
  velocity = fast_jit(lambda p: causal_tf_velocity(model, p, y, noisy, t, context, cond))
  x = {name: np.asarray(noisy, np.float64) - s64 * np.asarray(velocity(p), np.float64)
       for name, p in (("real", real), ("fake", fake))}
  y64 = np.asarray(y, np.float64)
  g = np.zeros_like(y64)
  for b in range(y64.shape[0]):
    for c in range(K // CHUNK):
      lo, hi = c * CHUNK + (1 if c == 0 else 0), (c + 1) * CHUNK  # frame 0 is pinned
      norm = np.mean(np.abs(y64[b, lo:hi] - x["real"][b, lo:hi]))
      g[b, lo:hi] = (x["fake"][b, lo:hi] - x["real"][b, lo:hi]) / norm
  return g


def _exit_reference(model, first, cond, context, key, weights, params, y):
  """(the chunks' exit-step-1 estimates without a cache, the gradient of sum(weights * y) from the exit
  calls alone) for the test above."""
  grid = schedule.inference_schedule(3, SETTINGS.shift, grid=SETTINGS.grid)
  k_noise, k_renoise = jax.random.split(key)
  noise = jax.random.normal(k_noise, (2, 2, CHUNK, 4, 4, C))
  chunk_keys = jax.random.split(k_renoise, 2)
  want, values = jax.tree.map(jnp.zeros_like, params), []
  frozen = jax.lax.stop_gradient(params)
  for c in range(2):
    frames = (c + 1) * CHUNK
    mask = masks.BlockCausalMask(frames=frames, tokens_per_frame=4, chunk_frames=CHUNK, max_frames=MAX_FRAMES)
    history = y[:, :c * CHUNK]
    sub = jax.tree.map(lambda a, frames=frames: a[:, :frames], cond)
    pinned = np.zeros(CHUNK, bool)
    pinned[0] = c == 0
    pin5 = pinned[None, :, None, None, None]
    x_T = jnp.where(pin5, first[:, None], noise[c])

    def chunk_velocity(p, x, t, history=history, mask=mask, sub=sub):
      full_t = jnp.concatenate([jnp.zeros((2, history.shape[1])), t], axis=1)
      v = world.velocity(model, p, jnp.concatenate([history, x], axis=1), full_t, context, sub, mask=mask)
      return v[:, history.shape[1]:]

    # The exit step's input: one re-noising step from x_T (fresh noise eps_0 of this chunk's key).
    eps0 = jax.random.normal(chunk_keys[c], (2,) + x_T.shape)[0]
    t0 = jnp.where(pinned[None], 0.0, grid.timesteps[0]) * jnp.ones((2, CHUNK))
    m0 = x_T - grid.sigmas[0] * chunk_velocity(params, x_T, t0)
    x1 = jnp.where(pin5, x_T, (1 - grid.sigmas[1]) * m0 + grid.sigmas[1] * eps0)
    t1 = jnp.where(pinned[None], 0.0, grid.timesteps[1]) * jnp.ones((2, CHUNK))
    values.append(jnp.where(pin5, x_T, x1 - grid.sigmas[1] * chunk_velocity(params, x1, t1)))
    wc = weights[:, c * CHUNK:frames] * (~pin5)
    cache = dit.init_cache(model.dit_config, 2, tokens_per_frame=4, chunk_frames=CHUNK, max_frames=MAX_FRAMES)
    for j in range(c):  # the history, recached at t = 0
      _, cache = world.velocity(model, frozen, history[:, j * CHUNK:(j + 1) * CHUNK], jnp.zeros((2, CHUNK)), context,
                                jax.tree.map(lambda a, j=j: a[:, j * CHUNK:(j + 1) * CHUNK], cond), cache=cache,
                                cache_write=j)
    own = jax.tree.map(lambda a, c=c: a[:, c * CHUNK:(c + 1) * CHUNK], cond)

    def exit_call(p, x1=x1, t1=t1, wc=wc, cache=cache, own=own, c=c):
      v, _ = world.velocity(model, p, jax.lax.stop_gradient(x1), t1, context, own, cache=cache, cache_write=c)
      return jnp.sum(wc * (x1 - grid.sigmas[1] * v))

    want = jax.tree.map(jnp.add, want, jax.grad(exit_call)(params))
  return jnp.concatenate(values, axis=1), want


def causal_tf_velocity(model, params, y, noisy, t, context, cond):
  return teacher_forcing.velocity(model, params, y, noisy, t, context, cond, chunk_frames=CHUNK,
                                  max_frames=MAX_FRAMES)


def test_bad_distillation_settings_name_the_field(tmp_path):
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415
  from hydra0_jax.train import loop  # noqa: PLC0415

  with pytest.raises(ValueError, match=r"DMDConfig.critic_updates: expected an integer >= 1, got 0"):
    dmd.DMDConfig(critic_updates=0)
  with pytest.raises(ValueError, match=r"DMDConfig.critic_warmup: expected an integer >= 0, got -1"):
    dmd.DMDConfig(critic_warmup=-1)
  # The generator's iterations: none in the critic-only warm-up, then one every critic_updates iterations,
  # counted from the end of the warm-up (the student's learning-rate schedule and EMA warm-up read the count).
  for ratio, warmup in ((5, 0), (5, 12), (1, 3)):
    steps = jnp.arange(40)
    updating, before = dmd.generator_schedule(steps, ratio, warmup)
    want = [s for s in range(40) if s >= warmup and (s - warmup) % ratio == 0]
    assert np.flatnonzero(np.asarray(updating)).tolist() == want
    assert [int(before[s]) for s in want] == list(range(len(want)))
  with pytest.raises(ValueError, match=r"DMDConfig.exit_step: expected one of \('random', 'last'\)"):
    dmd.DMDConfig(exit_step="first")
  with pytest.raises(ValueError, match=r"DMDConfig.score_t_range: expected 0 <= lo < hi <= 1000"):
    dmd.DMDConfig(score_t_range=(500.0, 100.0))
  flow_objective = objective_lib.Objective()
  with pytest.raises(ValueError, match=r"objective.teacher_forcing: the DMD stage distils the causal model"):
    dmd.check_stage(flow_objective, SETTINGS)
  with pytest.raises(ValueError, match=r"expected the student's 'renoise' sampler with chunk_frames = 2"):
    dmd.check_stage(OBJECTIVE, rollout.SampleSettings(num_steps=3, chunk_frames=CHUNK))
  with pytest.raises(ValueError, match=r"exit_step: expected an integer in \[0, 4\), got 4"):
    samplers.renoise(lambda x, t: x, jnp.zeros((1, 2)), schedule.inference_schedule(4), jax.random.key(0),
                     exit_step=4)
  model, first, cond, context, _, _ = _inputs()
  with pytest.raises(ValueError, match=r"settings.sampler: exit_step \(the self-forcing rollout\) needs 'renoise'"):
    causal.sample_latents(model, rollout.SampleSettings(num_steps=2, chunk_frames=CHUNK, max_frames=MAX_FRAMES), None,
                          first, cond, context, jax.random.key(0), num_frames=K, exit_step=1)
  c = config_lib.base_config()
  c.stage = "dmd"
  with pytest.raises(ValueError, match=r"objective.teacher_forcing: stage 'dmd' distils the causal model"):
    config_lib.make_sample_settings(c)
  c.stage = "ode"
  with pytest.raises(ValueError, match=rf"stage: expected one of {re.escape(str(config_lib.STAGES))}, got 'ode'"):
    loop.build_job(c)
  # A distillation needs the causal model it distils: no start from scratch.
  c.stage, c.objective.teacher_forcing, c.objective.chunk_frames = "dmd", True, 2
  c.model.trainable, c.workdir = (".*",), str(tmp_path / "student")
  with pytest.raises(ValueError, match=r"init_from: stage 'dmd' distils a trained causal model.*'scratch'"):
    loop.restore_or_init(loop.build_job(c), c.workdir)
