"""Pytrees <-> what Orbax stores, shared by the train-state checkpoints (checkpoint.py) and the frozen base
(frozen.py; architecture.md §4 "Checkpoints"). Orbax could take an nnx.State directly (flax 0.12 Variables
are pytrees), but a nested dict keyed by tree path keeps the files independent of the container classes
(nnx.State, optax namedtuples) and lets a restore rebuild any structure from the caller's template. Each
leaf is described by an entry {"path", "shape", "dtype"(, "key_impl")}: the manifest both formats store.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx

from hydra0_jax.files import fail

FORMAT = 1  # version of the checkpoints' tree/ manifest and of fingerprint.json


def is_variable(x) -> bool:
  return isinstance(x, nnx.Variable)


def key_name(key) -> str:
  for attr in ("key", "idx", "name"):  # DictKey, SequenceKey, GetAttrKey / FlattenedIndexKey
    if hasattr(key, attr):
      return str(getattr(key, attr))
  return str(key)


def walk(tree, field: str):
  """[(path names, leaf, array or ShapeDtypeStruct)], treedef. nnx Variables are leaves: their value
  is stored, their metadata comes back from the template. None entries are empty subtrees (jax.tree)."""
  flat, treedef = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_variable)
  out = []
  for path, leaf in flat:
    names = tuple(key_name(k) for k in path) or ("_",)
    value = leaf.get_value() if is_variable(leaf) else leaf
    if not (hasattr(value, "shape") and hasattr(value, "dtype")):
      if not isinstance(value, (bool, int, float, np.generic)):
        fail(field, "/".join(names), "an array, a scalar or a jax.ShapeDtypeStruct", type(value).__name__)
      value = np.asarray(value)
    out.append((names, leaf, value))
  if not out:
    fail(field, "leaves", "a pytree with at least one array", "none")
  return out, treedef


def is_key(dtype) -> bool:
  return jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def entry(names, value) -> dict:
  entry = {"path": "/".join(names), "shape": list(value.shape), "dtype": str(value.dtype)}
  if is_key(value.dtype) and isinstance(value, jax.Array):
    entry["key_impl"] = str(jax.random.key_impl(value))  # wrap_key_data needs it back
  return entry


def nest(items, field: str) -> dict:
  """{name: {name: leaf}} from (path names, leaf); refuses paths that would collide on disk (Orbax
  names a leaf by its '.'-joined path)."""
  root, seen = {}, set()
  for names, value in items:
    node, dotted = root, ".".join(names)
    for name in names[:-1]:
      node = node.setdefault(name, {})
      if not isinstance(node, dict):
        break
    if not isinstance(node, dict) or dotted in seen or names[-1] in node:
      fail(field, "/".join(names), "a path that no other leaf shares or extends", "a collision")
    seen.add(dotted)
    node[names[-1]] = value
  return root


def to_stored(state, field: str) -> tuple[dict, list[dict]]:
  leaves, _ = walk(state, field)
  stored = [(n, jax.random.key_data(v) if is_key(v.dtype) else v) for n, _, v in leaves]
  return nest(stored, field), [entry(n, v) for n, _, v in leaves]


def template(abstract, field: str):
  """(leaves, treedef, nested ShapeDtypeStructs with the shardings to restore into, manifest)."""
  leaves, treedef = walk(abstract, field)
  structs = []
  for names, _, value in leaves:
    sharding = getattr(value, "sharding", None)
    if sharding is None:
      if jax.process_count() > 1:
        fail(field, "/".join(names), "a leaf with a .sharding (several processes)", "none")
      sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    struct = jax.ShapeDtypeStruct(value.shape, value.dtype)
    if is_key(value.dtype):  # the key data [..., 2]: the same spec, the trailing axis unsharded
      struct = jax.eval_shape(jax.random.key_data, struct)
    structs.append((names, jax.ShapeDtypeStruct(struct.shape, struct.dtype, sharding=sharding)))
  return leaves, treedef, nest(structs, field), [entry(n, v) for n, _, v in leaves]


def rebuild(leaves, treedef, restored: dict, saved: list[dict]):
  impls = {e["path"]: e.get("key_impl") for e in saved}
  out = []
  for names, leaf, _ in leaves:
    value = restored
    for name in names:
      value = value[name]
    if impls["/".join(names)] is not None:
      value = jax.random.wrap_key_data(value, impl=impls["/".join(names)])
    out.append(leaf.replace(value) if is_variable(leaf) else value)
  return jax.tree_util.tree_unflatten(treedef, out)


def compare(saved: list[dict], wanted: list[dict], where: str, what: str) -> None:
  """Raises at the first leaf (in the template's order) that the checkpoint lacks or stores with
  another shape or dtype, then at the first saved leaf the template lacks."""
  by_path = {e["path"]: e for e in saved}
  for want in wanted:
    have = by_path.get(want["path"])
    if have is None:
      fail(where, f"leaf {want['path']!r}", f"it in the checkpoint ({what} has it)",
           f"no such leaf among the {len(saved)} saved")
    if (have["shape"], have["dtype"]) != (want["shape"], want["dtype"]):
      describe = lambda e: f"shape {tuple(e['shape'])} dtype {e['dtype']}"  # noqa: E731
      fail(where, f"leaf {want['path']!r}", f"{describe(want)} ({what})", f"{describe(have)} (checkpoint)")
  wanted_paths = {w["path"] for w in wanted}
  extra = [e["path"] for e in saved if e["path"] not in wanted_paths]
  if extra:
    fail(where, f"leaf {extra[0]!r}", f"no such leaf ({what} lacks it)", "it in the checkpoint")
