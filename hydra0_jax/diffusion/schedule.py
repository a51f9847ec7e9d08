"""Flow-matching schedule: noising, velocity target, loss, Wan's shift, inference grids, training timesteps.

Paper Eq. flow_matching_objective (§2.2) trains v_theta(Z_t, t, c, C_motion) against the flow-matching
velocity; the backbones are Wan2.2 DiTs, so the conventions are Wan's (notes motion_conditioning.md §3.6):

    x_t = (1 - sigma) x0 + sigma eps,      v* = dx_t/dsigma = eps - x0,      t = 1000 sigma,

with sigma in [0, 1] (sigma = 1 is pure noise). Wan's shift s warps sigma towards the noisy end,

    sigma <- s sigma / (1 + (s - 1) sigma)      (s = 5 for TI2V-5B and I2V-A14B),

both at inference (the sampling grid) and, in the community trainers of the A14B experts, at training.

Inference grids (`inference_schedule`), each n steps plus a final sigma of 0:
- "wan": Wan's `FlowUniPCMultistepScheduler`: sigma = linspace(sigma_max, 0, n + 1)[:-1], shifted, with
  sigma_max = float32(1 - 1/1000) = 0.999 (Wan stores its training sigmas in float32), t = int(1000 sigma)
  (truncated). 40 steps at shift 5: t = 999, 994, 989, 983, ...; 15 steps have t >= 900.
- "wan_exact": Wan's sigmas with t = 1000 sigma untruncated (for networks that predict the clean sample,
  whose velocity is derived at the model's sigma: models/world.py).
- "diffusers": diffusers' `UniPCMultistepScheduler(use_flow_sigmas=True, flow_shift=s)`, the default
  scheduler of its Wan pipelines: linspace(1, 1/1000, n + 1)[:-1], shifted, the first sigma lowered by
  1e-6 off 1.0 (its log-SNR is -inf there), t = int(1000 sigma).
- "diffusers_euler": diffusers' `FlowMatchEulerDiscreteScheduler(shift=s)`: linspace(1, shift(1/1000), n),
  shifted (again), t = 1000 sigma as float32 (not truncated).
The solver always uses the exact sigmas; the model sees the (possibly truncated) timesteps, as in Wan.

Training timesteps (`sample_sigmas`): every method is an inverse CDF applied to a uniform draw, so a
restricted timestep range (the expert split of A14B: high-noise t in [900, 1000], low-noise [0, 900],
applied to the shifted t) is an exact truncation of the same distribution:
- "uniform": sigma ~ U(0, 1);
- "logit_normal": sigma = sigmoid(mean + std n), n ~ N(0, 1) (SD3-style);
- "shifted": sigma = shift(u), u ~ U(0, 1) (the law of Wan's shifted grid; LongLive's per-chunk draw).
One sigma per sample [B], or per chunk of latent frames [B, T] (diffusion-forcing-style independent
noise per chunk for teacher forcing, causal_dmd.md §1.2; every frame of a chunk shares its sigma).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy import special

from hydra0_jax.files import is_int, is_real

NUM_TRAIN_TIMESTEPS = 1000
DEFAULT_SHIFT = 5.0
GRIDS = ("wan", "wan_exact", "diffusers", "diffusers_euler")
METHODS = ("uniform", "logit_normal", "shifted")


def _check_shift(shift) -> float:
  if not is_real(shift) or not shift > 0:
    raise ValueError(f"shift: expected a number > 0, got {shift!r}")
  return float(shift)


def shift_sigma(sigma, shift: float = DEFAULT_SHIFT):
  """Wan's shift sigma -> s sigma / (1 + (s - 1) sigma), in the input's type (numpy stays numpy).

  The operation order is Wan's and diffusers', so numpy float64 grids match theirs bit for bit.
  """
  s = _check_shift(shift)
  return s * sigma / (1 + (s - 1) * sigma)


def unshift_sigma(sigma, shift: float = DEFAULT_SHIFT):
  """Inverse of `shift_sigma`: sigma -> sigma / (s - (s - 1) sigma)."""
  s = _check_shift(shift)
  return sigma / (s - (s - 1) * sigma)


def sigma_to_t(sigma, num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  """Model timestep t = 1000 sigma (continuous; Wan truncates to an integer only on its inference grid)."""
  return sigma * num_train_timesteps


def t_to_sigma(t, num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  return t / num_train_timesteps


# --- training: noising, target, loss ----------------------------------------------------------------

def _expand(a, ndim: int):
  """Prefix broadcasting: a [B] or [B, T] array gets trailing singleton axes up to `ndim`."""
  a = jnp.asarray(a)
  return a.reshape(a.shape + (1,) * (ndim - a.ndim))


def _check_prefix(name: str, a, shape: tuple[int, ...]):
  a_shape = tuple(np.shape(a))
  if len(a_shape) > len(shape) or a_shape != tuple(shape[:len(a_shape)]):
    raise ValueError(f"{name}: expected a leading-axes prefix of {tuple(shape)} (e.g. [B] or [B, T]), "
                     f"got {a_shape}")


def add_noise(x0, eps, sigma):
  """x_t = (1 - sigma) x0 + sigma eps, in fp32; sigma [B] (per sample) or [B, T] (per latent frame)."""
  x0 = jnp.asarray(x0)
  eps = jnp.asarray(eps)
  if eps.shape != x0.shape:
    raise ValueError(f"eps: expected the shape of x0 {x0.shape}, got {eps.shape}")
  _check_prefix("sigma", sigma, x0.shape)
  s = _expand(jnp.asarray(sigma, jnp.float32), x0.ndim)
  return (1.0 - s) * x0.astype(jnp.float32) + s * eps.astype(jnp.float32)


def velocity_target(x0, eps):
  """v* = eps - x0 (the velocity of x_t in sigma), fp32."""
  return jnp.asarray(eps, jnp.float32) - jnp.asarray(x0, jnp.float32)


def flow_matching_loss(v_pred, x0, eps, *, weights=None, mask=None, per_sample: bool = False):
  """Mean squared error |v_pred - (eps - x0)|^2 in fp32 (paper Eq. flow_matching_objective).

  weights: optional per-sample [B] / per-frame [B, T] / full-shape factors (e.g. a timestep weighting),
    multiplied into the squared error.
  mask: optional 0/1 (or bool) array of the same prefix shapes; the loss is the mean over the masked-in
    elements only (e.g. the I2V frame 0 or padded frames left out), 0 where nothing is masked in.
  per_sample: return `[B]`, each sample's own mean (the trainer logs and groups them), instead of the
    mean over the whole batch.
  """
  v_pred = jnp.asarray(v_pred)
  x0 = jnp.asarray(x0)
  if v_pred.shape != x0.shape or jnp.shape(eps) != x0.shape:
    raise ValueError(f"v_pred, x0, eps: expected one shape, got {v_pred.shape}, {x0.shape}, {jnp.shape(eps)}")
  err = jnp.square(v_pred.astype(jnp.float32) - velocity_target(x0, eps))
  if weights is not None:
    _check_prefix("weights", weights, x0.shape)
    err = err * _expand(jnp.asarray(weights, jnp.float32), x0.ndim)
  axes = tuple(range(1, x0.ndim)) if per_sample else None
  if mask is None:
    return jnp.mean(err, axis=axes)
  _check_prefix("mask", mask, x0.shape)
  m = jnp.broadcast_to(_expand(jnp.asarray(mask, jnp.float32), x0.ndim), x0.shape)
  return jnp.sum(err * m, axis=axes) / jnp.maximum(jnp.sum(m, axis=axes), 1.0)


# --- training timestep sampling ---------------------------------------------------------------------

def sigma_cdf(sigma, *, method: str = "uniform", shift: float = DEFAULT_SHIFT, mean: float = 0.0,
              std: float = 1.0):
  """CDF F(sigma) of the training distribution `method` (what `sample_sigmas` inverts); jnp, fp32."""
  sigma = jnp.asarray(sigma, jnp.float32)
  if method == "uniform":
    return jnp.clip(sigma, 0.0, 1.0)
  if method == "shifted":
    return jnp.clip(unshift_sigma(sigma, shift), 0.0, 1.0)
  if method == "logit_normal":
    logit = jnp.log(sigma) - jnp.log1p(-sigma)
    return special.ndtr((logit - mean) / std)
  raise ValueError(f"method: expected one of {METHODS}, got {method!r}")


def _inverse_cdf(u, method: str, shift: float, mean: float, std: float):
  if method == "uniform":
    return u
  if method == "shifted":
    return shift_sigma(u, shift)
  return jax.nn.sigmoid(mean + std * special.ndtri(u))


def sample_sigmas(key, batch_size: int, *, method: str = "shifted", shift: float = DEFAULT_SHIFT,
                  mean: float = 0.0, std: float = 1.0, num_frames: int | None = None,
                  chunk_size: int | None = None, t_range: tuple[float, float] | None = None,
                  num_train_timesteps: int = NUM_TRAIN_TIMESTEPS):
  """Training noise levels sigma in [0, 1], fp32 (the model timestep is `sigma_to_t(sigma)`).

  key: a typed key (`jax.random.key`).
  batch_size: B. Without `num_frames` the result is [B] (one sigma per sample).
  num_frames, chunk_size: with both, [B, num_frames]: one sigma per chunk of `chunk_size` latent frames
    (the last chunk may be shorter), repeated over the chunk's frames. Both static.
  method: "uniform", "logit_normal" (mean, std of the logit) or "shifted" (uniform, then Wan's shift).
  t_range: optional (t_lo, t_hi) in model timesteps: the distribution truncated to
    t_lo / 1000 <= sigma <= t_hi / 1000, e.g. (900, 1000) for A14B's high-noise expert.
  """
  if not isinstance(key, jax.Array) or not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
    raise ValueError(f"key: expected a typed key from jax.random.key, got {getattr(key, 'dtype', type(key))}")
  if not is_int(batch_size) or batch_size < 1:
    raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
  if method not in METHODS:
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
  shift = _check_shift(shift)
  if method == "logit_normal" and not std > 0:
    raise ValueError(f"std: expected > 0 for logit_normal, got {std!r}")
  if (num_frames is None) != (chunk_size is None):
    raise ValueError(f"num_frames, chunk_size: expected both or neither, got {num_frames!r}, {chunk_size!r}")
  if num_frames is not None:
    for name, value in (("num_frames", num_frames), ("chunk_size", chunk_size)):
      if not is_int(value) or value < 1:
        raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
  u_lo, u_hi = 0.0, 1.0
  if t_range is not None:
    t_lo, t_hi = (float(v) for v in t_range)
    if not 0.0 <= t_lo < t_hi <= num_train_timesteps:
      raise ValueError(f"t_range: expected 0 <= t_lo < t_hi <= {num_train_timesteps}, got {t_range!r}")
    cdf = lambda t: float(sigma_cdf(t / num_train_timesteps, method=method, shift=shift, mean=mean, std=std))
    with jax.ensure_compile_time_eval():  # constants, also when called under jit
      u_lo, u_hi = cdf(t_lo), cdf(t_hi)

  shape = (batch_size,) if num_frames is None else (batch_size, -(-num_frames // chunk_size))
  u = jax.random.uniform(key, shape, jnp.float32, minval=u_lo, maxval=u_hi)
  if method == "logit_normal":
    # ndtri(0) = -inf; keep u inside (0, 1) so sigma stays finite (sigmoid maps to [0, 1] anyway).
    u = jnp.clip(u, 1e-7, 1.0 - 1e-7)
  sigma = _inverse_cdf(u, method, shift, mean, std).astype(jnp.float32)
  if num_frames is not None:
    sigma = jnp.repeat(sigma, chunk_size, axis=1, total_repeat_length=shape[1] * chunk_size)[:, :num_frames]
  return sigma


# --- inference grids --------------------------------------------------------------------------------

class Schedule(NamedTuple):
  """An inference grid: `sigmas[n + 1]` (float32, decreasing, last 0) and `timesteps[n]` (float32, the
  value the model sees at step i). Host numpy arrays, so samplers can split steps statically."""
  sigmas: np.ndarray
  timesteps: np.ndarray

  @property
  def num_steps(self) -> int:
    return len(self.timesteps)


def inference_schedule(num_steps: int, shift: float = DEFAULT_SHIFT, *, grid: str = "wan",
                       num_train_timesteps: int = NUM_TRAIN_TIMESTEPS) -> Schedule:
  """The sampling grid of n = `num_steps` steps (module docstring: "wan", "wan_exact", "diffusers",
  "diffusers_euler")."""
  if not is_int(num_steps) or num_steps < 1:
    raise ValueError(f"num_steps: expected an integer >= 1, got {num_steps!r}")
  shift = _check_shift(shift)
  n, big_n = int(num_steps), int(num_train_timesteps)
  if grid in ("wan", "wan_exact"):
    sigma_max = float(np.float32(1.0 - 1.0 / big_n))
    sigmas = shift_sigma(np.linspace(sigma_max, 0.0, n + 1)[:-1], shift)
    # "wan_exact": the same sigmas, t = 1000 sigma untruncated, so a network that predicts the clean sample
    # (models/world.py) converts it to the velocity at the sampler's own sigma.
    timesteps = (sigmas * big_n).astype(np.int64) if grid == "wan" else sigmas * big_n
  elif grid == "diffusers":
    sigmas = shift_sigma(np.linspace(1.0, 1.0 / big_n, n + 1)[:-1], shift)
    if abs(sigmas[0] - 1.0) < 1e-6:
      sigmas[0] -= 1e-6
    timesteps = (sigmas * big_n).astype(np.int64)
  elif grid == "diffusers_euler":
    # diffusers shifts its float32 training sigmas at construction, spans the inference grid between
    # the shifted extremes (in timestep units) and then shifts that grid once more.
    sigma_min = float(shift_sigma(np.float32(1.0 / big_n), shift))
    sigmas = shift_sigma(np.linspace(1.0 * big_n, sigma_min * big_n, n) / big_n, shift).astype(np.float32)
    timesteps = sigmas * np.float32(big_n)
  else:
    raise ValueError(f"grid: expected one of {GRIDS}, got {grid!r}")
  sigmas = np.concatenate([sigmas, [0.0]]).astype(np.float32)
  return Schedule(sigmas=sigmas, timesteps=np.asarray(timesteps, np.float32))


def num_high_noise_steps(schedule: Schedule, boundary: float) -> int:
  """Steps routed to the high-noise expert (t >= boundary; Wan2.2's MoE switch, e.g. 900 for I2V-A14B)."""
  return int(np.sum(np.asarray(schedule.timesteps) >= boundary))
