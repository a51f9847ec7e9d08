"""Flow-matching samplers: Euler, UniPC (bh2, predict-x0) and the few-step re-noising sampler of distilled
students, with guidance, per-chunk timesteps, two experts.

Both integrate dx/dsigma = v(x, t) from sigma_0 (noise) down to sigma_n = 0 on a grid from
`schedule.inference_schedule` (schedule.py; Wan's conventions, notes motion_conditioning.md §3.6). They
are pure functions: `velocity_fn(x, t) -> v` is a closure over the model (the samplers know nothing about
the DiT), the steps run in `jax.lax.scan`, and everything jits.

- `euler`: x_{i+1} = x_i + (sigma_{i+1} - sigma_i) v_i (diffusers' `FlowMatchEulerDiscreteScheduler`).
- `unipc`: the multistep predictor-corrector UniPC (Zhao et al. 2023) in its B(h) = e^h - 1 ("bh2"),
  data-prediction form with order 2, as Wan's `FlowUniPCMultistepScheduler` and diffusers'
  `UniPCMultistepScheduler(use_flow_sigmas=True, prediction_type="flow_prediction")` run it. With
  alpha = 1 - sigma and log-SNR lambda = log(alpha / sigma), h_i = lambda_{i+1} - lambda_i, the model's
  data estimate m_i = x_i - sigma_i v_i, D_i = (m_{i-1} - m_i) / r_i, r_i = (lambda_{i-1} - lambda_i) / h_i:
    predictor  x_{i+1} = (sigma_{i+1}/sigma_i) x_i + alpha_{i+1} (1 - e^{-h_i}) m_i
                         + alpha_{i+1} (1 - e^{-h_i}) (1/2) D_i          (order 2; order 1 drops D_i),
    corrector  x_i <- the same base from x_{i-1}
                      + alpha_i (1 - e^{-h_{i-1}}) (rho_0 D_{i-1} + rho_1 (m_i - m_{i-1})),
  where rho solves the order conditions [[1, 1], [r, 1]] rho = b(h) (rho_1 = 1/2 after a first-order step).
  The corrector reuses m_i, computed at the uncorrected x_i, so it costs no model call; the first step
  and the last (into sigma = 0, where the second-order term is undefined) are first order; the step into
  sigma = 0 returns m_{n-1}.
- `renoise`: the sampler of a DMD-distilled few-step student (paper §2.3 "Few-step distillation": 4 steps
  per chunk): at every step the model's clean estimate m_i = x_i - sigma_i v_i is noised afresh to the next
  level, x_{i+1} = (1 - sigma_{i+1}) m_i + sigma_{i+1} eps_i (eps_i new Gaussian noise, not the ODE's own),
  and the last estimate is the sample. `exit_step` stops early at the estimate of step s (the self-forcing
  training rollout of `distill/`: the steps before s run on `no_grad_fn`, so only step s is differentiated).

Options shared by all three:
- guidance: `guided(cond_fn, uncond_fn, scale)` builds v = v_u + g (v_c - v_u) (classifier-free guidance,
  two calls per step as Wan does).
- two experts: `TwoExpert(high, low, boundary)` routes steps with t >= boundary to `high` (Wan2.2 A14B:
  boundary 900, guidance 3.5 on both; each expert may be a `guided(...)` with its own scale and its own
  condition, e.g. the motion condition for the high-noise expert and the pristine one for the low-noise
  expert, paper appendix "Wan2.2 Implementation"). The split is static (a scan per expert, the solver
  state carried across), so it needs a concrete (numpy) schedule.
- per-frame timesteps: `per_frame=True` gives the velocity_fn t of shape [B, T] (one per latent frame)
  instead of [B]. `frame_mask` ([T] or [B, T], True = denoise) samples one chunk while the other frames
  are clean context held fixed at their input values with t = `context_timestep` (0): the causal
  rollout's chunk sampler with a full-window forward, or TI2V-5B's pinned image latent at frame 0.
Latents are channels-last [B, T, h, w, C] (architecture.md §3); the solver state is fp32 and the result is cast
back to the input's dtype.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.diffusion.schedule import NUM_TRAIN_TIMESTEPS, Schedule

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]


class TwoExpert(NamedTuple):
  """Wan2.2's MoE denoiser: `high` for steps with t >= boundary, `low` below (I2V-A14B: 900)."""
  high: VelocityFn
  low: VelocityFn
  boundary: float = 900.0


