"""Basic Flax NNX layers of the video DiT: Dense, RMSNorm, LayerNorm and the AdaLN `modulate` helper.

These are the building blocks of the Wan-style DiT (paper appendix "Wan2.2 Implementation"; architecture.md
§1.4 and §4 "Numerics" and "Sharding is configuration"):
- parameters are stored in `param_dtype` (fp32 by default) and carry *logical* axis names as
  `out_sharding` metadata (Flax 0.12); `parallel.py` maps the names onto mesh axes later;
- parameters are never sharded at construction (`eager_sharding=False` on every Variable), so every
  module builds without a mesh, also inside `nnx.eval_shape` and under an outer
  `nnx.use_eager_sharding(True)`; placement is done afterwards from the abstract state (architecture.md §4);
- `Dense` computes in the config's `dtype` (bf16 in production); the norms always compute in fp32 and
  return the input dtype, as Wan's `WanRMSNorm` / `WanLayerNorm` do.

Kernels are `[in, out]` (PyTorch `Linear.weight` transposed), so diffusers weights convert 1:1.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import nnx

Initializer = Callable[..., jax.Array]
AxisNames = tuple[Any, ...]

# Wan initialises every Linear with xavier-uniform weights and zero biases (`WanModel.init_weights`).
default_kernel_init = nnx.initializers.xavier_uniform()
default_bias_init = nnx.initializers.zeros_init()


def make_param(init: Initializer, key: jax.Array, shape: tuple[int, ...], param_dtype: Any,
               axes: AxisNames) -> nnx.Param:
  """An `nnx.Param` holding `init(key, shape, param_dtype)` with logical axis names `axes`.

  `eager_sharding=False`: the names are metadata only; no mesh is needed to build the module.
  """
  if len(axes) != len(shape):
    raise ValueError(f"axes: expected {len(shape)} logical names for shape {shape}, got {axes}")
  return nnx.Param(init(key, shape, param_dtype), out_sharding=tuple(axes), eager_sharding=False)


class Dense(nnx.Module):
  """`y = x @ kernel + bias` in `dtype`, plus `self.lora(x)` once a LoRA module is attached.

  Args:
    in_features, out_features: sizes of the last input / output axis.
    axes: logical names of the kernel's (in, out) axes, e.g. ("embed", "heads") for a q projection;
      the bias gets (out,).
    use_bias: add a bias (Wan's projections all have one).
    dtype: compute dtype; inputs and parameters are cast to it.
    param_dtype: storage dtype of the parameters.
    kernel_init, bias_init: initialisers (xavier-uniform / zeros, as Wan).
    precision: `jax.lax.Precision` of the matmul (None: the backend default; fp32 tests on GPU may want
      HIGHEST to avoid TF32).
    rngs: `nnx.Rngs` with a `params` stream.
  """

  def __init__(self, in_features: int, out_features: int, *, axes: AxisNames = ("embed", "mlp"),
               use_bias: bool = True, dtype: Any = jnp.float32, param_dtype: Any = jnp.float32,
               kernel_init: Initializer = default_kernel_init,
               bias_init: Initializer = default_bias_init, precision: Any = None, rngs: nnx.Rngs):
    if len(axes) != 2:
      raise ValueError(f"Dense axes: expected 2 logical names (in, out), got {axes}")
    self.in_features = in_features
    self.out_features = out_features
    self.axes = tuple(axes)
    self.use_bias = use_bias
    self.dtype = dtype
    self.param_dtype = param_dtype
    self.precision = precision
    self.kernel = make_param(kernel_init, rngs.params(), (in_features, out_features), param_dtype,
                             self.axes)
    self.bias = (make_param(bias_init, rngs.params(), (out_features,), param_dtype, self.axes[1:])
                 if use_bias else nnx.data(None))
    # Filled by models/lora.py; `nnx.data` so that a module can be assigned here later.
    self.lora = nnx.data(None)

  def __call__(self, x: jax.Array) -> jax.Array:
    x = jnp.asarray(x, self.dtype)
    y = jnp.matmul(x, self.kernel[...].astype(self.dtype), precision=self.precision)
    if self.bias is not None:
      y = y + self.bias[...].astype(self.dtype)
    if self.lora is not None:
      y = y + self.lora(x).astype(self.dtype)
    return y


class RMSNorm(nnx.Module):
  """RMS normalisation over the last axis with a learnable scale: `x / rms(x) * scale`.

  Computed in fp32, returned in the input dtype. For Wan's QK norm this runs over the full
  heads*head_dim axis ("rms_norm_across_heads"); pass `axes=("heads",)` there.
  """

  def __init__(self, dim: int, eps: float = 1e-6, *, axes: AxisNames = ("embed",),
               param_dtype: Any = jnp.float32, rngs: nnx.Rngs | None = None):
    del rngs  # the scale is initialised to ones; kept for a uniform constructor signature
    self.dim = dim
    self.eps = eps
    self.scale = make_param(nnx.initializers.ones_init(), None, (dim,), param_dtype, axes)

  def __call__(self, x: jax.Array) -> jax.Array:
    x32 = jnp.asarray(x, jnp.float32)
    inv_rms = jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
    return (x32 * inv_rms * self.scale[...].astype(jnp.float32)).astype(x.dtype)


class LayerNorm(nnx.Module):
  """Layer normalisation over the last axis, computed in fp32, returned in the input dtype.

  `affine=False` is Wan's `norm1` / `norm2` before AdaLN modulation (the scale and shift come from
  the time embedding); `affine=True` is the cross-attention norm (Wan `norm3`, diffusers `norm2`).
  """

  def __init__(self, dim: int, eps: float = 1e-6, *, affine: bool, axes: AxisNames = ("embed",),
               param_dtype: Any = jnp.float32, rngs: nnx.Rngs | None = None):
    del rngs
    self.dim = dim
    self.eps = eps
    self.affine = affine
    if affine:
      self.scale = make_param(nnx.initializers.ones_init(), None, (dim,), param_dtype, axes)
      self.bias = make_param(nnx.initializers.zeros_init(), None, (dim,), param_dtype, axes)
    else:
      self.scale = nnx.data(None)
      self.bias = nnx.data(None)

  def __call__(self, x: jax.Array) -> jax.Array:
    x32 = jnp.asarray(x, jnp.float32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    centred = x32 - mean
    var = jnp.mean(jnp.square(centred), axis=-1, keepdims=True)
    y = centred * jax.lax.rsqrt(var + self.eps)
    if self.affine:
      y = y * self.scale[...].astype(jnp.float32) + self.bias[...].astype(jnp.float32)
    return y.astype(x.dtype)


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
  """AdaLN modulation `x * (1 + scale) + shift` (Wan's block and output head)."""
  return x * (1 + scale) + shift
