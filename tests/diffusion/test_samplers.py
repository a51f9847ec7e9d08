"""Tests for hydra0_jax.diffusion.samplers (Euler and UniPC flow samplers; notes motion_conditioning.md §3.3, §3.6).

References: diffusers' `UniPCMultistepScheduler(use_flow_sigmas=True, prediction_type="flow_prediction")`
and `FlowMatchEulerDiscreteScheduler` stepped in torch on a random MLP velocity field mirrored from numpy
(and Wan's grid fed to the same UniPC, which is Wan's `FlowUniPCMultistepScheduler`); the exact flow of
a Gaussian data law (a linear, time-dependent velocity field) for convergence orders; numpy loops for
guidance, the two-expert routing and per-chunk sampling.
"""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.diffusion import samplers, schedule

DIM = 6
# The parity references need the `parity` extra (torch CPU + diffusers); those tests skip without it.
HAVE_DIFFUSERS = all(importlib.util.find_spec(m) is not None for m in ("torch", "diffusers"))


class MLPField:
  """v(x, t) = tanh([x, t / 1000] W1) W2 + 0.1 x A, per row of x [B, D]; the same weights in numpy/jnp/torch."""

  def __init__(self, seed):
    rng = np.random.default_rng(seed)
    self.w1 = (rng.normal(size=(DIM + 1, 16)) * 0.5).astype(np.float32)
    self.w2 = (rng.normal(size=(16, DIM)) * 0.5).astype(np.float32)
    self.a = (rng.normal(size=(DIM, DIM)) * 0.1).astype(np.float32)

  def jax(self, x, t):
    h = jnp.tanh(jnp.concatenate([x, t[:, None] / 1000.0], axis=1) @ self.w1)
    return h @ self.w2 + x @ self.a

  def torch(self, x, t):
    import torch
    w1, w2, a = (torch.from_numpy(w) for w in (self.w1, self.w2, self.a))
    h = torch.tanh(torch.cat([x, t.float().expand(x.shape[0])[:, None] / 1000.0], dim=1) @ w1)
    return h @ w2 + x @ a


def diffusers_unipc(pick_field, x, n, shift, *, wan_grid, disable_corrector=(), order=2):
  """diffusers' step loop; pick_field(t) -> (torch velocity fn) lets the model change per step (experts)."""
  torch = pytest.importorskip("torch")
  UniPCMultistepScheduler = pytest.importorskip("diffusers").UniPCMultistepScheduler

  sch = UniPCMultistepScheduler(use_flow_sigmas=True, flow_shift=shift, prediction_type="flow_prediction",
                                disable_corrector=list(disable_corrector), solver_order=order)
  if wan_grid:
    sch.set_timesteps(sigmas=np.linspace(float(np.float32(0.999)), 0.0, n + 1)[:-1])
  else:
    sch.set_timesteps(n)
  x = torch.from_numpy(x)
  trajectory = []
  for t in sch.timesteps:
    x = sch.step(pick_field(float(t))(x, t), t, x).prev_sample
    trajectory.append(x.numpy())
  return np.stack(trajectory)


@pytest.fixture(scope="module")
def x_start():
  return np.random.default_rng(0).normal(size=(3, DIM)).astype(np.float32)


@pytest.mark.parametrize("n", [1, 2, 5, 40])
@pytest.mark.parametrize("wan_grid", [False, True])
def test_unipc_trajectory_matches_diffusers(x_start, n, wan_grid):
  field = MLPField(1)
  ref = diffusers_unipc(lambda t: field.torch, x_start, n, 5.0, wan_grid=wan_grid)
  grid = schedule.inference_schedule(n, 5.0, grid="wan" if wan_grid else "diffusers")
  out, traj = jax.jit(lambda x: samplers.unipc(field.jax, x, grid, return_trajectory=True))(x_start)
  assert traj.shape == (n,) + x_start.shape
  scale = np.abs(ref).max()
  np.testing.assert_allclose(np.asarray(traj), ref, atol=1e-5 * scale)
  np.testing.assert_allclose(np.asarray(out), ref[-1], atol=1e-5 * scale)