def guided(cond_fn: VelocityFn, uncond_fn: VelocityFn | None, guidance_scale) -> VelocityFn:
  """Classifier-free guidance v = v_u + g (v_c - v_u), combined in fp32.

  A Python scale of exactly 1 (or no uncond_fn) returns cond_fn itself: one model call per step.
  `guidance_scale` may also be a traced scalar.
  """
  if uncond_fn is None or (isinstance(guidance_scale, (int, float)) and guidance_scale == 1):
    return cond_fn

  def velocity_fn(x, t):
    v_c = cond_fn(x, t).astype(jnp.float32)
    v_u = uncond_fn(x, t).astype(jnp.float32)
    return v_u + jnp.asarray(guidance_scale, jnp.float32) * (v_c - v_u)

  return velocity_fn


# --- shared plumbing ---------------------------------------------------------------------------------

def _grid(schedule, num_train_timesteps: int):
  """(sigmas[n + 1], timesteps[n], concrete numpy timesteps or None) from a Schedule or a sigma array."""
  if isinstance(schedule, Schedule):
    sigmas, timesteps = schedule.sigmas, schedule.timesteps
  else:
    sigmas, timesteps = schedule, None
  if jnp.ndim(sigmas) != 1 or jnp.shape(sigmas)[0] < 2:
    raise ValueError(f"sigmas: expected a 1-D grid of n + 1 >= 2 values, got shape {jnp.shape(sigmas)}")
  if timesteps is None:
    timesteps = jnp.asarray(sigmas, jnp.float32)[:-1] * num_train_timesteps
  if jnp.shape(timesteps) != (jnp.shape(sigmas)[0] - 1,):
    raise ValueError(f"timesteps: expected shape {(jnp.shape(sigmas)[0] - 1,)}, got {jnp.shape(timesteps)}")
  try:
    concrete = np.asarray(timesteps, np.float64)
  except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
    concrete = None
  return jnp.asarray(sigmas, jnp.float32), jnp.asarray(timesteps, jnp.float32), concrete


def _segments(velocity_fn, num_steps: int, concrete_t) -> list[tuple[VelocityFn, int, int]]:
  """[(fn, start, stop)] step ranges per denoiser (two for a TwoExpert, split where t falls below boundary)."""
  if not isinstance(velocity_fn, TwoExpert):
    if not callable(velocity_fn):
      raise ValueError(f"velocity_fn: expected a callable (x, t) -> v or a TwoExpert, got {type(velocity_fn)}")
    return [(velocity_fn, 0, num_steps)]
  if concrete_t is None:
    raise ValueError("velocity_fn: a TwoExpert needs a concrete (numpy) schedule to split its steps, "
                     "got traced timesteps; close over the Schedule instead of passing it through jit")
  high = concrete_t >= velocity_fn.boundary
  split = int(np.sum(high))
  if not np.all(high[:split]):
    raise ValueError(f"timesteps: expected a decreasing schedule for the expert switch, got {concrete_t}")
  return [(fn, a, b) for fn, a, b in ((velocity_fn.high, 0, split), (velocity_fn.low, split, num_steps))
          if b > a]


class _Frames(NamedTuple):
  """How a step's scalar timestep reaches the velocity_fn, and which frames are integrated."""
  per_frame: bool
  mask: Any  # [B, T, 1, 1, 1] bool (True = denoise) or None
  context_timestep: float


