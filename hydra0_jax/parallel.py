"""Mesh, logical-axis rules and sharding helpers (the one `jax.distributed` initialisation: distributed.py).

architecture.md §4 "Sharding is configuration, not model code": parameters carry logical axis names as
`out_sharding` metadata (models/layers.py, lora.py), activations are constrained by logical names
(`constrain`, used in models/dit.py); one rules table per preset maps the names onto the mesh axes
`("data", "fsdp", "tensor", "context")`. The training stage of the paper (§2.2, §4.1: LoRA tuning of
Wan2.2 / Cosmos backbones) runs data-parallel, FSDP (ZeRO-3), FSDP + Megatron tensor parallelism or
FSDP + context (sequence) parallelism by choosing a preset:

  dp       batch over (data, fsdp); parameters replicated.
  fsdp     + parameters sharded over fsdp on their model-width axis (embed; text_embed for the text MLP).
  fsdp_tp  + heads and mlp over tensor: q/k/v/fc1 kernels `[embed, heads|mlp]` are column-parallel and
           o/fc2 `[heads|mlp, embed]` row-parallel, which follows from the names alone.
  fsdp_cp  + tokens (and latent frames) over context: the token activations of the blocks are split
           along the sequence and XLA's SPMD partitioner gathers K/V for attention.

Flow: `make_mesh` -> `abstract_with_shardings(init_fn, ...)` (`jax.eval_shape`, no memory) ->
`init_sharded` (parameters created straight into their shardings by `jax.jit(out_shardings=...)`) or
an Orbax restore into the abstract tree -> a `jax.jit` train step with `in_shardings`/`out_shardings`
from `shardings_for` and donation -> `global_batch_from_local` feeds every host's own batch shard.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Mapping, Sequence
from typing import Any, Callable

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hydra0_jax.files import is_int

MESH_AXES = ("data", "fsdp", "tensor", "context")
# Every logical name the model uses (layers.py, attention.py, dit.py, lora.py, conditioning.py,
# kv_cache.py); every preset has a rule for each of them.
LOGICAL_AXES = ("batch", "frames", "tokens", "embed", "heads", "kv", "mlp", "layers", "patch",
                "text_embed")
# Token activations `[B, L, D]` of the DiT blocks (constrained on entering / inside the block scan).
TOKEN_AXES = ("batch", "tokens", "embed")

Rules = tuple[tuple[str, Any], ...]

_BATCH = ("data", "fsdp")


def _preset(**sharded) -> Rules:
  """A full table over LOGICAL_AXES: a name not listed is replicated."""
  return tuple((name, sharded.get(name)) for name in LOGICAL_AXES)


PRESETS: dict[str, Rules] = {
    "dp": _preset(batch=_BATCH),
    "fsdp": _preset(batch=_BATCH, embed="fsdp", text_embed="fsdp"),
    "fsdp_tp": _preset(batch=_BATCH, embed="fsdp", text_embed="fsdp", heads="tensor", mlp="tensor"),
    "fsdp_cp": _preset(batch=_BATCH, embed="fsdp", text_embed="fsdp", tokens="context", frames="context"),
}


# ---------------------------------------------------------------------------------------------------
# Mesh


def make_mesh(shape: Mapping[str, int], devices: Sequence[Any] | None = None) -> Mesh:
  """A mesh with the axes `("data", "fsdp", "tensor", "context")` in this order (absent axes: 1).

  shape: axis -> size; at most one size may be -1, resolved from the device count. The product must
    divide the device count; a smaller mesh takes the first devices (single-process only: on several
    processes every device must be in the mesh, or the other hosts' devices would sit idle).
  devices: default `jax.devices()` (all processes' devices).
  Axes are `AxisType.Auto` (GSPMD-style: shardings from `jax.jit` and `with_sharding_constraint`), set
  explicitly because `jax.make_mesh` defaults to Explicit axes in jax >= 0.7.
  """
  if not hasattr(shape, "items"):  # a Mapping or an ml_collections ConfigDict
    raise ValueError(f"mesh shape: expected a mapping axis -> size, got {type(shape).__name__}")
  shape = dict(shape.items())
  unknown = sorted(set(shape) - set(MESH_AXES))
  if unknown:
    raise ValueError(f"mesh shape: expected axes among {MESH_AXES}, got unknown {unknown}")
  devices = list(jax.devices() if devices is None else devices)
  sizes = {}
  for axis in MESH_AXES:
    size = shape.get(axis, 1)
    if not is_int(size) or not (size >= 1 or size == -1):
      raise ValueError(f"mesh shape.{axis}: expected a positive integer or -1, got {size!r}")
    sizes[axis] = int(size)
  free = [a for a, s in sizes.items() if s == -1]
  if len(free) > 1:
    raise ValueError(f"mesh shape: expected at most one axis of size -1, got {free}")
  known = math.prod(s for s in sizes.values() if s != -1)
  if free and len(devices) % known:
    raise ValueError(f"mesh shape.{free[0]}: -1 cannot be resolved: the other axes' product {known} "
                     f"does not divide the device count {len(devices)}")
  sizes.update({a: len(devices) // known for a in free})
  total = math.prod(sizes.values())
  if len(devices) % total or (total < len(devices) and jax.process_count() > 1):
    raise ValueError(f"mesh shape: expected a product of sizes dividing the device count {len(devices)} "
                     f"(equal to it on several processes), got {sizes} (product {total})")
  return jax.make_mesh(tuple(sizes.values()), MESH_AXES, axis_types=(jax.sharding.AxisType.Auto,) * 4,
                       devices=devices[:total])


# ---------------------------------------------------------------------------------------------------
# Rules


def _axes_tuple(axes) -> tuple[str, ...]:
  return () if axes is None else (axes,) if isinstance(axes, str) else tuple(axes)


def resolve_rules(rules: str | Rules) -> Rules:
  """A preset name or a rules table -> a validated table (each name once, mesh axes known)."""
  if isinstance(rules, str):
    if rules not in PRESETS:
      raise ValueError(f"rules: expected a preset among {tuple(PRESETS)} or a table, got {rules!r}")
    return PRESETS[rules]
  table, seen = [], set()
  for entry in rules:
    if not (isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[0], str)):
      raise ValueError(f"rules: expected (logical name, mesh axes) pairs, got {entry!r}")
    name, axes = entry
    if name in seen:
      raise ValueError(f"rules: logical name {name!r} has two rules")
    valid = isinstance(axes, (str, tuple, list, type(None)))
    if not valid or any(a not in MESH_AXES for a in _axes_tuple(axes)):
      raise ValueError(f"rules.{name}: expected mesh axes among {MESH_AXES} or None, got {axes!r}")
    seen.add(name)
    table.append((name, axes if axes is None or isinstance(axes, str) else tuple(axes)))
  return tuple(table)


def logical_to_spec(names: Sequence[str | None], rules: str | Rules) -> PartitionSpec:
  """PartitionSpec of an array whose dimensions have these logical names (None: replicated).

  Raises when a name has no rule or when two dimensions would be split over the same mesh axis.
  """
  table = dict(resolve_rules(rules))
  spec, used = [], {}
  for dim, name in enumerate(names):
    if name is None:
      spec.append(None)
      continue
    if name not in table:
      raise ValueError(f"logical axis {name!r} (dimension {dim} of {tuple(names)}): expected a name "
                       f"with a rule, one of {tuple(table)}")
    axes = table[name]
    for axis in _axes_tuple(axes):
      if axis in used:
        raise ValueError(f"logical axes {tuple(names)}: mesh axis {axis!r} is used by both "
                         f"{used[axis]!r} and {name!r}")
      used[axis] = name
    spec.append(axes)
  return PartitionSpec(*spec)


def spec_for_shape(names: Sequence[str | None] | None, shape: Sequence[int], mesh: Mesh,
                   rules: str | Rules) -> PartitionSpec:
  """`logical_to_spec` for a concrete shape: a dimension whose size the product of its mesh axes does
  not divide is replicated instead. `jax.jit` refuses uneven in/out shardings, and what stays whole
  this way is small (tiny test models, a short batch or sequence, odd sizes such as the 6*D modulation
  on an odd mesh); the large axes (embed, heads*head_dim, mlp) divide on real meshes."""
  if names is None:
    return PartitionSpec()
  if len(names) != len(shape):
    raise ValueError(f"logical axes {tuple(names)}: expected {len(shape)} names, one per dimension of "
                     f"shape {tuple(shape)}, got {len(names)}")
  out = []
  for size, axes in zip(shape, logical_to_spec(names, rules)):
    absent = [a for a in _axes_tuple(axes) if a not in mesh.shape]
    if absent:
      raise ValueError(f"mesh: expected the axes {MESH_AXES} (see make_mesh), got {tuple(mesh.axis_names)}")
    split = math.prod(mesh.shape[a] for a in _axes_tuple(axes))
    out.append(axes if axes is not None and size % split == 0 else None)
  return PartitionSpec(*out)


def _activation_rules(rules: str | Rules) -> Rules:
  """The rules for activations: fsdp splits the batch only. FSDP (ZeRO-3) shards parameters and
  optimizer state by their width and all-gathers them for compute; an activation's features are never
  split over fsdp (its batch is), so `("batch", "tokens", "embed")` is valid under every preset."""
  return tuple((name, axes if name == "batch" else
                (tuple(a for a in _axes_tuple(axes) if a != "fsdp") or None))
               for name, axes in resolve_rules(rules))


# ---------------------------------------------------------------------------------------------------
# Shardings of pytrees


def _is_variable(x) -> bool:
  return isinstance(x, nnx.Variable)


def shardings_for(tree, mesh: Mesh, rules: str | Rules):
  """`NamedSharding`s for a pytree, in the same structure.

  nnx Variables (params `nnx.State`; optax states over an `nnx.State`, whose mu/nu mirror it and keep
  the Variables' metadata) are sharded by their `out_sharding` logical names and come back as the same
  Variables holding a `NamedSharding`, so the result is a valid `jax.jit` in/out sharding tree. Plain
  arrays / ShapeDtypeStructs / scalars (optax counts, keys) are replicated.
  """
  rules = resolve_rules(rules)
  replicated = NamedSharding(mesh, PartitionSpec())

  def one(path, leaf):
    if not _is_variable(leaf):
      return replicated
    names = leaf.get_metadata().get("out_sharding")
    try:
      spec = spec_for_shape(names, np.shape(leaf.get_value()), mesh, rules)
    except ValueError as err:
      raise ValueError(f"{jax.tree_util.keystr(path)}: {err}") from None
    return leaf.replace(NamedSharding(mesh, spec))

  return jax.tree_util.tree_map_with_path(one, tree, is_leaf=_is_variable)


def abstract_with_shardings(init_fn: Callable, *args, mesh: Mesh, rules: str | Rules):
  """`(abstract, shardings)`: `jax.eval_shape(init_fn, *args)` with each `ShapeDtypeStruct` carrying
  its `.sharding` (the target of an Orbax restore), and the `shardings_for` tree. No memory is used."""
  abstract = jax.eval_shape(init_fn, *args)
  shardings = shardings_for(abstract, mesh, rules)
  sharded = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract,
                         shardings)
  return sharded, shardings


def init_sharded(init_fn: Callable, *args, mesh: Mesh, rules: str | Rules):
  """`init_fn(*args)` computed by `jax.jit(out_shardings=...)`: every device creates only its shards,
  so the full model never exists on one host or device."""
  _, shardings = abstract_with_shardings(init_fn, *args, mesh=mesh, rules=rules)
  return jax.jit(init_fn, out_shardings=shardings)(*args)


def batch_sharding(mesh: Mesh, rules: str | Rules, ndim: int, *, sequence_axis: int | None = None,
                   sequence_name: str = "frames") -> NamedSharding:
  """Sharding of a data array `[B, ...]`: the leading axis by the batch rule; `sequence_axis` (e.g. 1,
  the latent frames of `[B, T, h, w, C]`) by the rule of `sequence_name` (fsdp_cp: context)."""
  if not isinstance(ndim, (int, np.integer)) or ndim < 1:
    raise ValueError(f"ndim: expected a positive integer (a leading batch axis), got {ndim!r}")
  names: list[str | None] = ["batch"] + [None] * (ndim - 1)
  if sequence_axis is not None:
    if not 1 <= sequence_axis < ndim:
      raise ValueError(f"sequence_axis: expected an axis in [1, {ndim}), got {sequence_axis}")
    names[sequence_axis] = sequence_name
  return NamedSharding(mesh, logical_to_spec(names, _activation_rules(rules)))


def data_parallel_size(mesh: Mesh, rules: str | Rules | None = None) -> int:
  """Number of batch shards: the product of the mesh axes of the batch rule (every preset: data x fsdp)."""
  axes = _BATCH if rules is None else dict(resolve_rules(rules)).get("batch")
  return math.prod(mesh.shape[a] for a in _axes_tuple(axes))


class Rows:
  """A host batch field kept as its rows, one array per sample, not stacked on the host (the pipeline's
  `stack_video` False).

  `shape`, `dtype`, `ndim` and `nbytes` are those of the stacked array; `np.asarray(rows)` stacks it, so a
  consumer that wants the array gets it; `global_batch_from_local` moves the rows to the devices that hold
  them and stacks them there, so the host never copies the whole field once more."""

  def __init__(self, rows: Sequence[np.ndarray]):
    self.rows = tuple(rows)
    if not self.rows or len({(r.shape, r.dtype) for r in self.rows}) != 1:
      raise ValueError(f"Rows: expected at least one row and one shape and dtype for all, got "
                       f"{sorted({(r.shape, str(r.dtype)) for r in self.rows})}")
    self.dtype = self.rows[0].dtype
    self.shape = (len(self.rows),) + self.rows[0].shape
    self.ndim = len(self.shape)
    self.nbytes = sum(r.nbytes for r in self.rows)

  def __len__(self) -> int:
    return len(self.rows)

  def __array__(self, dtype=None, copy=None):
    out = np.stack(self.rows)
    return out if dtype is None else out.astype(dtype, copy=False)


def global_batch_from_local(local_batch, mesh: Mesh, rules: str | Rules, *,
                            sequence_axis: int | None = None):
  """Global `jax.Array`s from this process's part of the batch (`jax.make_array_from_process_local_data`).

  Each host feeds its own rows (the grain pipeline's host shard); the global batch is
  `process_count * local rows` and must divide into `data_parallel_size(mesh, rules)` shards.
  """
  dp = data_parallel_size(mesh, rules)

  def one(path, leaf):
    if not isinstance(leaf, Rows):
      leaf = np.asarray(leaf)
    rows = leaf.shape[0] * jax.process_count() if leaf.ndim else None
    if rows is None or rows % dp:
      raise ValueError(f"local_batch{jax.tree_util.keystr(path)}: expected a leading batch axis with a "
                       f"global size ({jax.process_count()} processes x local rows) divisible by the "
                       f"data-parallel size {dp}, got shape {leaf.shape} locally")
    seq = sequence_axis if sequence_axis is not None and leaf.ndim > sequence_axis else None
    sharding = batch_sharding(mesh, rules, leaf.ndim, sequence_axis=seq)
    if isinstance(leaf, Rows):
      return _from_rows(sharding, leaf)
    return jax.make_array_from_process_local_data(sharding, leaf)

  return jax.tree_util.tree_map_with_path(one, local_batch)


@jax.jit
def _stack_rows(rows):
  return jax.numpy.stack(rows)


def _from_rows(sharding: NamedSharding, rows: Rows) -> jax.Array:
  """The global array of `rows` (this process's rows of the batch): each device gets its rows and stacks them
  itself. A sharding that splits more than the batch axis, or whose local rows are not one block, goes through
  `make_array_from_process_local_data` on the stacked rows instead."""
  shape = (rows.shape[0] * jax.process_count(),) + rows.shape[1:]
  placed = sharding.addressable_devices_indices_map(shape)
  spans = {device: index[0].indices(shape[0])[:2] for device, index in placed.items()}
  whole = all(all(s == slice(None) for s in index[1:]) for index in placed.values())
  start = min(a for a, _ in spans.values())
  if not whole or max(b for _, b in spans.values()) - start != len(rows):
    return jax.make_array_from_process_local_data(sharding, np.asarray(rows))
  shards = [_stack_rows(jax.device_put(list(rows.rows[a - start:b - start]), device))
            for device, (a, b) in spans.items()]
  return jax.make_array_from_single_device_arrays(shape, sharding, shards)


# ---------------------------------------------------------------------------------------------------
# Activation constraints

_ACTIVE: contextvars.ContextVar[tuple[Mesh, Rules] | None] = contextvars.ContextVar(
    "hydra0_parallel_rules", default=None)


@contextlib.contextmanager
def use_rules(mesh: Mesh, rules: str | Rules):
  """Activate `(mesh, rules)` for `constrain` while functions are traced. `jax.jit` traces at the first
  call and caches the trace by function and argument types, not by these rules: trace (first call)
  the train step inside this block; a function traced before keeps its earlier trace."""
  token = _ACTIVE.set((mesh, resolve_rules(rules)))
  try:
    yield
  finally:
    _ACTIVE.reset(token)


def constrain(x: jax.Array, names: Sequence[str | None]) -> jax.Array:
  """`with_sharding_constraint` of an activation by logical names under the active rules; the identity
  when no rules are active (models run without a mesh). Numerics are unchanged either way."""
  active = _ACTIVE.get()
  if active is None:
    return x
  mesh, rules = active
  spec = spec_for_shape(names, x.shape, mesh, _activation_rules(rules))
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


# ---------------------------------------------------------------------------------------------------
# Reporting


def sharded_bytes(tree, shardings) -> tuple[int, int, int, int]:
  """(global bytes, per-device bytes, arrays, sharded arrays) of a tree and its shardings."""
  total = per_device = count = sharded = 0
  for leaf, sharding in zip(jax.tree.leaves(tree), jax.tree.leaves(shardings)):
    shape, itemsize = tuple(np.shape(leaf)), np.dtype(leaf.dtype).itemsize
    shard = sharding.shard_shape(shape)
    total += math.prod(shape) * itemsize
    per_device += math.prod(shard) * itemsize
    count += 1
    sharded += shard != shape
  return total, per_device, count, sharded


def _gib(n: int) -> str:
  return f"{n / 2 ** 30:.3f} GiB" if n >= 2 ** 26 else f"{n / 2 ** 20:.3f} MiB"


def describe(mesh: Mesh, shardings, params, *, opt_state=None, opt_shardings=None) -> str:
  """Per-device memory of the parameters (and optimizer state) under a mesh, e.g. from `eval_shape`
  trees for paper-scale configs on a `jax.sharding.AbstractMesh` (no devices needed); the train CLI
  prints it."""
  lines = ["mesh " + " ".join(f"{a}={mesh.shape[a]}" for a in mesh.axis_names) +
           f" ({math.prod(mesh.shape.values())} devices)"]
  parts = [("params", params, shardings)]
  if opt_state is not None:
    if opt_shardings is None:
      raise ValueError("opt_shardings: expected the shardings of opt_state, got None")
    parts.append(("optimizer", opt_state, opt_shardings))
  device_total = 0
  for name, tree, shard_tree in parts:
    total, per_device, count, sharded = sharded_bytes(tree, shard_tree)
    device_total += per_device
    lines.append(f"{name}: {_gib(total)} total, {_gib(per_device)} per device "
                 f"({sharded} of {count} arrays sharded)")
  lines.append(f"per device: {_gib(device_total)}")
  return "\n".join(lines)
