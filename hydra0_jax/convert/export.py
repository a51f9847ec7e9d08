"""Converted checkpoints: the Orbax directory `python -m hydra0_jax.convert` writes, and reading it back.

Layout (one model, DiT or VAE):
  <dir>/hydra0_converted.json   manifest: format, kind ("dit" | "vae"), model (--model), source path,
                                layout ("official" | "diffusers" | ...), config (DiTConfig / VAEConfig
                                fields), dtype, parameters, bytes, unused source tensors, skipped .pth
  <dir>/backbone/               frozen.save_frozen's layout: params/ (Orbax, a nested dict by
                                parameter path) and fingerprint.json (`frozen.fingerprint`), so
                                `frozen.restore_frozen(<dir>/backbone, abstract params)` reads it too
Two experts (Wan2.2-A14B): the manifest holds experts ["high", "low"], boundary and expert_dirs; each
expert is a complete one-model directory <dir>/high/, <dir>/low/ (point the trainer, which tunes one
expert at a time, at one of them: `--config.model.pretrained=<dir>/high`).

Why this and not the trainer's frozen/ directly: frozen/ holds the *frozen part* of a world model (the
backbone minus the trained patch embedding, plus LoRA/adapter choices of one run), so it depends on the
training config; the converted backbone is the whole DiT, and the trainer's pretrained path
(`resume.resume_plan` -> `convert.load_pretrained`) splits it by the run's filter.

Memory (what the importer promises: never two model copies in host memory): the writer stores the
numpy buffers of `diffusers_wan.fill_buffers` through Orbax's `NumpyHandler` with
`deepcopy_host_arrays=False` (the default deep-copies every array), without OCDBT (whose write path
buffered another +80 % of a 400 MB model, orbax-checkpoint 0.12.8) and in 8 MiB zarr chunks
(`CHUNK_BYTES`); the fingerprint is computed on CPU jax arrays that alias the buffers. Reading restores
with `restore_concurrent_gb=1`.
"""

from __future__ import annotations

import dataclasses
import logging
import os

import flax
import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from hydra0_jax import checkpoint
from hydra0_jax import frozen as frozen_lib
from hydra0_jax.files import fail, read_json, write_json

MANIFEST = checkpoint.CONVERTED
BACKBONE = "backbone"
FORMAT = 1
KINDS = ("dit", "vae")
# Zarr chunks of at most this size. Tensorstore compresses each chunk in its own buffer, several at a
# time, so the write costs a few chunks per thread; unchunked, a stacked kernel is one chunk (the A14B
# fp32 FFN kernel: 11 GB). Measured on one 400 MB leaf (2 cores, orbax 0.12.8): unchunked +95 %, 64 MiB
# chunks +75 %, 8 MiB chunks +16 % (with the fingerprint).
CHUNK_BYTES = 8 * 2**20
GROUP_BYTES = 2**30  # leaves restored per Orbax call (`read_params`)


def is_converted(path) -> bool:
  return os.path.isfile(os.path.join(os.fspath(path), MANIFEST))


def nest(flat: dict[str, object]) -> dict:
  """{"a.b.c": x} -> {"a": {"b": {"c": x}}}: the tree `frozen.save_frozen` stores for an nnx.State
  whose flat paths are ("a", "b", "c")."""
  root: dict = {}
  for dotted, value in flat.items():
    node = root
    *parents, leaf = dotted.split(".")
    for name in parents:
      node = node.setdefault(name, {})
    node[leaf] = value
  return root


def _writer() -> ocp.Checkpointer:
  registry = ocp.type_handlers.create_type_handler_registry(
      (np.ndarray, ocp.type_handlers.NumpyHandler(deepcopy_host_arrays=False)),
      (jax.Array, ocp.type_handlers.ArrayHandler()))
  handler = ocp.PyTreeCheckpointHandler(type_handler_registry=registry, use_ocdbt=False, save_concurrent_gb=1)
  return ocp.Checkpointer(handler)


