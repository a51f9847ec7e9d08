"""Checkpoints through Orbax: the train state (async, atomic, with the data-iterator state) and the layout
of a run's workdir (architecture.md §4 "Checkpoints"). Paper §2.2 freezes the backbone except the patch
embedding, LoRA and adapters, so only that part, its optimizer state, the EMA, the step and the key change
from save to save; the large frozen base is written once (frozen.py). The stored format of a pytree is
stored_tree.py's.

Layout of a run's workdir (`checkpoint_dir`, `frozen_dir`):
  <workdir>/checkpoints/<step>/  `Checkpointer`, one Orbax step per save, with the items
      state/       the arrays, a nested dict by tree path (typed PRNG keys stored as their key data)
      tree/        JSON: each leaf's path, shape, dtype (and PRNG impl); the optional items present
      data_state/  JSON: the grain iterator's `get_state()` (when given)
      metadata/    JSON: config, mesh, versions, the frozen base's fingerprint ... (when given)
  <workdir>/frozen/              `frozen.save_frozen`: params/ (Orbax) and fingerprint.json, written once

Where a run starts (the resume order) is `hydra0_jax/resume.py`.

Atomicity (verified with orbax-checkpoint 0.12.8 on a POSIX filesystem; tests/test_checkpoint.py kills
a process during an async save): Orbax writes a step into `<step>.orbax-checkpoint-tmp` and renames it
when every item is written, so a killed save leaves the previous step the latest; step listings skip
the temporary directories, and a writing `Checkpointer` deletes them (in the background from when it
opens, done before its first save). `frozen.save_frozen`
renames a complete temporary folder into place the same way.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as policies

from hydra0_jax import stored_tree
from hydra0_jax.files import fail, is_int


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
    stored, leaves = stored_tree.to_stored(state, "state")
    extra = {"data_state": data_state, "metadata": metadata}
    tree = {"format": stored_tree.FORMAT, "leaves": leaves, "items": [k for k, v in extra.items() if v is not None],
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
    leaves, treedef, target, wanted = stored_tree.template(abstract_state, "abstract_state")
    stored_tree.compare(tree["leaves"], wanted, where, "abstract_state")
    items = [k for k in tree.get("items", []) if k in _OPTIONAL_ITEMS]
    args = {"state": ocp.args.StandardRestore(target), **{k: ocp.args.JsonRestore() for k in items}}
    restored = self._manager.restore(step, args=ocp.args.Composite(**args))
    state = stored_tree.rebuild(leaves, treedef, restored["state"], tree["leaves"])
    return Restored(step, state, restored["data_state"] if "data_state" in items else None,
                    restored["metadata"] if "metadata" in items else None)