def test_unipc_options_match_diffusers(x_start):
  field = MLPField(2)
  ref = diffusers_unipc(lambda t: field.torch, x_start, 8, 5.0, wan_grid=True, disable_corrector=(0, 3))
  out = samplers.unipc(field.jax, x_start, schedule.inference_schedule(8, 5.0), disable_corrector=(0, 3))
  np.testing.assert_allclose(np.asarray(out), ref[-1], atol=1e-5 * np.abs(ref).max())
  plain = samplers.unipc(field.jax, x_start, schedule.inference_schedule(8, 5.0))
  assert np.abs(np.asarray(plain) - ref[-1]).max() > 1e-4  # the option changes the result
  ref1 = diffusers_unipc(lambda t: field.torch, x_start, 8, 5.0, wan_grid=False, order=1)
  out1 = samplers.unipc(field.jax, x_start, schedule.inference_schedule(8, 5.0, grid="diffusers"), order=1)
  np.testing.assert_allclose(np.asarray(out1), ref1[-1], atol=1e-5 * np.abs(ref1).max())


@pytest.mark.parametrize("n", [1, 3, 20])
def test_euler_matches_diffusers(x_start, n):
  torch = pytest.importorskip("torch")
  FlowMatchEulerDiscreteScheduler = pytest.importorskip("diffusers").FlowMatchEulerDiscreteScheduler

  field = MLPField(3)
  sch = FlowMatchEulerDiscreteScheduler(shift=5.0)
  sch.set_timesteps(n)
  x = torch.from_numpy(x_start)
  ref = []
  for t in sch.timesteps:
    x = sch.step(field.torch(x, t), t, x).prev_sample
    ref.append(x.numpy())
  grid = schedule.inference_schedule(n, 5.0, grid="diffusers_euler")
  out, traj = samplers.euler(field.jax, x_start, grid, return_trajectory=True)
  np.testing.assert_allclose(np.asarray(traj), np.stack(ref), atol=1e-5 * np.abs(ref).max())


# --- convergence on the exact flow of Gaussian data --------------------------------------------------

MU, TAU = 0.7, 0.5  # data x0 ~ N(MU, TAU^2) per coordinate


def gaussian_velocity(x, t):
  """E[eps - x0 | x_sigma] for x0 ~ N(MU, TAU^2): linear in x, with variance V = (1-s)^2 TAU^2 + s^2."""
  s = (t / 1000.0).reshape(t.shape + (1,) * (x.ndim - t.ndim))
  var = (1 - s) ** 2 * TAU ** 2 + s ** 2
  return -MU + (s - (1 - s) * TAU ** 2) / var * (x - (1 - s) * MU)


def gaussian_flow_at_zero(x, s0):
  """The exact ODE solution from sigma s0 to 0: x(s) = (1-s) MU + sqrt(V(s)/V(s0)) (x - (1-s0) MU)."""
  s0 = np.float64(s0)
  var0 = (1 - s0) ** 2 * TAU ** 2 + s0 ** 2
  return MU + TAU / np.sqrt(var0) * (np.asarray(x, np.float64) - (1 - s0) * MU)


def solve_errors(sampler, x, steps, **kw):
  errors = []
  for n in steps:
    sigmas = np.linspace(0.999, 0.0, n + 1).astype(np.float32)  # shift 1: resolves the whole range
    out = np.asarray(sampler(gaussian_velocity, x, sigmas, **kw), np.float64)
    errors.append(np.abs(out - gaussian_flow_at_zero(x, sigmas[0])).max())
  return np.array(errors)


def test_convergence_orders(x_start):
  steps = [16, 32, 64]
  e_euler = solve_errors(samplers.euler, x_start, steps)
  e_unipc = solve_errors(samplers.unipc, x_start, steps)
  order_euler = np.log2(e_euler[:-1] / e_euler[1:])
  order_unipc = np.log2(e_unipc[:-1] / e_unipc[1:])
  assert np.all(np.abs(order_euler - 1.0) < 0.15), order_euler
  assert order_unipc[-1] > 1.8, order_unipc
  assert np.all(e_unipc < e_euler / 3), (e_unipc, e_euler)
  # The first-order UniPC (predictor + corrector) sits in between.
  e_unipc1 = solve_errors(samplers.unipc, x_start, steps, order=1)
  assert np.all(e_unipc < e_unipc1) and np.all(e_unipc1 < e_euler)


# --- guidance ----------------------------------------------------------------------------------------