def _frames(x, per_frame: bool, frame_mask, context_timestep) -> _Frames:
  if frame_mask is None:
    return _Frames(bool(per_frame), None, context_timestep)
  if x.ndim < 2:
    raise ValueError(f"x: expected [B, T, ...] latents with a frame_mask, got shape {x.shape}")
  b, t = x.shape[:2]
  mask = jnp.asarray(frame_mask)
  if mask.shape not in ((t,), (b, t)):
    raise ValueError(f"frame_mask: expected shape [T] = {(t,)} or [B, T] = {(b, t)}, got {mask.shape}")
  mask = jnp.broadcast_to(mask.astype(bool), (b, t))
  return _Frames(True, mask.reshape((b, t) + (1,) * (x.ndim - 2)), context_timestep)


def _timestep(frames: _Frames, x, t_step):
  """The model's t: [B] for per-sample conditioning, [B, T] per latent frame (context frames at
  `context_timestep`)."""
  b = x.shape[0]
  if not frames.per_frame:
    return jnp.full((b,), t_step, jnp.float32)
  t = jnp.full(x.shape[:2], t_step, jnp.float32)
  if frames.mask is not None:
    t = jnp.where(frames.mask.reshape(x.shape[:2]), t, jnp.float32(frames.context_timestep))
  return t


def _pin(frames: _Frames, x_new, x_context):
  """Context frames keep their clean input values; only the masked-in chunk moves."""
  return x_new if frames.mask is None else jnp.where(frames.mask, x_new, x_context)


def _call(fn, frames: _Frames, x, t_step):
  v = fn(x, _timestep(frames, x, t_step))
  if v.shape != x.shape:
    raise ValueError(f"velocity_fn: expected an output of shape {x.shape}, got {v.shape}")
  return v.astype(jnp.float32)


def _finish(x_out, trajectory, dtype, return_trajectory: bool):
  x_out = x_out.astype(dtype)
  return (x_out, jnp.concatenate(trajectory).astype(dtype)) if return_trajectory else x_out


# --- Euler -------------------------------------------------------------------------------------------

