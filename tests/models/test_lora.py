"""models/lora.py: LoRA on the stacked DiT (numpy reference for one Dense), merge / unmerge, and an
optimizer step that touches only the trainable leaves and keeps no state for the frozen ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from hydra0_jax.models import configs, dit, lora
from hydra0_jax.models.layers import Dense
from model_helpers import randomise

CONFIG = configs.CONFIGS["tiny"]
_apply = jax.jit(dit.apply, static_argnums=0)


def _inputs():
  rng = np.random.default_rng(0)
  return (rng.standard_normal((2, 2, 4, 4, 4)).astype(np.float32), np.array([300.0, 800.0], np.float32),
          rng.standard_normal((2, 5, 16)).astype(np.float32))


def _model_with_lora(targets=lora.BACKBONE_TARGETS, rank=4):
  model = dit.DiT(CONFIG, rngs=nnx.Rngs(0))
  base = randomise(nnx.state(model), nnx.Param, 1)  # a non-zero head, so outputs are informative
  nnx.update(model, base)
  paths = lora.apply_lora(model, rank=rank, alpha=2.0 * rank, targets=targets, rngs=nnx.Rngs(3))
  return model, base, paths


def test_lora_dense_matches_numpy():
  dense = Dense(6, 5, axes=("embed", "heads"), rngs=nnx.Rngs(0))
  dense.lora = lora.LoRA(6, 5, 3, alpha=6.0, axes=dense.axes, rngs=nnx.Rngs(1))
  dense.lora.b.set_value(jnp.asarray(np.random.default_rng(2).standard_normal((3, 5)), jnp.float32))
  x = np.random.default_rng(3).standard_normal((4, 6)).astype(np.float32)
  f64 = lambda v: np.asarray(v[...], np.float64)  # noqa: E731
  want = x @ f64(dense.kernel) + f64(dense.bias) + 2.0 * (x @ f64(dense.lora.a)) @ f64(dense.lora.b)
  np.testing.assert_allclose(np.asarray(dense(jnp.asarray(x))), want, rtol=1e-5, atol=1e-5)
  bound = 6 ** -0.5
  assert float(jnp.abs(dense.lora.a[...]).max()) <= bound


def test_zero_b_leaves_output_unchanged_and_stacks_layers():
  latents, t, ctx = _inputs()
  model, base, paths = _model_with_lora()
  assert len(paths) == 10  # self/cross q, k, v, o and the two FFN projections
  before = _apply(CONFIG, base, latents, t, ctx)
  params = nnx.state(model)
  # B = 0: the same output up to float reassociation of the added (zero) term.
  np.testing.assert_allclose(np.asarray(_apply(CONFIG, params, latents, t, ctx)), np.asarray(before),
                             rtol=1e-6, atol=1e-6 * float(np.abs(before).max()))
  q_lora = params["blocks"]["self_attn"]["q"]["lora"]
  assert q_lora["a"].shape == (CONFIG.num_layers, CONFIG.dim, 4)
  assert q_lora["b"].get_metadata()["out_sharding"] == ("layers", None, "heads")
  # apply() rebuilds the LoRA graph from the state: the same graph as the live model's.
  assert nnx.graphdef(model) == dit._graphdef(CONFIG, dit._lora_ranks(params))


def test_presets_and_no_match():
  model = dit.DiT(CONFIG, rngs=nnx.Rngs(0))
  spec = lora.WORLD_ACTION
  paths = lora.apply_lora(model, rank=spec.rank, alpha=spec.alpha, targets=spec.targets)
  assert sorted(paths) == [f"blocks.self_attn.{n}" for n in "koqv"] and spec.rank == 32
  assert lora.BACKBONE.rank == 64
  with pytest.raises(ValueError, match="already has a LoRA"):
    lora.apply_lora(model, rank=2, targets=(r"blocks\.self_attn\.q",))
  with pytest.raises(ValueError, match="targets"):
    lora.apply_lora(model, rank=2, targets=(r"nowhere",))


def test_merged_equals_unmerged():
  latents, t, ctx = _inputs()
  model, _, _ = _model_with_lora()
  params = randomise(nnx.state(model), nnx.LoRAParam, 4, scale=0.5)  # B != 0 now
  unmerged = _apply(CONFIG, params, latents, t, ctx)
  merged_params = lora.merge_lora(params)
  merged = _apply(CONFIG, merged_params, latents, t, ctx)
  stripped = _apply(CONFIG, lora.strip_lora(params), latents, t, ctx)
  scale = float(np.abs(unmerged).max())
  np.testing.assert_allclose(np.asarray(merged), np.asarray(unmerged), rtol=1e-5, atol=1e-5 * scale)
  np.testing.assert_allclose(np.asarray(stripped), np.asarray(unmerged), rtol=1e-5, atol=1e-5 * scale)
  # The LoRA changes the output (so the comparison above is not vacuous) ...
  base = lora.strip_lora(nnx.state(model))
  assert float(jnp.abs(_apply(CONFIG, base, latents, t, ctx) - unmerged).max()) > 1e-3 * scale
  # ... merging twice is a no-op and unmerge restores the kernels.
  twice = lora.merge_lora(merged_params)
  for a, b in zip(jax.tree.leaves(twice), jax.tree.leaves(merged_params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for a, b in zip(jax.tree.leaves(lora.unmerge_lora(merged_params)), jax.tree.leaves(params)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)


def test_training_step_updates_only_trainable_leaves():
  latents, t, ctx = _inputs()
  model, _, _ = _model_with_lora()
  params = randomise(nnx.state(model), nnx.LoRAParam, 5)  # B != 0, so A gets gradients too
  filt = lora.trainable_filter()
  opt, opt_state = lora.make_optimizer(params, optax.adam(1e-2), filt)
  trainable, frozen = opt.split(params)
  trainable_paths = {".".join(map(str, p)) for p, _ in nnx.to_flat_state(trainable)}
  assert trainable_paths and all(".lora.a" in p or ".lora.b" in p or p.startswith("patch_embedding.")
                                 for p in trainable_paths)
  assert {"patch_embedding.kernel", "patch_embedding.bias"} <= trainable_paths
  n_trainable = len(jax.tree.leaves(trainable))
  assert len(jax.tree.leaves(opt_state)) == 2 * n_trainable + 1  # adam mu, nu per leaf + count

  @jax.jit
  def step(params, opt_state):
    trainable, frozen = opt.split(params)
    loss = lambda tr: jnp.mean(_apply(CONFIG, opt.merge(tr, frozen), latents, t, ctx) ** 2)  # noqa: E731
    grads = jax.grad(loss)(trainable)
    return opt.update(grads, opt_state, params)

  new_params, _ = step(params, opt_state)
  old, new = dict(nnx.to_flat_state(params)), dict(nnx.to_flat_state(new_params))
  assert old.keys() == new.keys()
  for path in old:
    a, b = np.asarray(old[path].get_value()), np.asarray(new[path].get_value())
    if ".".join(map(str, path)) in trainable_paths:
      assert not np.array_equal(a, b), path
    else:
      np.testing.assert_array_equal(a, b, err_msg=str(path))


def test_make_optimizer_rejects_empty_trainable_set():
  with pytest.raises(ValueError, match="trainable"):
    lora.make_optimizer(Dense(3, 4, rngs=nnx.Rngs(0)), optax.sgd(0.1), lora.trainable_filter(()))