class _DropMessage(logging.Filter):
  def __init__(self, text: str):
    super().__init__()
    self.text = text

  def filter(self, record) -> bool:
    return self.text not in record.getMessage()


def write_params(directory: str, flat: dict[str, np.ndarray]) -> dict:
  """Writes {dotted path: array} as `directory`/params + fingerprint.json (module docstring); returns the
  fingerprint. The arrays are not copied (numpy buffers: do not modify them until this returns)."""
  cpu = jax.devices("cpu")[0]
  aliases = {k: jax.device_put(v, cpu, may_alias=True) if isinstance(v, np.ndarray) else v
             for k, v in flat.items()}
  fingerprint = frozen_lib.fingerprint(nest(aliases))
  del aliases
  os.makedirs(directory, exist_ok=True)
  tree = nest(flat)
  chunked = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=CHUNK_BYTES), tree)
  quiet = _DropMessage("Skipping merge of OCDBT checkpoints")  # true of every non-OCDBT save
  logging.getLogger("absl").addFilter(quiet)
  try:
    with _writer() as writer:
      writer.save(os.path.join(os.path.abspath(directory), "params"),
                  args=ocp.args.PyTreeSave(tree, save_args=chunked))
  finally:
    logging.getLogger("absl").removeFilter(quiet)
  write_json(os.path.join(directory, checkpoint.FINGERPRINT), fingerprint)
  return fingerprint


def _groups(flat, limit: int):
  """[[(path, var)]]: leaves in groups of at most `limit` bytes (a larger leaf alone), in order."""
  groups, size = [[]], 0
  for path, var in flat:
    nbytes = int(np.prod(var.shape)) * np.dtype(var.dtype).itemsize
    if groups[-1] and size + nbytes > limit:
      groups.append([])
      size = 0
    groups[-1].append((path, var))
    size += nbytes
  return groups


def read_params(directory: str, abstract: nnx.State) -> nnx.State:
  """The parameters in `directory` (`write_params`) as `abstract` (paths, shapes, dtypes must match;
  errors name the first differing leaf), checked against the stored checksums.

  Restored as numpy in groups of about `GROUP_BYTES` and moved to the default device one leaf at a
  time (a transfer finished before the next, so its host copy is freed): restoring everything in one
  Orbax call held about two model copies at its peak (orbax-checkpoint 0.12.8, 2 GB model: 1.9x),
  per-leaf calls cost ~0.4 s each, groups cost the model plus about one group."""
  saved = read_json(os.path.join(directory, checkpoint.FINGERPRINT))
  flat = list(nnx.to_flat_state(abstract))
  wanted = frozen_lib.fingerprint(abstract, checked_leaves=0)
  frozen_lib.check_fingerprint(wanted, {**saved, "checksums": {}}, directory, "the model config")
  leaves = []
  with ocp.Checkpointer(ocp.PyTreeCheckpointHandler(restore_concurrent_gb=1)) as reader:
    for group in _groups(flat, GROUP_BYTES):
      structs = nest({".".join(map(str, p)): jax.ShapeDtypeStruct(v.shape, v.dtype) for p, v in group})
      as_numpy = jax.tree.map(lambda s: ocp.RestoreArgs(restore_type=np.ndarray, dtype=s.dtype), structs)
      restored = reader.restore(os.path.join(os.path.abspath(directory), "params"), args=ocp.args.PyTreeRestore(
          item=structs, restore_args=as_numpy, partial_restore=True))
      for path, var in group:
        node = restored
        for name in path[:-1]:
          node = node[str(name)]
        value = jax.device_put(node.pop(str(path[-1])), may_alias=True).block_until_ready()  # uncommitted
        leaves.append((path, var.replace(value=value)))
      del restored
  params = nnx.from_flat_state(leaves)
  frozen_lib.check_fingerprint(saved, frozen_lib.fingerprint(params), directory, checkpoint.FINGERPRINT)
  return params