def euler(velocity_fn, x_T, schedule, *, per_frame: bool = False, frame_mask=None,
          context_timestep: float = 0.0, return_trajectory: bool = False,
          num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  """First-order flow sampler: x_{i+1} = x_i + (sigma_{i+1} - sigma_i) v(x_i, t_i).

  velocity_fn: (x, t) -> v, or a TwoExpert. x_T: the start at sigma_0 (noise; with a frame_mask, the
    clean context frames hold their values). schedule: a `Schedule` or sigmas[n + 1] (then t = 1000 sigma).
  Returns x at sigma_n, and with `return_trajectory` also the samples after every step [n, *x.shape].
  """
  x_T = jnp.asarray(x_T)
  sigmas, timesteps, concrete = _grid(schedule, num_train_timesteps)
  frames = _frames(x_T, per_frame, frame_mask, context_timestep)
  x_context = x_T.astype(jnp.float32)
  x = x_context
  steps = (sigmas[:-1], sigmas[1:], timesteps)
  trajectory = []
  for fn, start, stop in _segments(velocity_fn, timesteps.shape[0], concrete):

    def step(x, row, fn=fn):
      sigma, sigma_next, t_step = row
      v = _call(fn, frames, x, t_step)
      x = _pin(frames, x + (sigma_next - sigma) * v, x_context)
      return x, (x if return_trajectory else None)  # no [n, ...] stack unless asked for

    x, traj = jax.lax.scan(step, x, tuple(a[start:stop] for a in steps))
    trajectory.append(traj)
  return _finish(x, trajectory, x_T.dtype, return_trajectory)


# --- UniPC -------------------------------------------------------------------------------------------

def _unipc_coefficients(sigmas, order: int, disable_corrector: tuple[int, ...]):
  """Per-step scalars of the bh2 predictor (step i: i -> i+1) and of the corrector applied at step i.

  Computed from the sigmas in fp32 (as the PyTorch schedulers do); the step orders are static.
  """
  n = sigmas.shape[0] - 1
  sig, sig_next = sigmas[:-1], sigmas[1:]
  lam = jnp.log(1.0 - sigmas) - jnp.log(sigmas)  # +inf at sigma = 0
  h = lam[1:] - lam[:-1]
  # B(h) = e^{-h} - 1 in the data-prediction form (the "hh = -h" of UniPC); -1 on the step into sigma = 0.
  b_h = jnp.expm1(-h)
  base_x = sig_next / sig  # 0 on the step into sigma = 0
  base_m = -(1.0 - sig_next) * b_h
  orders = np.array([min(order, i + 1, n - i) for i in range(n)])  # warm-up and lower-order final step
  # r_i = (lambda_{i-1} - lambda_i) / h_i, for second-order steps only (undefined at i = 0 or sigma = 0).
  second = jnp.asarray(orders == 2)
  lam_prev = jnp.concatenate([lam[:1], lam[:-2]])
  # Elsewhere r = -1 keeps every (unused) D-term finite: real ratios are negative, and 1 - r != 0 below.
  r = jnp.where(second, (lam_prev - lam[:-1]) / jnp.where(second, h, 1.0), -1.0)
  pred_d = jnp.where(second, -(1.0 - sig_next) * b_h * 0.5, 0.0)  # times D_i = (m_{i-1} - m_i) / r_i

  # Corrector with the order of the predictor step it corrects: the order conditions R rho = b(h), with
  # hh = -h, b_1 = (B/hh - 1)/B, b_2 = 2 ((B/hh - 1)/hh - 1/2)/B, R = [[1, 1], [r, 1]].
  hh = -h
  finite = jnp.isfinite(h)
  hh_safe = jnp.where(finite, hh, -1.0)
  b_safe = jnp.where(finite, b_h, -1.0)
  phi = b_safe / hh_safe - 1.0
  b1 = phi / b_safe
  b2 = 2.0 * (phi / hh_safe - 0.5) / b_safe
  rho0 = jnp.where(second, (b1 - b2) / (1.0 - r), 0.0)
  rho1 = jnp.where(second, b1 - rho0, 0.5)
  corr_d = -(1.0 - sig_next) * b_h * rho0  # times D_i (the step's own r_i)
  corr_new = -(1.0 - sig_next) * b_h * rho1  # times (m_{i+1} - m_i)
  # Step i applies the correction built for step i - 1; none at step 0 or where disabled.
  use = np.array([i > 0 and (i - 1) not in disable_corrector for i in range(n)])
  shift_right = lambda a, fill=0.0: jnp.concatenate([jnp.full((1,), fill, a.dtype), a[:-1]])
  return dict(
      base_x=base_x, base_m=base_m, r=r, pred_d=pred_d,
      corr_r=shift_right(r, -1.0), corr_d=shift_right(corr_d), corr_new=shift_right(corr_new),
      use_corrector=jnp.asarray(use))


def unipc(velocity_fn, x_T, schedule, *, order: int = 2, disable_corrector: tuple[int, ...] = (),
          per_frame: bool = False, frame_mask=None, context_timestep: float = 0.0,
          return_trajectory: bool = False, num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  """UniPC multistep flow sampler (bh2, predict-x0; Wan's default solver). Module docstring for the math.

  velocity_fn: (x, t) -> v, or a TwoExpert. x_T: the start at sigma_0. schedule: a `Schedule` or
    sigmas[n + 1] ending at 0 (then t = 1000 sigma). order: 1 or 2 (1: the corrected first-order
    method). disable_corrector: step indices whose correction is skipped (diffusers' option; the index
    is that of the step that made the prediction). Other options as `euler`.
  Returns x at sigma_n (= 0: the last data estimate), and with `return_trajectory` also the (predicted)
  samples after every step [n, *x.shape], the `prev_sample` of each diffusers `step` call.
  """
  if order not in (1, 2):
    raise ValueError(f"order: expected 1 or 2, got {order!r}")
  x_T = jnp.asarray(x_T)
  sigmas, timesteps, concrete = _grid(schedule, num_train_timesteps)
  frames = _frames(x_T, per_frame, frame_mask, context_timestep)
  coef = _unipc_coefficients(sigmas, order, tuple(int(i) for i in disable_corrector))
  rows = dict(coef, sigma=sigmas[:-1], t=timesteps)
  x_context = x_T.astype(jnp.float32)
  zeros = jnp.zeros_like(x_context)
  # Carry: x (the uncorrected prediction at the current sigma), base (its part without the D-terms),
  # m1, m2 (the data estimates of the two previous steps).
  carry = (x_context, x_context, zeros, zeros)
  trajectory = []
  for fn, start, stop in _segments(velocity_fn, timesteps.shape[0], concrete):

    def step(carry, row, fn=fn):
      x, base, m1, m2 = carry
      m = x - row["sigma"] * _call(fn, frames, x, row["t"])
      # Corrector for the previous step: its base plus its order-matched D-terms, using m at no cost.
      corrected = (base + row["corr_d"] * ((m2 - m1) / row["corr_r"]) + row["corr_new"] * (m - m1))
      x = jnp.where(row["use_corrector"], _pin(frames, corrected, x_context), x)
      base = row["base_x"] * x + row["base_m"] * m
      x_next = base + row["pred_d"] * ((m1 - m) / row["r"])
      x_next = _pin(frames, x_next, x_context)
      return (x_next, base, m, m1), (x_next if return_trajectory else None)

    carry, traj = jax.lax.scan(step, carry, {k: v[start:stop] for k, v in rows.items()})
    trajectory.append(traj)
  return _finish(carry[0], trajectory, x_T.dtype, return_trajectory)


# --- re-noising (few-step student) -------------------------------------------------------------------

def renoise(velocity_fn, x_T, schedule, key, *, per_frame: bool = False, frame_mask=None,
            context_timestep: float = 0.0, exit_step=None, no_grad_fn=None,
            num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  """The few-step sampler of a distilled student (module docstring): m_i = x_i - sigma_i v(x_i, t_i), then
  x_{i+1} = (1 - sigma_{i+1}) m_i + sigma_{i+1} eps_i with eps_i ~ N(0, I) drawn from `key`; returns the
  clean estimate of step `exit_step` (default: the last step, n - 1).

  exit_step: None, or an int / traced int32 in [0, n): the estimate of that step is returned (the random
    exit step of self-forcing DMD training; a traced value is clipped into range).
  no_grad_fn: the velocity_fn of the steps before exit_step (default velocity_fn); the training rollout
    passes the student with stopped gradients, so only the exit step is differentiated and the earlier
    steps cost no activation memory. Their iterate is also gradient-stopped.
  Other options as `euler` (context frames of a frame_mask keep their input values and t = context_timestep).
  """
  x_T = jnp.asarray(x_T)
  sigmas, timesteps, _ = _grid(schedule, num_train_timesteps)
  if isinstance(velocity_fn, TwoExpert):
    raise ValueError("velocity_fn: the re-noising sampler runs one network (a distilled student), got a TwoExpert")
  n = timesteps.shape[0]
  frames = _frames(x_T, per_frame, frame_mask, context_timestep)
  x_context = x_T.astype(jnp.float32)
  eps = jax.random.normal(key, (max(n - 1, 1),) + x_T.shape, jnp.float32)
  early = velocity_fn if no_grad_fn is None else no_grad_fn
  if exit_step is None:
    exit_step = n - 1
  if isinstance(exit_step, (int, np.integer)):  # static: the early steps are a scan
    if not 0 <= int(exit_step) < n:
      raise ValueError(f"exit_step: expected an integer in [0, {n}), got {exit_step!r}")
    exit_step = int(exit_step)
  else:  # traced (a random exit step): a while loop, never differentiated (its inputs are gradient-stopped)
    exit_step = jnp.clip(jnp.asarray(exit_step, jnp.int32), 0, n - 1)

  def estimate(fn, x, i):
    return x - sigmas[i] * _call(fn, frames, x, timesteps[i])

  def body(i, x):
    m = estimate(early, x, i)
    x_next = (1.0 - sigmas[i + 1]) * m + sigmas[i + 1] * eps[jnp.minimum(i, eps.shape[0] - 1)]
    return jax.lax.stop_gradient(_pin(frames, x_next, x_context))

  x = jax.lax.fori_loop(0, exit_step, body, jax.lax.stop_gradient(x_context))
  return _pin(frames, estimate(velocity_fn, x, exit_step), x_context).astype(x_T.dtype)
