"""Tests for hydra0_jax.diffusion.schedule (paper Eq. flow_matching_objective; notes motion_conditioning.md §3.6).

References: Wan's published 40-step / shift-5 timesteps (the notes, from `FlowUniPCMultistepScheduler`),
numpy float64 written here from the equations, diffusers' `UniPCMultistepScheduler` and
`FlowMatchEulerDiscreteScheduler` (torch CPU), and analytic CDFs for the training timestep samplers
(Kolmogorov-Smirnov and moments).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from hydra0_jax.diffusion import schedule

# Wan2.2 I2V-A14B, 40 steps, shift 5 (notes §3.3): the 15 high-noise steps, then the last three.
WAN_40_HIGH = [999, 994, 989, 983, 978, 972, 965, 959, 952, 944, 937, 929, 920, 911, 902]
WAN_40_NEXT, WAN_40_TAIL = 892, [288, 208, 113]


def np_shift(sigma, s):
  return s * sigma / (1.0 + (s - 1.0) * sigma)


def np_wan_grid(n, s):
  """Wan's grid from its description: linspace(0.999 as float32, 0, n + 1)[:-1], shifted, t = int(1000 sigma)."""
  sigma = np_shift(np.linspace(float(np.float32(0.999)), 0.0, n + 1)[:-1], s)
  return np.append(sigma, 0.0), np.floor(1000.0 * sigma)


# --- inference grids ---------------------------------------------------------------------------------

def test_wan_grid_matches_published_timesteps_and_numpy():
  grid = schedule.inference_schedule(40, 5.0)
  ref_sigmas, ref_t = np_wan_grid(40, 5.0)
  assert grid.sigmas.shape == (41,) and grid.timesteps.shape == (40,) and grid.num_steps == 40
  np.testing.assert_allclose(grid.sigmas, ref_sigmas, rtol=1e-7, atol=0)
  np.testing.assert_array_equal(grid.timesteps, ref_t)
  assert list(grid.timesteps[:15].astype(int)) == WAN_40_HIGH
  assert int(grid.timesteps[15]) == WAN_40_NEXT and list(grid.timesteps[-3:].astype(int)) == WAN_40_TAIL
  assert grid.sigmas[-1] == 0.0 and np.all(np.diff(grid.sigmas) < 0)
  # A14B's MoE switch at t = 900: 15 high-noise, 25 low-noise steps, the switch at sigma ~ 0.893.
  assert schedule.num_high_noise_steps(grid, 900) == 15
  assert abs(grid.sigmas[15] - 0.893) < 1e-3
  # T2V-A14B (shift 12, boundary 875): 26 high + 14 low (notes §3.3).
  assert schedule.num_high_noise_steps(schedule.inference_schedule(40, 12.0), 875) == 26


@pytest.mark.parametrize("n", [1, 4, 40, 50])
@pytest.mark.parametrize("shift", [1.0, 3.0, 5.0])
def test_grids_match_diffusers(n, shift):
  pytest.importorskip("torch")
  diffusers = pytest.importorskip("diffusers")
  FlowMatchEulerDiscreteScheduler = diffusers.FlowMatchEulerDiscreteScheduler
  UniPCMultistepScheduler = diffusers.UniPCMultistepScheduler

  unipc = UniPCMultistepScheduler(use_flow_sigmas=True, flow_shift=shift, prediction_type="flow_prediction")
  unipc.set_timesteps(n)
  ours = schedule.inference_schedule(n, shift, grid="diffusers")
  np.testing.assert_array_equal(ours.sigmas, unipc.sigmas.numpy())
  np.testing.assert_array_equal(ours.timesteps, unipc.timesteps.numpy())
  assert ours.sigmas[0] < 1.0

  # Wan's scheduler is diffusers' UniPC fed Wan's unshifted grid (it shifts what it is given).
  wan_unshifted = np.linspace(float(np.float32(0.999)), 0.0, n + 1)[:-1]
  unipc.set_timesteps(sigmas=wan_unshifted)
  ours = schedule.inference_schedule(n, shift, grid="wan")
  np.testing.assert_array_equal(ours.sigmas, unipc.sigmas.numpy())
  np.testing.assert_array_equal(ours.timesteps, unipc.timesteps.numpy())

  euler = FlowMatchEulerDiscreteScheduler(shift=shift)
  euler.set_timesteps(n)
  ours = schedule.inference_schedule(n, shift, grid="diffusers_euler")
  np.testing.assert_array_equal(ours.sigmas, euler.sigmas.numpy())
  np.testing.assert_array_equal(ours.timesteps, euler.timesteps.numpy())


