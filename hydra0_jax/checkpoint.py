"""Checkpoints through Orbax: the train state (async, atomic, with the data-iterator state), one copy of
the frozen backbone (architecture.md §4 "Checkpoints"). Paper §2.2 freezes
the backbone except the patch embedding, LoRA and adapters, so only that part, its optimizer state, the
EMA, the step and the key change from save to save; the large frozen base is written once.

Layout of a run's workdir (`checkpoint_dir`, `frozen_dir`):
  <workdir>/checkpoints/<step>/  `Checkpointer`, one Orbax step per save, with the items
      state/       the arrays, a nested dict by tree path (typed PRNG keys stored as their key data)
      tree/        JSON: each leaf's path, shape, dtype (and PRNG impl); the optional items present
      data_state/  JSON: the grain iterator's `get_state()` (when given)
      metadata/    JSON: config, mesh, versions, the frozen base's fingerprint ... (when given)
  <workdir>/frozen/              `save_frozen`: params/ (Orbax) and fingerprint.json, written once

Where a run starts (the resume order) is `hydra0_jax/resume.py`.

Atomicity (verified with orbax-checkpoint 0.12.8 on a POSIX filesystem; tests/test_checkpoint.py kills
a process during an async save): Orbax writes a step into `<step>.orbax-checkpoint-tmp` and renames it
when every item is written, so a killed save leaves the previous step the latest; step listings skip
the temporary directories, and a writing `Checkpointer` deletes them (in the background from when it
opens, done before its first save). `save_frozen`
renames a complete temporary folder into place the same way.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx
from jax.experimental import multihost_utils
from orbax.checkpoint import checkpoint_managers as policies

from hydra0_jax.files import fail, is_int, read_json, write_json


class _ReadOnlyNotes(logging.Filter):
  """Drops Orbax's notes that a read-only CheckpointManager is read-only ("read_only=True, setting
  save_interval_steps=0", "Given directory is read only"): every restore for sampling (`generate`, the
  notebook, evaluation) made one, printed three absl warnings about what it had asked for."""

  def filter(self, record: logging.LogRecord) -> bool:
    message = record.getMessage()
    return not (message.startswith("CheckpointManagerOptions.read_only=True")
                or message.startswith("Given directory is read only"))


logging.getLogger("absl").addFilter(_ReadOnlyNotes())

CHECKPOINTS, FROZEN, FINGERPRINT = "checkpoints", "frozen", "fingerprint.json"
CONVERTED = "hydra0_converted.json"  # the manifest of a `python -m hydra0_jax.convert` output
WEIGHTS_INDEX, WEIGHTS_FORMAT = "index.json", "hydra0_jax.weights"  # a shipped weights folder (train/weights.py)
_FORMAT = 1  # version of the tree/ manifest and of fingerprint.json
_OPTIONAL_ITEMS = ("data_state", "metadata")


def is_weights_dir(path) -> bool:
  """Whether `path` is a shipped weights folder (train/weights.py `export`): an index.json of that format
  beside config.json. Cheap (one small JSON read); False for anything else, unreadable files included."""
  path = os.fspath(path)
  index = os.path.join(path, WEIGHTS_INDEX)
  if not (os.path.isfile(index) and os.path.isfile(os.path.join(path, "config.json"))):
    return False
  try:
    with open(index) as handle:
      record = json.load(handle)
  except (OSError, ValueError):
    return False
  return isinstance(record, dict) and record.get("format") == WEIGHTS_FORMAT


def checkpoint_dir(workdir) -> str:
  return os.path.join(os.fspath(workdir), CHECKPOINTS)


def frozen_dir(workdir) -> str:
  return os.path.join(os.fspath(workdir), FROZEN)


# ---------------------------------------------------------------------------------------------------
# Pytrees <-> what Orbax stores. Orbax could take an nnx.State directly (flax 0.12 Variables are
# pytrees), but a nested dict keyed by tree path keeps the files independent of the container classes
# (nnx.State, optax namedtuples) and lets `restore` rebuild any structure from the caller's template.


def _is_variable(x) -> bool:
  return isinstance(x, nnx.Variable)


def _key_name(key) -> str:
  for attr in ("key", "idx", "name"):  # DictKey, SequenceKey, GetAttrKey / FlattenedIndexKey
    if hasattr(key, attr):
      return str(getattr(key, attr))
  return str(key)


def _walk(tree, field: str):
  """[(path names, leaf, array or ShapeDtypeStruct)], treedef. nnx Variables are leaves: their value
  is stored, their metadata comes back from the template. None entries are empty subtrees (jax.tree)."""
  flat, treedef = jax.tree_util.tree_flatten_with_path(tree, is_leaf=_is_variable)
  out = []
  for path, leaf in flat:
    names = tuple(_key_name(k) for k in path) or ("_",)
    value = leaf.get_value() if _is_variable(leaf) else leaf
    if not (hasattr(value, "shape") and hasattr(value, "dtype")):
      if not isinstance(value, (bool, int, float, np.generic)):
        fail(field, "/".join(names), "an array, a scalar or a jax.ShapeDtypeStruct", type(value).__name__)
      value = np.asarray(value)
    out.append((names, leaf, value))
  if not out:
    fail(field, "leaves", "a pytree with at least one array", "none")
  return out, treedef


def _is_key(dtype) -> bool:
  return jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _entry(names, value) -> dict:
  entry = {"path": "/".join(names), "shape": list(value.shape), "dtype": str(value.dtype)}
  if _is_key(value.dtype) and isinstance(value, jax.Array):
    entry["key_impl"] = str(jax.random.key_impl(value))  # wrap_key_data needs it back
  return entry


def _nest(items, field: str) -> dict:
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


def _to_stored(state, field: str) -> tuple[dict, list[dict]]:
  leaves, _ = _walk(state, field)
  stored = [(n, jax.random.key_data(v) if _is_key(v.dtype) else v) for n, _, v in leaves]
  return _nest(stored, field), [_entry(n, v) for n, _, v in leaves]


def _template(abstract, field: str):
  """(leaves, treedef, nested ShapeDtypeStructs with the shardings to restore into, manifest)."""
  leaves, treedef = _walk(abstract, field)
  structs = []
  for names, _, value in leaves:
    sharding = getattr(value, "sharding", None)
    if sharding is None:
      if jax.process_count() > 1:
        fail(field, "/".join(names), "a leaf with a .sharding (several processes)", "none")
      sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    struct = jax.ShapeDtypeStruct(value.shape, value.dtype)
    if _is_key(value.dtype):  # the key data [..., 2]: the same spec, the trailing axis unsharded
      struct = jax.eval_shape(jax.random.key_data, struct)
    structs.append((names, jax.ShapeDtypeStruct(struct.shape, struct.dtype, sharding=sharding)))
  return leaves, treedef, _nest(structs, field), [_entry(n, v) for n, _, v in leaves]


def _rebuild(leaves, treedef, restored: dict, saved: list[dict]):
  impls = {e["path"]: e.get("key_impl") for e in saved}
  out = []
  for names, leaf, _ in leaves:
    value = restored
    for name in names:
      value = value[name]
    if impls["/".join(names)] is not None:
      value = jax.random.wrap_key_data(value, impl=impls["/".join(names)])
    out.append(leaf.replace(value) if _is_variable(leaf) else value)
  return jax.tree_util.tree_unflatten(treedef, out)


def _compare(saved: list[dict], wanted: list[dict], where: str, what: str) -> None:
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


def _check_json(field: str, value):
  if value is None:
    return None
  if not isinstance(value, dict):
    fail(field, "type", "a JSON object (dict) or None", type(value).__name__)
  try:
    return json.loads(json.dumps(value, allow_nan=False))
  except (TypeError, ValueError) as err:
    fail(field, "value", "JSON-serialisable", f"{type(err).__name__}: {err}")


def _check_step(step) -> int:
  integral = is_int(step) or (isinstance(step, jax.Array) and jnp.issubdtype(step.dtype, jnp.integer))
  if not integral or np.ndim(step):
    fail("step", "type", "a non-negative integer", repr(step))
  if int(step) < 0:
    fail("step", "value", "a non-negative integer", int(step))
  return int(step)


# ---------------------------------------------------------------------------------------------------
# The train state


class Restored(NamedTuple):
  step: int
  state: Any
  data_state: dict | None
  metadata: dict | None


class Checkpointer:
  """Steps of a train state in `directory` (usually `checkpoint_dir(workdir)`) over Orbax.

  keep: how many of the latest steps stay (None: all); interval: `save` writes steps that are
  multiples of it (or any step with force=True); async_save: `save` returns once the arrays are copied
  off the devices (so the caller may donate or overwrite them) and the files are written in the
  background; `wait()` makes them durable. read_only: never creates, saves or cleans up (restoring
  from another run's directory). All processes call every method (Orbax coordinates the hosts).
  """

  def __init__(self, directory, *, keep: int | None = 3, interval: int = 1, async_save: bool = True,
               read_only: bool = False):
    positive = lambda v: is_int(v) and v >= 1  # noqa: E731
    if not (keep is None or positive(keep)):
      fail("Checkpointer", "keep", "a positive integer or None", keep)
    if not positive(interval):
      fail("Checkpointer", "interval", "a positive integer", interval)
    directory = os.fspath(directory)
    self.directory = directory if "://" in directory else os.path.abspath(directory)
    self.read_only = read_only
    # Exactly every `interval` steps (plus preemption); Orbax's default would also save the first step.
    decide = policies.AnySavePolicy([policies.FixedIntervalPolicy(interval),
                                     policies.PreemptionCheckpointingPolicy()])
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, save_decision_policy=decide, enable_async_checkpointing=async_save,
        create=not read_only, read_only=read_only, cleanup_tmp_directories=not read_only)
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def __enter__(self) -> Checkpointer:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def all_steps(self) -> list[int]:
    """Saved steps, ascending; a writer's list includes a step whose async save is still running."""
    if self.read_only:
      self._manager.reload()  # another process may be writing this directory
    return sorted(int(s) for s in self._manager.all_steps())

  def latest_step(self) -> int | None:
    steps = self.all_steps()
    return steps[-1] if steps else None

  def wait(self) -> None:
    """Blocks until every started save is committed (renamed into place)."""
    self._manager.wait_until_finished()

  def close(self) -> None:
    self._manager.close()  # waits for pending saves first

  def save(self, step, state, *, data_state: dict | None = None, metadata: dict | None = None,
           force: bool = False) -> bool:
    """Saves `state` (a pytree of arrays: nnx.State, optax states, typed PRNG keys, None entries) as
    `step`; returns whether it wrote. Without force a step off the interval, or not above the latest
    step, is skipped; with force an already saved step raises."""
    step = _check_step(step)
    if self.read_only:
      fail(self.directory, "save", "a writable Checkpointer", "read_only=True")
    data_state, metadata = _check_json("data_state", data_state), _check_json("metadata", metadata)
    if not force and not self._manager.should_save(step):
      return False
    if force and step in self.all_steps():
      fail(self.directory, "step", f"a step not saved yet (saved: {self.all_steps()})", step)
    stored, leaves = _to_stored(state, "state")
    extra = {"data_state": data_state, "metadata": metadata}
    tree = {"format": _FORMAT, "leaves": leaves, "items": [k for k, v in extra.items() if v is not None],
            "versions": {"jax": jax.__version__, "flax": flax.__version__, "orbax": ocp.__version__}}
    args = {"state": ocp.args.StandardSave(stored), "tree": ocp.args.JsonSave(tree)}
    args.update({k: ocp.args.JsonSave(v) for k, v in extra.items() if v is not None})
    return bool(self._manager.save(step, args=ocp.args.Composite(**args), force=force))

  def restore(self, abstract_state, step=None) -> Restored:
    """Restores `step` (default: the latest) straight into the shardings of `abstract_state` (a pytree
    of `jax.ShapeDtypeStruct`s with `.sharding`, or arrays; any layout, not necessarily the saved one;
    a leaf without a sharding goes to the first device). The tree must match the saved one in paths,
    shapes and dtypes; nnx Variables come back with the template's metadata."""
    self.wait()  # a step still being written by this Checkpointer is listed already
    steps = self.all_steps()
    if not steps:
      state = "an empty directory" if os.path.isdir(self.directory) else "no such directory"
      fail(self.directory, "checkpoint", "a committed step", f"none ({state})")
    step = steps[-1] if step is None else _check_step(step)
    if step not in steps:
      fail(self.directory, "step", f"one of the saved steps {steps}", step)
    where = os.path.join(self.directory, str(step))
    tree = self._manager.restore(step, args=ocp.args.Composite(tree=ocp.args.JsonRestore()))["tree"]
    leaves, treedef, target, wanted = _template(abstract_state, "abstract_state")
    _compare(tree["leaves"], wanted, where, "abstract_state")
    items = [k for k in tree.get("items", []) if k in _OPTIONAL_ITEMS]
    args = {"state": ocp.args.StandardRestore(target), **{k: ocp.args.JsonRestore() for k in items}}
    restored = self._manager.restore(step, args=ocp.args.Composite(**args))
    state = _rebuild(leaves, treedef, restored["state"], tree["leaves"])
    return Restored(step, state, restored["data_state"] if "data_state" in items else None,
                    restored["metadata"] if "metadata" in items else None)


# ---------------------------------------------------------------------------------------------------
# The frozen base: written once, fingerprinted


@jax.jit
def _leaf_stats(x: jax.Array) -> jax.Array:
  """[sum |x|, sum x, sum x^2, sum x*w] in fp32 with w a pattern along the last axis (it tells
  permuted weights apart); a full reduction, so it works on any sharding without gathering."""
  x = jnp.atleast_1d(x).astype(jnp.float32)
  w = (jnp.arange(x.shape[-1]) % 7 - 3).astype(jnp.float32)
  return jnp.stack([jnp.sum(jnp.abs(x)), jnp.sum(x), jnp.sum(x * x), jnp.sum(x * w)])


# Leaves up to this many elements are summed on the host in float64: one jitted reduction per leaf shape cost
# more in compiles than the sums themselves for the small leaves (norms, biases, LoRA factors, tiny models).
_HOST_STATS_MAX = 1 << 20


def _stats(x) -> np.ndarray:
  """`_leaf_stats` of one leaf: on the host for a small, fully addressable one, else on its devices."""
  if int(np.prod(np.shape(x))) <= _HOST_STATS_MAX and getattr(x, "is_fully_addressable", True):
    x = np.atleast_1d(np.asarray(x)).astype(np.float64)
    w = (np.arange(x.shape[-1]) % 7 - 3).astype(np.float64)
    return np.array([np.sum(np.abs(x)), np.sum(x), np.sum(x * x), np.sum(x * w)])
  return np.asarray(_leaf_stats(x))


def fingerprint(params, *, checked_leaves: int | None = None) -> dict:
  """{"leaves": path/shape/dtype of every leaf, "checksums": {path: 4 sums}} of every leaf (or of the
  `checked_leaves` largest): one reduction pass over the weights, cheap next to writing them, and it tells
  apart two backbones of one architecture and a base with one corrupt or swapped tensor."""
  leaves, _ = _walk(params, "params")
  chosen = range(len(leaves))
  if checked_leaves is not None:
    sizes = [-int(np.prod(v.shape)) for _, _, v in leaves]
    chosen = sorted(np.argsort(sizes, kind="stable")[:checked_leaves])
  checksums = {}
  for i in chosen:
    names, _, value = leaves[i]
    value = jax.random.key_data(value) if _is_key(value.dtype) else value
    checksums["/".join(names)] = [float(s) for s in _stats(value)]
  return {"format": _FORMAT, "leaves": [_entry(n, v) for n, _, v in leaves], "checksums": checksums}


def check_fingerprint(expected: dict, actual: dict, where: str, what: str = "expected") -> None:
  """Raises (naming the first differing leaf) unless two fingerprints describe the same weights: the same
  leaves, and every leaf `expected` has a checksum of is summed in `actual` too and agrees to 1e-4 of its
  scale (fp32 reduction order differs between shardings). Fingerprints written before every leaf was
  summed (the 4 largest) are checked on those."""
  _compare(actual["leaves"], expected["leaves"], where, what)
  for path, want in expected["checksums"].items():
    have = actual["checksums"].get(path)
    if have is None:
      fail(where, f"leaf {path!r} checksum", f"a checksum of it ({what} has one)", "none in the fingerprint")
    scale = np.array([want[0], want[0], want[2], 3 * want[0]]) + 1e-30
    if np.any(np.abs(np.subtract(want, have)) > 1e-4 * scale):
      raise ValueError(f"{where}: leaf {path!r} checksum: expected {want} ({what}), got {have}: "
                       "different weights (another backbone, or corrupt files)")


def _sync(name: str) -> None:
  if jax.process_count() > 1:  # a device barrier: reusable names, unlike Orbax's process barriers
    multihost_utils.sync_global_devices(f"hydra0_jax.checkpoint.{name}")


def save_frozen(directory, params) -> dict:
  """Writes the frozen base into `directory` (usually `frozen_dir(workdir)`) once, atomically: Orbax
  into a hidden temporary folder, then fingerprint.json, then one rename. If `directory` already holds
  the same weights it is kept; different weights raise. Returns the fingerprint (store it in the
  checkpoints' metadata and pass it to `restore_frozen(expect=...)` on resume). Local or mounted
  (POSIX) paths; every process calls it."""
  directory = os.path.abspath(os.fspath(directory))
  fp = fingerprint(params)
  if os.path.exists(directory):
    if not os.path.isfile(os.path.join(directory, FINGERPRINT)):
      fail(directory, FINGERPRINT, "a frozen checkpoint written by save_frozen", "an unknown directory")
    existing = read_json(os.path.join(directory, FINGERPRINT))
    check_fingerprint(existing, fp, directory, "the frozen base saved there")
    return existing
  tmp = os.path.join(os.path.dirname(directory), f".{os.path.basename(directory)}.partial")
  primary = jax.process_index() == 0
  if primary and os.path.exists(tmp):
    shutil.rmtree(tmp)  # left by a killed save_frozen
  _sync("frozen_start")
  stored, _ = _to_stored(params, "params")
  with ocp.StandardCheckpointer() as writer:
    writer.save(os.path.join(tmp, "params"), stored)
    writer.wait_until_finished()
  if primary:
    write_json(os.path.join(tmp, FINGERPRINT), fp)
    os.rename(tmp, directory)
  _sync("frozen_done")
  return fp


def restore_frozen(directory, abstract, *, expect: dict | None = None):
  """The frozen base from `directory` into the shardings of `abstract` (as `Checkpointer.restore`).
  Raises naming the first differing leaf if `abstract` has other paths, shapes or dtypes, if `expect`
  (a fingerprint from the run being resumed) describes other weights, or if the restored weights do
  not match the stored checksums."""
  directory = os.path.abspath(os.fspath(directory))
  path = os.path.join(directory, FINGERPRINT)
  if not os.path.isfile(path):
    fail(directory, FINGERPRINT, "a frozen checkpoint written by save_frozen", "no such file")
  saved = read_json(path)
  leaves, treedef, target, wanted = _template(abstract, "abstract")
  _compare(saved["leaves"], wanted, directory, "abstract")
  if expect is not None:
    check_fingerprint(expect, saved, directory, "the resumed run's backbone")
  with ocp.StandardCheckpointer() as reader:
    stored = reader.restore(os.path.join(directory, "params"), target)
  params = _rebuild(leaves, treedef, stored, saved["leaves"])
  check_fingerprint(saved, fingerprint(params), directory, FINGERPRINT)
  return params
