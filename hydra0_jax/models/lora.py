"""LoRA on the DiT's Dense layers, merge / unmerge, and an optimizer over the trainable set only.

Paper §2.2 (training: frozen backbone except the patch embedding, LoRA rank 64 on q, k, v, o and both
FFN projections), §2.4 (world action model: rank-32 self-attention LoRA) and appendix "Few-Step
Distillation Details" (a LoRA student); architecture.md §1.5, §1.7, §1.8 and §4.

- `LoRA`: `delta(x) = (x @ A) @ B * alpha/rank`, A `[in, r]` ~ U(+-1/sqrt(in)) (PEFT's kaiming-uniform),
  B `[r, out]` zeros, so attaching it leaves the model unchanged. A and B are `nnx.LoRAParam`s; the
  scale and a "merged" flag are `LoRAState` variables (frozen, but in the state, so `merge_lora` /
  `unmerge_lora` are pure functions of the state and `dit.apply` rebuilds the graph from it). On the
  stacked (scanned) blocks every LoRA variable gets the leading "layers" axis too.
- `apply_lora(model, ...)` attaches to the `Dense` modules whose dotted path fully matches a target
  regex (presets `BACKBONE` and `WORLD_ACTION`).
- `make_optimizer`: the state is partitioned into trainable and frozen parts (`trainable_filter`:
  LoRA + patch embedding + adapters by path regex) and optax runs on the trainable part only. In tree
  mode this is the clean choice: gradients are taken w.r.t. the trainable state only (no backward
  work, no memory for frozen gradients), the optimizer state is a plain pytree over exactly those
  leaves (no `MaskedNode` placeholders, nothing to mutate), and the frozen part passes through untouched.
  `optax.masked` would need full-size gradients and would still pass frozen gradients through unless
  chained with `set_to_zero`; `nnx.Optimizer` is a stateful graph-mode object.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from hydra0_jax.models.layers import Dense

# Dotted Dense paths of the DiT (models/dit.py, models/attention.py).
BACKBONE_TARGETS = (r"blocks\.(self_attn|cross_attn)\.(q|k|v|o)", r"blocks\.ffn\.(fc1|fc2)")
SELF_ATTN_TARGETS = (r"blocks\.self_attn\.(q|k|v|o)",)
# Trainable besides LoRA (paper §2.2): the patch embedding and every adapter module.
DEFAULT_TRAINABLE = (r"^patch_embedding\.", r"(^|\.)adapters?(\.|_|$)")


@dataclasses.dataclass(frozen=True)
class LoRASpec:
  rank: int
  alpha: float
  targets: tuple[str, ...]


BACKBONE = LoRASpec(rank=64, alpha=64.0, targets=BACKBONE_TARGETS)  # flow-conditioned backbone tuning
WORLD_ACTION = LoRASpec(rank=32, alpha=32.0, targets=SELF_ATTN_TARGETS)  # world action model (§2.4)


class LoRAState(nnx.Variable):
  """Frozen LoRA bookkeeping (scale alpha/rank, merged flag): in the state, never trained."""


def _uniform_fan_in(key, shape, dtype):
  bound = shape[-2] ** -0.5  # PEFT: kaiming_uniform(a=sqrt(5)) on A (r, in) -> U(+-1/sqrt(in))
  return jax.random.uniform(key, shape, dtype, -bound, bound)


class LoRA(nnx.Module):
  """Low-rank update of a Dense `[in, out]`; `layers` stacks it for scanned blocks.

  Args:
    in_features, out_features, rank, alpha: the update is `(x @ A) @ B * alpha / rank`.
    layers: leading stacked-layers size, or None.
    axes: logical names of the Dense kernel's (in, out) axes (A gets (in, None), B (None, out)).
    dtype, param_dtype: compute / storage dtypes.
  """

  def __init__(self, in_features: int, out_features: int, rank: int, *, alpha: float,
               layers: int | None = None, axes=(None, None), dtype: Any = jnp.float32,
               param_dtype: Any = jnp.float32, rngs: nnx.Rngs):
    if rank < 1:
      raise ValueError(f"rank: expected a positive integer, got {rank}")
    lead, lead_axes = ((), ()) if layers is None else ((layers,), ("layers",))
    self.in_features, self.out_features, self.rank, self.dtype = in_features, out_features, rank, dtype
    meta = dict(eager_sharding=False)
    self.a = nnx.LoRAParam(_uniform_fan_in(rngs.params(), lead + (in_features, rank), param_dtype),
                           out_sharding=lead_axes + (axes[0], None), **meta)
    self.b = nnx.LoRAParam(jnp.zeros(lead + (rank, out_features), param_dtype),
                           out_sharding=lead_axes + (None, axes[1]), **meta)
    self.scale = LoRAState(jnp.full(lead, alpha / rank, jnp.float32), out_sharding=lead_axes, **meta)
    self.merged = LoRAState(jnp.zeros(lead, jnp.float32), out_sharding=lead_axes, **meta)

  def __call__(self, x: jax.Array) -> jax.Array:
    gate = (self.scale[...] * (1.0 - self.merged[...])).astype(self.dtype)  # 0 once merged
    h = jnp.matmul(x.astype(self.dtype), self.a[...].astype(self.dtype))
    return jnp.matmul(h, self.b[...].astype(self.dtype)) * gate


def _dense_modules(model) -> list[tuple[str, Dense]]:
  return [(".".join(map(str, path)), node) for path, node in nnx.iter_graph(model)
          if isinstance(node, Dense)]


def _attach(dense: Dense, rank: int, alpha: float, rngs: nnx.Rngs) -> None:
  kernel_shape = dense.kernel.shape
  layers = kernel_shape[0] if len(kernel_shape) == 3 else None
  dense.lora = LoRA(dense.in_features, dense.out_features, rank, alpha=alpha, layers=layers,
                    axes=dense.axes, dtype=dense.dtype, param_dtype=dense.param_dtype, rngs=rngs)


def apply_lora(model, *, rank: int = BACKBONE.rank, alpha: float | None = None,
               targets: Sequence[str] = BACKBONE.targets, rngs: nnx.Rngs | None = None) -> list[str]:
  """Attach a LoRA (B = 0) to every Dense whose dotted path fully matches a target regex.

  alpha defaults to rank (scale 1). Returns the matched paths; raises if none matched or a Dense
  already has a LoRA. Presets: `apply_lora(model, **dataclasses.asdict(WORLD_ACTION))`.
  """
  alpha = float(rank if alpha is None else alpha)
  rngs = nnx.Rngs(params=0) if rngs is None else rngs
  matched = [(p, d) for p, d in _dense_modules(model) if any(re.fullmatch(t, p) for t in targets)]
  if not matched:
    raise ValueError(f"targets: no Dense path matches {tuple(targets)}; Dense paths are "
                     f"{[p for p, _ in _dense_modules(model)]}")
  for path, dense in matched:
    if dense.lora is not None:
      raise ValueError(f"{path}: already has a LoRA")
    _attach(dense, rank, alpha, rngs)
  return [p for p, _ in matched]


def attach_at(model, ranks: dict[str, int]) -> None:
  """Attach LoRAs of the given ranks at exact Dense paths (rebuilds a LoRA model's graph)."""
  denses = dict(_dense_modules(model))
  for path, rank in ranks.items():
    if path not in denses:
      raise ValueError(f"params: a LoRA at {path!r}, which is not a Dense of the model")
    _attach(denses[path], rank, float(rank), nnx.Rngs(params=0))


# ---------------------------------------------------------------------------------------------------
# Pure functions of the state


def _fold(params: nnx.State, sign: float) -> nnx.State:
  """kernel += sign * scale * A @ B where the merged flag says the fold has not happened yet."""
  flat = dict(nnx.to_flat_state(params))
  prefixes = {path[:path.index("lora")] for path in flat if "lora" in path}
  for pre in prefixes:
    get = lambda *name: flat[pre + name].get_value()  # noqa: E731
    kernel, merged = get("kernel"), get("lora", "merged")
    pending = merged if sign < 0 else 1.0 - merged  # 1 where this fold still has to happen
    weight = (get("lora", "scale") * pending)[..., None, None]
    delta = jnp.matmul(get("lora", "a").astype(jnp.float32), get("lora", "b").astype(jnp.float32))
    new_kernel = kernel.astype(jnp.float32) + sign * weight * delta
    flat[pre + ("kernel",)] = flat[pre + ("kernel",)].replace(value=new_kernel.astype(kernel.dtype))
    flat[pre + ("lora", "merged")] = flat[pre + ("lora", "merged")].replace(
        value=jnp.full_like(merged, 1.0 if sign > 0 else 0.0))
  return nnx.from_flat_state(list(flat.items()))


def merge_lora(params: nnx.State) -> nnx.State:
  """Fold every LoRA into its kernel (`kernel + scale A B`) and mark it merged (its delta then
  contributes 0); idempotent. The output of the model is unchanged up to rounding."""
  return _fold(params, 1.0)


def unmerge_lora(params: nnx.State) -> nnx.State:
  """Undo `merge_lora` (`kernel - scale A B` where merged); idempotent."""
  return _fold(params, -1.0)


def strip_lora(params: nnx.State) -> nnx.State:
  """Merged base parameters without LoRA entries (the plain model's graph, no LoRA matmuls)."""
  flat = nnx.to_flat_state(merge_lora(params))
  return nnx.from_flat_state([(p, v) for p, v in flat if "lora" not in p])


def trainable_filter(names: Sequence[str] = DEFAULT_TRAINABLE):
  """An nnx filter: LoRA factors, plus every `nnx.Param` whose dotted path matches a regex of `names`
  (`re.search`; default: the patch embedding and adapters)."""
  patterns = tuple(re.compile(n) for n in names)

  def is_trainable(path, value) -> bool:
    if isinstance(value, nnx.LoRAParam):
      return True
    dotted = ".".join(map(str, path))
    return isinstance(value, nnx.Param) and any(p.search(dotted) for p in patterns)

  return is_trainable


@dataclasses.dataclass(frozen=True)
class PartitionedOptimizer:
  """optax over the trainable part of a state; the frozen part carries no optimizer state.

  step: `trainable, frozen = opt.split(params)`; `grads = jax.grad(loss)(trainable, frozen)` (merge
  with `opt.merge(trainable, frozen)` inside); `params, opt_state = opt.update(grads, opt_state, params)`.
  """
  tx: optax.GradientTransformation
  trainable: Any

  def split(self, params: nnx.State) -> tuple[nnx.State, nnx.State]:
    return nnx.split_state(params, self.trainable, ...)

  @staticmethod
  def merge(trainable: nnx.State, frozen: nnx.State) -> nnx.State:
    return nnx.merge_state(trainable, frozen)

  def init(self, params: nnx.State):
    return self.tx.init(self.split(params)[0])

  def update(self, grads: nnx.State, opt_state, params: nnx.State):
    """`grads` over the trainable part (or the whole state; frozen entries are ignored)."""
    trainable, frozen = self.split(params)
    grads = nnx.split_state(grads, self.trainable, ...)[0] if _has_frozen(grads, self.trainable) else grads
    updates, opt_state = self.tx.update(grads, opt_state, trainable)
    return self.merge(optax.apply_updates(trainable, updates), frozen), opt_state


def _has_frozen(state, trainable) -> bool:
  return len(nnx.filter_state(state, nnx.Not(trainable))) > 0


def make_optimizer(model_or_state, tx: optax.GradientTransformation, trainable=None):
  """`(PartitionedOptimizer, opt_state)` for a model or its state; `trainable` is an nnx filter
  (default `trainable_filter()`). Raises if nothing is trainable."""
  params = model_or_state if isinstance(model_or_state, nnx.State) else nnx.state(model_or_state)
  opt = PartitionedOptimizer(tx, trainable_filter() if trainable is None else trainable)
  if not jax.tree.leaves(opt.split(params)[0]):
    raise ValueError("trainable: the filter selects no parameter (attach LoRA or name trainable paths)")
  return opt, opt.init(params)
