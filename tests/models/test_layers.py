"""models/layers.py against numpy float64: Dense (+ the LoRA hook), RMSNorm, LayerNorm, modulate;
logical-axis metadata and construction without a mesh (architecture.md §4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from hydra0_jax.models.layers import Dense, LayerNorm, RMSNorm, modulate


def _rand(seed, shape, dtype=np.float32):
  return np.random.default_rng(seed).standard_normal(shape).astype(dtype)


def test_dense_matches_numpy_in_fp32_and_bf16():
  dense = Dense(5, 7, axes=("embed", "mlp"), rngs=nnx.Rngs(0))
  dense.bias.set_value(jnp.asarray(_rand(1, (7,))))  # non-zero, so a missing bias would show
  x = _rand(2, (3, 4, 5))
  kernel, bias = np.asarray(dense.kernel[...], np.float64), np.asarray(dense.bias[...], np.float64)
  want = x.astype(np.float64) @ kernel + bias
  got = dense(jnp.asarray(x))
  assert got.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)

  half = Dense(5, 7, dtype=jnp.bfloat16, rngs=nnx.Rngs(0))
  half.bias.set_value(dense.bias[...])
  got_bf16 = half(jnp.asarray(x))
  assert got_bf16.dtype == jnp.bfloat16 and half.kernel[...].dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(got_bf16, np.float64), want, rtol=0.05, atol=0.05)

  no_bias = Dense(5, 7, use_bias=False, rngs=nnx.Rngs(0))
  assert no_bias.bias is None
  np.testing.assert_allclose(np.asarray(no_bias(jnp.asarray(x))), x @ kernel, rtol=1e-5, atol=1e-5)


class _TinyLoRA(nnx.Module):
  def __init__(self, rngs):
    self.a = nnx.Param(jax.random.normal(rngs.params(), (5, 2)))
    self.b = nnx.Param(jax.random.normal(rngs.params(), (2, 7)))

  def __call__(self, x):
    return x @ self.a[...] @ self.b[...]


def test_dense_adds_attached_lora_and_stays_a_pytree():
  dense = Dense(5, 7, rngs=nnx.Rngs(0))
  x = jnp.asarray(_rand(3, (4, 5)))
  base = dense(x)
  dense.lora = _TinyLoRA(nnx.Rngs(1))
  lora = np.asarray(x @ dense.lora.a[...] @ dense.lora.b[...])
  np.testing.assert_allclose(np.asarray(dense(x)), np.asarray(base) + lora, rtol=1e-5, atol=1e-5)
  graphdef, params = nnx.split(dense)
  assert {"kernel", "bias", "lora"} <= set(params.keys())
  fn = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
  np.testing.assert_allclose(np.asarray(fn(params, x)), np.asarray(dense(x)), rtol=1e-6, atol=1e-6)


def test_rmsnorm_matches_numpy_and_keeps_input_dtype():
  norm = RMSNorm(6, eps=1e-6, axes=("heads",))
  scale = _rand(4, (6,))
  norm.scale.set_value(jnp.asarray(scale))
  x = _rand(5, (2, 3, 6)) * 3
  x64 = x.astype(np.float64)
  want = x64 / np.sqrt(np.mean(x64 ** 2, -1, keepdims=True) + 1e-6) * scale
  np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x))), want, rtol=1e-5, atol=1e-5)
  # bf16 in: fp32 arithmetic on the bf16 values, one bf16 rounding of the result.
  xb = jnp.asarray(x, jnp.bfloat16)
  xb64 = np.asarray(xb, np.float64)
  want_b = xb64 / np.sqrt(np.mean(xb64 ** 2, -1, keepdims=True) + 1e-6) * scale
  got = norm(xb)
  assert got.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(got, np.float64), want_b, rtol=1e-2, atol=1e-2)


@pytest.mark.parametrize("affine", [False, True])
def test_layernorm_matches_numpy(affine):
  norm = LayerNorm(8, eps=1e-6, affine=affine)
  x = _rand(6, (3, 8)) * 2 + 1
  x64 = x.astype(np.float64)
  want = (x64 - x64.mean(-1, keepdims=True)) / np.sqrt(x64.var(-1, keepdims=True) + 1e-6)
  if affine:
    scale, bias = _rand(7, (8,)), _rand(8, (8,))
    norm.scale.set_value(jnp.asarray(scale))
    norm.bias.set_value(jnp.asarray(bias))
    want = want * scale + bias
  else:
    assert norm.scale is None and norm.bias is None
  np.testing.assert_allclose(np.asarray(norm(jnp.asarray(x))), want, rtol=1e-5, atol=1e-5)


def test_modulate():
  x, shift, scale = _rand(9, (2, 4)), _rand(10, (2, 4)), _rand(11, (2, 4))
  np.testing.assert_allclose(np.asarray(modulate(jnp.asarray(x), shift, scale)),
                             x * (1 + scale) + shift, rtol=1e-6, atol=1e-6)


def test_logical_axes_metadata_and_no_mesh_needed():
  def build():
    return (Dense(4, 6, axes=("embed", "heads"), rngs=nnx.Rngs(0)), RMSNorm(6, axes=("heads",)),
            LayerNorm(4, affine=True))

  # An outer eager-sharding context must not require a mesh: our Variables opt out explicitly.
  with nnx.use_eager_sharding(True):
    dense, rms, ln = build()
  assert dense.kernel.get_metadata()["out_sharding"] == ("embed", "heads")
  assert dense.bias.get_metadata()["out_sharding"] == ("heads",)
  assert rms.scale.get_metadata()["out_sharding"] == ("heads",)
  assert ln.scale.get_metadata()["out_sharding"] == ("embed",)
  specs = nnx.get_partition_spec(nnx.state(dense))
  assert specs["kernel"].get_value() == jax.P("embed", "heads")
  abstract = nnx.eval_shape(lambda: build()[0])
  assert abstract.kernel.get_value().shape == (4, 6)
  with pytest.raises(ValueError, match="axes"):
    Dense(4, 6, axes=("embed",), rngs=nnx.Rngs(0))