def write_manifest(directory: str, record: dict) -> dict:
  """Writes `record` (+ format, versions) as the manifest; returns what was written, as JSON reads it."""
  versions = {"jax": jax.__version__, "flax": flax.__version__, "orbax": ocp.__version__}
  write_json(os.path.join(directory, MANIFEST), {"format": FORMAT, **record, "versions": versions})
  return read_json(os.path.join(directory, MANIFEST))


def read_manifest(path: str) -> dict:
  manifest = read_json(os.path.join(path, MANIFEST))
  where = os.path.join(path, MANIFEST)
  if manifest.get("format") != FORMAT:
    fail(where, "format", FORMAT, manifest.get("format"))
  if manifest.get("kind") not in KINDS:
    fail(where, "kind", f"one of {KINDS}", manifest.get("kind"))
  return manifest


def config_record(config) -> dict:
  """A DiTConfig / VAEConfig as JSON (tuples become lists)."""
  return dataclasses.asdict(config)


def _config(manifest: dict, where: str, **overrides):
  fields = dict(manifest["config"])
  if manifest["kind"] == "vae":
    from hydra0_jax.models.vae import VAEConfig as cls  # noqa: PLC0415
  else:
    from hydra0_jax.models.configs import DiTConfig as cls  # noqa: PLC0415
  unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
  if unknown:
    fail(where, "config", f"{cls.__name__} fields", f"unknown fields {unknown} (written by a newer version?)")
  return cls(**{**fields, **overrides})


def _abstract(kind: str, config):
  if kind == "vae":
    from hydra0_jax.models import vae  # noqa: PLC0415

    return vae.abstract_params(config)
  from hydra0_jax.models import dit  # noqa: PLC0415

  return dit.abstract_params(config)


def _load_one(path: str, manifest: dict, overrides: dict):
  """(config, params) of a one-model directory; params come in the requested param_dtype (the stored
  dtype by default), cast leaf by leaf."""
  where = os.path.join(path, MANIFEST)
  stored = _config(manifest, where)
  config = _config(manifest, where, **overrides)
  params = read_params(os.path.join(path, BACKBONE), _abstract(manifest["kind"], stored))
  if config.param_dtype == stored.param_dtype:
    return config, params
  flat = list(nnx.to_flat_state(params))
  del params
  for i, (names, var) in enumerate(flat):  # one leaf at a time, each old one freed as it goes
    flat[i] = (names, var.replace(value=var.get_value().astype(config.param_dtype)))
    del var
  return config, nnx.from_flat_state(flat)


def load_converted(path: str, *, model: str | None = None, expert: str | None = None, **overrides):
  """`(config, params)` of a converted directory, as `convert.load_pretrained` returns them (two experts:
  `{"high": ..., "low": ...}` and a config with experts and boundary, or `expert=` for one)."""
  from hydra0_jax.convert.pretrained import check_model  # noqa: PLC0415

  path = os.fspath(path)
  manifest = read_manifest(path)
  overrides = dict(overrides)
  boundary = overrides.pop("boundary", manifest.get("boundary"))
  experts = manifest.get("experts") or []
  if not experts:
    if expert is not None:
      fail(path, "expert", "none (a single-expert checkpoint)", repr(expert))
    config, params = _load_one(path, manifest, overrides)
    check_model(model, config, path)
    return config, params
  dirs = {name: os.path.join(path, manifest["expert_dirs"][name]) for name in experts}
  if expert is not None:
    if expert not in dirs:
      fail(path, "expert", f"one of {experts}", repr(expert))
    return _load_one(dirs[expert], read_manifest(dirs[expert]), overrides)
  loaded = {name: _load_one(d, read_manifest(d), overrides) for name, d in dirs.items()}
  config = dataclasses.replace(loaded[experts[0]][0], experts=tuple(experts), boundary=float(boundary))
  check_model(model, config, path)
  return config, {name: params for name, (_, params) in loaded.items()}
