"""The world model spec (models/world.py): every condition at init equals its backbone, bf16 compute
tracks fp32, and the conditioned DiT sharded over 8 fake devices (fsdp, fsdp_cp) equals the unsharded one."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax import parallel
from hydra0_jax.models import conditioning, configs, dit, world

C = 12
BASE = configs.DiTConfig(in_channels=C, out_channels=C, dim=32, ffn_dim=64, num_heads=4, num_layers=2,
                         text_dim=16, text_len=8, dtype="float32", attention="xla")


def _backbone(condition):
  extra = conditioning.I2V_MASK_CHANNELS + C if condition == "i2v" else 0
  return dataclasses.replace(BASE, in_channels=C + extra)


# Random inputs and parameter perturbations are drawn in numpy: on CPU every jax.random draw of a new shape is
# its own compile (~0.5 s, ~5 s for rank >= 4), and these tests draw dozens of shapes.
def _inputs(seed, b=2, k=3, n=8):
  rng = np.random.default_rng(seed)
  normal = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)  # noqa: E731
  x0 = normal(b, k, 4, 4, C)
  batch = dict(latent_tracks=jnp.asarray(rng.uniform(-0.9, 0.9, (b, k, n, 2)), jnp.float32),
               latent_visible=jnp.asarray(rng.random((b, k, n)) < 0.8), actions=normal(b, 1 + 4 * (k - 1), 20))
  context = normal(b, 5, 16)
  t = jnp.array([[0.0, 700.0, 700.0], [0.0, 300.0, 300.0]])[:b]
  return x0, batch, context, t


def _noise(params, seed, scale=0.05):
  """Per leaf of `params` (concrete or abstract): numpy noise for every nnx.Param, None for other variables."""
  rng = np.random.default_rng(seed)
  return [scale * rng.standard_normal(v.shape).astype(v.dtype) if isinstance(v, nnx.Param) else None
          for _, v in nnx.to_flat_state(params)]


def _perturbed(params, noise):
  return nnx.from_flat_state([(p, v.replace(v.get_value() + n)) if n is not None else (p, v)
                              for (p, v), n in zip(nnx.to_flat_state(params), noise)])


def _randomise(params, seed, scale=0.05):
  """Every float leaf perturbed: zero-initialised heads and adapters become live (a trained model)."""
  return _perturbed(jax.tree.map(np.asarray, params), _noise(params, seed, scale))


def _velocity(model, params, x0, batch, context, t):
  cond = world.conditions(model, x0, batch)
  noisy = x0 + 0.5  # any input; the frames are not pinned here
  return world.velocity(model, params, noisy, t, context, cond)


@pytest.mark.parametrize("condition", ["side_input", "side_concat", "i2v", "native_action"])
def test_condition_is_the_identity_at_init_and_live_after_training(condition):
  model = world.WorldModel(_backbone(condition), condition=condition, latent_channels=C, lora_spec=None)
  # A pretrained-like backbone (non-zero head), then the world model built on it: adapters start at zero,
  # side concat's new patch-embedding rows are zero.
  pretrained = _randomise(dit.init_params(model.backbone, jax.random.key(0)), 2)
  params = world.init_params(model, jax.random.key(1), backbone=pretrained)
  x0, batch, context, t = _inputs(1)
  v = _velocity(model, params, x0, batch, context, t)
  noisy = x0 + 0.5
  if condition == "i2v":
    # The I2V condition is input, not an adapter: compare with the condition built in numpy from M, g.
    m, g = world.motion(model, x0[:, 0], batch["latent_tracks"], batch["latent_visible"])
    pristine = np.concatenate([np.asarray(x0[:, :1]), np.zeros_like(np.asarray(x0[:, 1:]))], axis=1)
    later = np.arange(x0.shape[1])[None, :, None, None] > 0
    latent = np.where(later[..., None], np.asarray(m) + (1 - np.asarray(g)[..., None]) * pristine, pristine)
    mask = np.where(later, np.asarray(g), 1.0)[..., None].repeat(4, -1)
    ref = dit.apply(model.backbone, pretrained, jnp.asarray(np.concatenate([np.asarray(noisy), mask, latent], -1),
                                                            jnp.float32), t, context)
  else:  # the pretrained backbone alone, unwidened and without the adapter
    ref = dit.apply(model.backbone, pretrained, noisy, t, context)
  np.testing.assert_allclose(np.asarray(v), np.asarray(ref), rtol=1e-5, atol=1e-5)
  if condition != "i2v":  # once the adapter (or the new rows) are trained, the condition matters
    trained = _randomise(params, 3)
    blank = {**batch, "actions": batch["actions"] * 0, "latent_visible": batch["latent_visible"] & False}
    assert not np.allclose(np.asarray(_velocity(model, trained, x0, batch, context, t)),
                           np.asarray(_velocity(model, trained, x0, blank, context, t)), atol=1e-4)


@pytest.mark.parametrize("condition", ["side_input", "native_action"])
def test_bf16_compute_tracks_fp32(condition):
  model32 = world.WorldModel(BASE, condition=condition, latent_channels=C, lora_spec=None)
  model16 = world.WorldModel(dataclasses.replace(BASE, dtype="bfloat16"), condition=condition, latent_channels=C,
                             lora_spec=None)
  params = _randomise(world.init_params(model32, jax.random.key(0)), 4)
  x0, batch, context, t = _inputs(5)
  v32 = np.asarray(_velocity(model32, params, x0, batch, context, t))
  v16 = np.asarray(_velocity(model16, params, x0, batch, context, t))
  assert v16.dtype == np.float32  # the velocity comes back in fp32 whatever the compute dtype
  rel = np.linalg.norm(v16 - v32) / np.linalg.norm(v32)
  assert rel < 3e-2, rel


@pytest.mark.parametrize("preset, shape", [("fsdp", dict(fsdp=8)), ("fsdp_cp", dict(fsdp=2, context=4))])
def test_sharded_conditioned_dit_equals_unsharded(preset, shape):
  model = world.WorldModel(BASE, condition="side_input", latent_channels=C, lora_spec=None)
  x0, batch, context, t = _inputs(6)
  mesh = parallel.make_mesh(shape)
  key = jax.random.key(7)
  noise = _noise(jax.eval_shape(lambda k: world.init_params(model, k), key), 7)  # an input of the sharded init
  params = parallel.init_sharded(lambda k, n: _perturbed(world.init_params(model, k), n), key, noise, mesh=mesh,
                                 rules=preset)
  assert any(not s.is_fully_replicated for s in jax.tree.leaves(jax.tree.map(lambda x: x.sharding, params)))
  ref = _velocity(model, jax.device_get(params), x0, batch, context, t)
  with parallel.use_rules(mesh, preset):
    got = jax.jit(lambda p: _velocity(model, p, x0, batch, context, t),
                  compiler_options={"xla_backend_optimization_level": 0})(params)  # faster CPU compiles
  np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=2e-5, atol=2e-5)


def test_warp_prior_implies_no_change_for_tracks_that_do_not_move():
  # Dense tracks that stay put (a static scene under flow mode "all") must imply exactly zero change: the
  # splat of the features at their own positions is a blurred copy of Z_0, not Z_0 (the uncorrected
  # M - g Z_0 was not zero there). Tracks that move imply a change where they go and where they left.
  model = world.WorldModel(backbone=BASE, latent_channels=C, target="change", prediction="sample", prior="warp")
  x0, batch, _, _ = _inputs(3, n=48)
  still = jnp.broadcast_to(batch["latent_tracks"][:, :1], batch["latent_tracks"].shape)
  visible = jnp.ones(batch["latent_visible"].shape, bool)
  m, g = world.motion(model, x0[:, 0], still, visible)
  replaced = np.asarray(m, np.float64) - np.asarray(g, np.float64)[..., None] * np.asarray(x0[:, :1], np.float64)
  assert np.abs(replaced[:, 0]).max() > 1e-2  # the splat alone is not the first frame
  prior = np.asarray(world.conditions(model, x0, {"latent_tracks": still, "latent_visible": visible})["prior"])
  np.testing.assert_allclose(prior, 0.0, atol=1e-6)
  moved = still.at[:, 1:].add(0.3)
  prior = np.asarray(world.conditions(model, x0, {"latent_tracks": moved, "latent_visible": visible})["prior"])
  np.testing.assert_allclose(prior[:, 0], 0.0, atol=1e-6)
  assert np.abs(prior[:, 1:]).max() > 1e-2