def test_shift_inverse_and_identity():
  sigma = np.linspace(0.0, 1.0, 101)
  np.testing.assert_allclose(schedule.shift_sigma(sigma, 1.0), sigma, atol=1e-15)
  np.testing.assert_allclose(schedule.unshift_sigma(schedule.shift_sigma(sigma, 5.0), 5.0), sigma, atol=1e-12)
  np.testing.assert_allclose(schedule.shift_sigma(sigma, 5.0), np_shift(sigma, 5.0), atol=1e-15)
  # jnp in, jnp out (usable inside jit).
  out = jax.jit(lambda s: schedule.shift_sigma(s, 5.0))(jnp.asarray(sigma, jnp.float32))
  np.testing.assert_allclose(np.asarray(out), np_shift(sigma, 5.0), atol=1e-6)
  assert schedule.sigma_to_t(0.25) == 250.0 and schedule.t_to_sigma(900.0) == 0.9


def test_schedule_errors():
  with pytest.raises(ValueError, match="num_steps"):
    schedule.inference_schedule(0)
  with pytest.raises(ValueError, match="grid"):
    schedule.inference_schedule(4, grid="karras")
  with pytest.raises(ValueError, match="shift"):
    schedule.inference_schedule(4, shift=0.0)


# --- noising, target, loss ---------------------------------------------------------------------------

def test_add_noise_target_and_loss_match_numpy():
  rng = np.random.default_rng(0)
  x0, eps, v = (rng.normal(size=(2, 3, 4, 4, 5)) for _ in range(3))
  sigma_b = rng.uniform(size=2)
  sigma_bt = rng.uniform(size=(2, 3))
  np.testing.assert_allclose(schedule.add_noise(x0, eps, sigma_b),
                             (1 - sigma_b[:, None, None, None, None]) * x0
                             + sigma_b[:, None, None, None, None] * eps, atol=1e-6)
  xt = schedule.add_noise(x0, eps, sigma_bt)
  np.testing.assert_allclose(xt, (1 - sigma_bt[..., None, None, None]) * x0
                             + sigma_bt[..., None, None, None] * eps, atol=1e-6)
  # The target is the sigma-derivative of x_t.
  d = 1e-3
  fd = (np.asarray(schedule.add_noise(x0, eps, sigma_bt + d), np.float64)
        - np.asarray(schedule.add_noise(x0, eps, sigma_bt - d), np.float64)) / (2 * d)
  np.testing.assert_allclose(fd, schedule.velocity_target(x0, eps), atol=2e-3)

  se = (v - (eps - x0)) ** 2
  loss = schedule.flow_matching_loss(v, x0, eps)
  assert loss.dtype == jnp.float32
  np.testing.assert_allclose(loss, se.mean(), rtol=1e-5)
  weights = rng.uniform(size=(2, 3))
  np.testing.assert_allclose(schedule.flow_matching_loss(v, x0, eps, weights=weights),
                             (se * weights[..., None, None, None]).mean(), rtol=1e-5)
  mask = np.array([[0, 1, 1], [1, 1, 0]], bool)
  expected = se[mask].mean()
  np.testing.assert_allclose(schedule.flow_matching_loss(v, x0, eps, mask=mask), expected, rtol=1e-5)
  np.testing.assert_allclose(schedule.flow_matching_loss(v, x0, eps, weights=weights, mask=mask),
                             (se * weights[..., None, None, None])[mask].mean(), rtol=1e-5)
  assert float(schedule.flow_matching_loss(v, x0, eps, mask=np.zeros((2,)))) == 0.0
  # Per sample: each sample's own masked mean (what the trainer logs), in float64 by hand.
  per_sample = schedule.flow_matching_loss(v, x0, eps, weights=weights, mask=mask, per_sample=True)
  weighted = se * weights[..., None, None, None]
  np.testing.assert_allclose(per_sample, [weighted[i][mask[i]].mean() for i in range(2)], rtol=1e-5)
  np.testing.assert_allclose(schedule.flow_matching_loss(v, x0, eps, per_sample=True),
                             se.reshape(2, -1).mean(axis=1), rtol=1e-5)
  # bf16 predictions are compared in fp32.
  loss_bf16 = schedule.flow_matching_loss(jnp.asarray(v, jnp.bfloat16), x0, eps)
  assert loss_bf16.dtype == jnp.float32
  with pytest.raises(ValueError, match="mask"):
    schedule.flow_matching_loss(v, x0, eps, mask=np.ones((3,)))
  with pytest.raises(ValueError, match="sigma"):
    schedule.add_noise(x0, eps, np.ones((2, 4)))


# --- training timestep sampling ----------------------------------------------------------------------

def np_cdf(method, sigma, shift=5.0, mean=0.0, std=1.0):
  sigma = np.asarray(sigma, np.float64)
  if method == "uniform":
    return np.clip(sigma, 0, 1)
  if method == "shifted":  # P(shift(U) <= s) = P(U <= s / (shift - (shift - 1) s))
    return np.clip(sigma / (shift - (shift - 1) * sigma), 0, 1)
  with np.errstate(divide="ignore"):
    return stats.norm.cdf((np.log(sigma) - np.log1p(-sigma) - mean) / std)