def test_guidance_combination(x_start):
  cond, uncond = MLPField(4), MLPField(5)
  t = jnp.full((3,), 500.0)
  for g in (0.0, 1.0, 3.5):
    v = samplers.guided(cond.jax, uncond.jax, g)(x_start, t)
    v_c, v_u = np.asarray(cond.jax(x_start, t)), np.asarray(uncond.jax(x_start, t))
    np.testing.assert_allclose(np.asarray(v), v_u + g * (v_c - v_u), atol=1e-5)
  assert samplers.guided(cond.jax, uncond.jax, 1.0) == cond.jax  # one model call per step (same fn)
  assert samplers.guided(cond.jax, None, 3.5) == cond.jax
  # A traced scale works too, and Euler with guidance equals a numpy Euler loop on the combined field.
  grid = schedule.inference_schedule(6, 5.0)
  out = jax.jit(lambda g: samplers.euler(samplers.guided(cond.jax, uncond.jax, g), x_start, grid))(3.5)
  x = x_start.astype(np.float64)
  for i in range(6):
    tt = jnp.full((3,), grid.timesteps[i])
    xf = jnp.asarray(x, jnp.float32)
    v_c, v_u = np.asarray(cond.jax(xf, tt)), np.asarray(uncond.jax(xf, tt))
    x = x + (grid.sigmas[i + 1] - grid.sigmas[i]) * (v_u + 3.5 * (v_c - v_u))
  np.testing.assert_allclose(np.asarray(out), x, atol=1e-4)


# --- two experts -------------------------------------------------------------------------------------

def counting(field, log, name):
  """A velocity fn that records (name, t) at run time, once per executed step (inside scan and jit)."""

  def fn(x, t):
    jax.debug.callback(lambda tt: log.append((name, float(tt[0]))), t, ordered=True)
    return field.jax(x, t)

  return fn


@pytest.mark.parametrize("sampler", ["unipc", "euler"])
def test_two_expert_switch_routes_steps(x_start, sampler):
  high, low = MLPField(6), MLPField(7)
  grid = schedule.inference_schedule(40, 5.0)
  log = []
  experts = samplers.TwoExpert(counting(high, log, "high"), counting(low, log, "low"), boundary=900.0)
  out = jax.jit(lambda x: getattr(samplers, sampler)(experts, x, grid))(x_start)
  jax.block_until_ready(out)
  jax.effects_barrier()
  assert [name for name, _ in log] == ["high"] * 15 + ["low"] * 25
  assert [t for _, t in log] == list(grid.timesteps)
  assert all((t >= 900) == (name == "high") for name, t in log)
  if sampler == "unipc":
    # The solver state carries across the switch: one expert twice equals no switch, and two experts
    # equal diffusers' loop choosing the model per step.
    same = samplers.unipc(samplers.TwoExpert(high.jax, high.jax), x_start, grid)
    np.testing.assert_allclose(np.asarray(same), np.asarray(samplers.unipc(high.jax, x_start, grid)),
                               atol=1e-6)
    if HAVE_DIFFUSERS:
      ref = diffusers_unipc(lambda t: high.torch if t >= 900 else low.torch, x_start, 40, 5.0, wan_grid=True)
      np.testing.assert_allclose(np.asarray(out), ref[-1], atol=1e-5 * np.abs(ref).max())


def test_two_expert_per_expert_guidance(x_start):
  """A14B: each expert has its own cond/uncond pair and scale; steps use the right combination."""
  fields = {k: MLPField(s) for k, s in (("hc", 8), ("hu", 9), ("lc", 10), ("lu", 11))}
  g_high, g_low = 3.5, 2.0
  experts = samplers.TwoExpert(samplers.guided(fields["hc"].jax, fields["hu"].jax, g_high),
                               samplers.guided(fields["lc"].jax, fields["lu"].jax, g_low), boundary=900.0)

  def torch_guided(c, u, g):
    return lambda x, t: u.torch(x, t) + g * (c.torch(x, t) - u.torch(x, t))

  pick = lambda t: (torch_guided(fields["hc"], fields["hu"], g_high) if t >= 900
                    else torch_guided(fields["lc"], fields["lu"], g_low))
  ref = diffusers_unipc(pick, x_start, 12, 5.0, wan_grid=True)
  out = samplers.unipc(experts, x_start, schedule.inference_schedule(12, 5.0))
  np.testing.assert_allclose(np.asarray(out), ref[-1], atol=1e-5 * np.abs(ref).max())


