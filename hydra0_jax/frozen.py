"""The frozen base of a run: written once, fingerprinted (architecture.md §4 "Checkpoints"). Paper §2.2
freezes the backbone except the patch embedding, LoRA and adapters, so the large frozen part is stored
once per run (`<workdir>/frozen/`: params/ (Orbax) and fingerprint.json, checkpoint.frozen_dir) and each
train-state checkpoint names it by its fingerprint. A converted pretrained checkpoint's backbone/
(convert/export.py) has the same layout.

A fingerprint sums every leaf four ways (`fingerprint`): cheap next to writing the weights, and it tells
two backbones of one architecture apart, and a base with one corrupt or swapped tensor.
"""

from __future__ import annotations

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from hydra0_jax import stored_tree
from hydra0_jax.checkpoint import FINGERPRINT
from hydra0_jax.files import fail, read_json, write_json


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
  leaves, _ = stored_tree.walk(params, "params")
  chosen = range(len(leaves))
  if checked_leaves is not None:
    sizes = [-int(np.prod(v.shape)) for _, _, v in leaves]
    chosen = sorted(np.argsort(sizes, kind="stable")[:checked_leaves])
  checksums = {}
  for i in chosen:
    names, _, value = leaves[i]
    value = jax.random.key_data(value) if stored_tree.is_key(value.dtype) else value
    checksums["/".join(names)] = [float(s) for s in _stats(value)]
  return {"format": stored_tree.FORMAT, "leaves": [stored_tree.entry(n, v) for n, _, v in leaves], "checksums": checksums}


def check_fingerprint(expected: dict, actual: dict, where: str, what: str = "expected") -> None:
  """Raises (naming the first differing leaf) unless two fingerprints describe the same weights: the same
  leaves, and every leaf `expected` has a checksum of is summed in `actual` too and agrees to 1e-4 of its
  scale (fp32 reduction order differs between shardings). Fingerprints written before every leaf was
  summed (the 4 largest) are checked on those."""
  stored_tree.compare(actual["leaves"], expected["leaves"], where, what)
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
    multihost_utils.sync_global_devices(f"hydra0_jax.frozen.{name}")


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
  stored, _ = stored_tree.to_stored(params, "params")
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
  leaves, treedef, target, wanted = stored_tree.template(abstract, "abstract")
  stored_tree.compare(saved["leaves"], wanted, directory, "abstract")
  if expect is not None:
    check_fingerprint(expect, saved, directory, "the resumed run's backbone")
  with ocp.StandardCheckpointer() as reader:
    stored = reader.restore(os.path.join(directory, "params"), target)
  params = stored_tree.rebuild(leaves, treedef, stored, saved["leaves"])
  check_fingerprint(saved, fingerprint(params), directory, FINGERPRINT)
  return params