METHOD_CASES = [("uniform", {}), ("shifted", {"shift": 5.0}), ("shifted", {"shift": 3.0}),
                ("logit_normal", {"mean": 0.0, "std": 1.0}), ("logit_normal", {"mean": -0.5, "std": 0.8})]


@pytest.mark.parametrize("method,kw", METHOD_CASES)
def test_sample_sigmas_distribution(method, kw):
  n = 20_000
  sigma = np.asarray(schedule.sample_sigmas(jax.random.key(1), n, method=method, **kw), np.float64)
  assert sigma.shape == (n,) and np.all((sigma >= 0) & (sigma <= 1))
  cdf = lambda s: np_cdf(method, s, **kw)
  assert stats.kstest(sigma, cdf).pvalue > 1e-3
  # Moments against the analytic law (mean and variance by quadrature of 1 - F).
  m1 = integrate.quad(lambda s: 1 - cdf(s), 0, 1)[0]
  m2 = integrate.quad(lambda s: 2 * s * (1 - cdf(s)), 0, 1)[0]
  assert abs(sigma.mean() - m1) < 5 * np.sqrt((m2 - m1 ** 2) / n)
  assert abs(sigma.var() - (m2 - m1 ** 2)) < 0.1 * (m2 - m1 ** 2)
  # The library's own CDF agrees with the numpy one.
  grid = np.linspace(0.01, 0.99, 50)
  np.testing.assert_allclose(schedule.sigma_cdf(grid, method=method, **kw), cdf(grid), atol=1e-5)


@pytest.mark.parametrize("method,kw", [("shifted", {"shift": 5.0}), ("logit_normal", {"mean": 0.3, "std": 1.2}),
                                       ("uniform", {})])
@pytest.mark.parametrize("t_range", [(900.0, 1000.0), (0.0, 900.0), (200.0, 600.0)])
def test_sample_sigmas_truncated_range(method, kw, t_range):
  n = 10_000
  sigma = np.asarray(schedule.sample_sigmas(jax.random.key(2), n, method=method, t_range=t_range, **kw),
                     np.float64)
  lo, hi = t_range[0] / 1000, t_range[1] / 1000
  assert np.all((sigma >= lo - 1e-6) & (sigma <= hi + 1e-6))
  f_lo, f_hi = np_cdf(method, lo, **kw), np_cdf(method, hi, **kw)
  truncated = lambda s: (np.clip(np_cdf(method, s, **kw), f_lo, f_hi) - f_lo) / (f_hi - f_lo)
  assert stats.kstest(sigma, truncated).pvalue > 1e-3


def test_sample_sigmas_per_chunk():
  sigma = np.asarray(schedule.sample_sigmas(jax.random.key(3), 64, num_frames=10, chunk_size=3))
  assert sigma.shape == (64, 10)
  chunks = [(0, 3), (3, 6), (6, 9), (9, 10)]  # the last chunk is shorter
  for a, b in chunks:
    assert np.all(sigma[:, a:b] == sigma[:, a:a + 1])
  firsts = sigma[:, [a for a, _ in chunks]]
  assert np.all(np.abs(np.diff(firsts, axis=1)) > 0)  # independent draws per chunk
  # The per-chunk draws follow the same law as per-sample ones.
  assert stats.kstest(firsts.ravel(), lambda s: np_cdf("shifted", s)).pvalue > 1e-3
  # Deterministic in the key, different across keys; jit-able with static sizes.
  again = schedule.sample_sigmas(jax.random.key(3), 64, num_frames=10, chunk_size=3)
  np.testing.assert_array_equal(sigma, again)
  other = np.asarray(schedule.sample_sigmas(jax.random.key(4), 64, num_frames=10, chunk_size=3))
  assert not np.allclose(sigma, other)
  jitted = jax.jit(lambda k: schedule.sample_sigmas(k, 64, num_frames=10, chunk_size=3))
  np.testing.assert_array_equal(jitted(jax.random.key(3)), sigma)


def test_sample_sigmas_errors():
  with pytest.raises(ValueError, match="key"):
    schedule.sample_sigmas(jax.random.PRNGKey(0), 4)
  with pytest.raises(ValueError, match="method"):
    schedule.sample_sigmas(jax.random.key(0), 4, method="beta")
  with pytest.raises(ValueError, match="chunk_size"):
    schedule.sample_sigmas(jax.random.key(0), 4, num_frames=8)
  with pytest.raises(ValueError, match="t_range"):
    schedule.sample_sigmas(jax.random.key(0), 4, t_range=(900, 800))