def test_two_expert_needs_a_concrete_schedule(x_start):
  grid = schedule.inference_schedule(4, 5.0)
  experts = samplers.TwoExpert(MLPField(1).jax, MLPField(2).jax)
  with pytest.raises(ValueError, match="concrete"):
    jax.jit(lambda s: samplers.unipc(experts, x_start, s))(grid.sigmas)
  # A single velocity fn is fine with traced sigmas.
  traced = jax.jit(lambda s: samplers.unipc(MLPField(1).jax, x_start, s))(grid.sigmas)
  direct = samplers.unipc(MLPField(1).jax, x_start, grid.sigmas)
  np.testing.assert_allclose(np.asarray(traced), np.asarray(direct), atol=1e-6)


# --- per-frame timesteps and chunk sampling ----------------------------------------------------------

def frame_field(x, t):
  """Latents [B, T, h, w, C]; each frame's velocity depends on its own t and on the mean of all frames."""
  coupling = jnp.mean(x, axis=1, keepdims=True)
  s = (t / 1000.0)[:, :, None, None, None]
  return jnp.tanh(x) * (1.0 - s) - 0.3 * coupling + s


@pytest.mark.parametrize("sampler", ["euler", "unipc"])
def test_chunk_sampling_with_fixed_context(sampler):
  rng = np.random.default_rng(5)
  b, t_frames = 2, 5
  x = rng.normal(size=(b, t_frames, 2, 3, 4)).astype(np.float32)
  mask = np.array([False, False, True, True, False])  # frames 2..3 denoised; 0, 1, 4 clean context
  grid = schedule.inference_schedule(6, 5.0)
  seen = []

  def fn(xx, tt):
    assert tt.shape == (b, t_frames)
    jax.debug.callback(lambda a, c: seen.append((np.asarray(a), np.asarray(c))), tt, xx, ordered=True)
    return frame_field(xx, tt)

  run = getattr(samplers, sampler)
  out = jax.jit(lambda x: run(fn, x, grid, frame_mask=mask))(x)
  jax.effects_barrier()
  out = np.asarray(out)
  np.testing.assert_array_equal(out[:, ~mask], x[:, ~mask])  # context untouched, bit for bit
  assert len(seen) == 6
  for i, (tt, xx) in enumerate(seen):
    np.testing.assert_array_equal(tt[:, mask], grid.timesteps[i])
    np.testing.assert_array_equal(tt[:, ~mask], 0.0)
    np.testing.assert_array_equal(xx[:, ~mask], x[:, ~mask])  # the model always sees the clean context

  # Reference: the same sampler on the chunk alone, its velocity closing over the fixed context.
  def chunk_fn(chunk, tt):
    full = jnp.asarray(x).at[:, 2:4].set(chunk)
    t_full = jnp.zeros((b, t_frames)).at[:, 2:4].set(tt)
    return frame_field(full, t_full)[:, 2:4]

  ref = run(chunk_fn, x[:, 2:4], grid, per_frame=True)
  np.testing.assert_allclose(out[:, 2:4], np.asarray(ref), atol=1e-6)


def test_per_frame_and_per_sample_timestep_shapes():
  x = jnp.zeros((2, 3, 2, 2, 4))
  shapes = []
  fn = lambda xx, tt: (shapes.append(tt.shape), jnp.zeros_like(xx))[1]
  grid = schedule.inference_schedule(2, 5.0)
  samplers.unipc(fn, x, grid)
  samplers.unipc(fn, x, grid, per_frame=True)
  samplers.euler(fn, x, grid, frame_mask=np.array([[1, 0, 1], [0, 1, 1]], bool))
  assert shapes == [(2,), (2, 3), (2, 3)]
  with pytest.raises(ValueError, match="frame_mask"):
    samplers.euler(fn, x, grid, frame_mask=np.ones((4,), bool))


def test_dtype_and_errors(x_start):
  field = MLPField(1)
  grid = schedule.inference_schedule(4, 5.0)
  out = samplers.unipc(field.jax, jnp.asarray(x_start, jnp.bfloat16), grid)
  assert out.dtype == jnp.bfloat16
  with pytest.raises(ValueError, match="order"):
    samplers.unipc(field.jax, x_start, grid, order=3)
  with pytest.raises(ValueError, match="sigmas"):
    samplers.euler(field.jax, x_start, np.array([1.0]))
  with pytest.raises(ValueError, match="velocity_fn"):
    samplers.euler(lambda x, t: x[:, :2], x_start, grid)
