"""Shipped trained models: a run's weights as a small folder in the repository (`weights/<name>/`).

  python -m hydra0_jax.train.weights export --run RUN --out weights/NAME [--step N] [--card-json FILE]
      [--no-ema] [--overwrite]

`export` writes, atomically (into `<out>.tmp`, then one rename):
  config.json      the run's config, the JSON object its checkpoint metadata stores (train/loop.py);
                   read back with `inference.run_config` (keys added to the code later keep defaults)
  params-00000-of-0000N.safetensors
                   the FULL parameters (trainable + frozen; the EMA weights when the run kept them),
                   keyed by '.'-joined nnx paths, floating arrays in bf16 (`dtype`), integer arrays as
                   they are; whole tensors packed into shards of at most `max_shard_bytes` (15 MiB),
                   a top-level module kept in one shard when it fits; a tensor over the limit is an
                   error naming it. All files together at most `max_total_bytes` (48 MiB).
  index.json       {"format": "hydra0_jax.weights", "version", "step", "ema", "dtype", "parameters",
                   "bytes", "files", "source", "tensors": {key: {"file", "dtype", "shape"}}}: each
                   tensor's shard and its dtype / shape as trained (loading casts back to them)
  model_card.md    the caller's sections (`card`: {heading: text}; "title" names the page) and a
                   generated table: step, parameters, bytes, corpus, seed, steps, condition, codec,
                   the export command

Everything that takes a run takes the folder: `inference.load_run` (so `python -m hydra0_jax.generate
--checkpoint weights/NAME` and the rollout notebook) and `--config.init_from=weights/NAME` (loop.py:
the parameters split by the new run's filter, fresh optimizer, EMA a copy, step 0). `load(path)` gives
(config, params) without a mesh. Errors name the folder, the file, the tensor and what differs.
Single host: `export` gathers the parameters on one device.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx
from safetensors import safe_open
from safetensors.numpy import save_file

from hydra0_jax.checkpoint import WEIGHTS_FORMAT, WEIGHTS_INDEX, is_weights_dir  # noqa: F401 (re-exported)
from hydra0_jax.files import is_int, read_json, write_json, write_text
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import step as step_lib

VERSION = 1
CONFIG, INDEX, CARD = "config.json", WEIGHTS_INDEX, "model_card.md"
MIB = 2**20
MAX_FILE_BYTES = 16 * MIB  # the repository's limit for one file
MAX_SHARD_BYTES = 15 * MIB  # shards stay under it with room to spare
MAX_TOTAL_BYTES = 48 * MIB  # one shipped model, all files


def shard_name(i: int, count: int) -> str:
  return f"params-{i:05d}-of-{count:05d}.safetensors"


def _key_name(key) -> str:
  for attr in ("key", "idx", "name"):  # DictKey, SequenceKey, GetAttrKey
    if hasattr(key, attr):
      return str(getattr(key, attr))
  return str(key)


def _is_variable(x) -> bool:
  return isinstance(x, nnx.Variable)


def _flatten(params, where: str):
  """[(key, leaf, value)], treedef: '.'-joined nnx paths; the values are arrays or ShapeDtypeStructs."""
  flat, treedef = jax.tree_util.tree_flatten_with_path(params, is_leaf=_is_variable)
  out, seen = [], set()
  for path, leaf in flat:
    key = ".".join(_key_name(k) for k in path)
    if key in seen:
      raise ValueError(f"{where}: parameter {key!r}: expected a '.'-joined path no other parameter shares, got a "
                       "collision")
    seen.add(key)
    out.append((key, leaf, leaf.get_value() if _is_variable(leaf) else leaf))
  return out, treedef


def _mib(n: int) -> str:
  return f"{n / MIB:.2f} MiB"


# ----------------------------------------------------------------------------------- export


def _header_bytes(key: str, shape) -> int:
  """An upper bound of a tensor's entry in a safetensors header (20-digit offsets)."""
  return len(json.dumps({key: {"dtype": "BF16", "shape": list(shape), "data_offsets": [10**19, 10**19]}})) + 8


_SHARD_BASE = 8 + 64 + 8  # the header length, {"__metadata__": ...}, padding


def plan_shards(arrays: dict, max_shard_bytes: int) -> list[list[str]]:
  """Whole tensors (sorted keys) into shards of at most `max_shard_bytes` on disk; a new shard starts at
  a top-level module (the first key part) that fits one shard whole but not the rest of this one."""
  cost = {k: int(v.nbytes) + _header_bytes(k, v.shape) for k, v in arrays.items()}
  room = max_shard_bytes - _SHARD_BASE
  shards, current, used = [], [], 0
  for _, group in itertools.groupby(sorted(arrays), key=lambda k: k.split(".")[0]):
    group = list(group)
    size = sum(cost[k] for k in group)
    if current and used + size > room and size <= room:
      shards, current, used = shards + [current], [], 0
    for key in group:
      if cost[key] > room:
        raise ValueError(f"params: tensor {key!r} {tuple(arrays[key].shape)} {arrays[key].dtype}: expected at most "
                         f"{_mib(room)} to fit one shard of max_shard_bytes = {_mib(max_shard_bytes)}, got "
                         f"{_mib(int(arrays[key].nbytes))} (a model this size is not shipped in the repository)")
      if current and used + cost[key] > room:
        shards, current, used = shards + [current], [], 0
      current.append(key)
      used += cost[key]
  return shards + ([current] if current else [])


def _check_card(card) -> dict:
  if card is None:
    return {}
  if not isinstance(card, dict):
    raise ValueError(f"card: expected None or {{section heading: markdown text}}, got {type(card).__name__}")
  for heading, text in card.items():
    if not isinstance(heading, str) or not isinstance(text, str):
      raise ValueError(f"card: expected {{section heading: markdown text}} (strings), got {heading!r}: "
                       f"{type(text).__name__}")
  return dict(card)


def _card(name: str, card: dict, info: dict, c: ml_collections.ConfigDict, command: str) -> str:
  """model_card.md: the caller's sections ("title" the page's heading), then the generated ones."""
  card = dict(card)
  lines = [f"# {card.pop('title', name)}", ""]
  for heading, text in card.items():
    lines += [f"## {heading}", "", text.strip(), ""]
  m, d = c.model, c.data
  codecs = {"pixel_shuffle": f"pixel_shuffle (stride {m.codec_stride})",
            "dct": f"dct (stride {m.codec_stride}, {m.codec_channels} channels)"}
  codec = codecs.get(m.codec, f"{m.codec} ({m.codec_path})")
  backbone = m.backbone if m.backbone != "custom" else (
      f"custom: dim {m.dim}, ffn_dim {m.ffn_dim}, heads {m.num_heads}, layers {m.num_layers}, "
      f"text {m.text_dim} x {m.text_len}")
  lora = f"; LoRA rank {m.lora_rank}" if m.lora_rank else ""
  rows = [("step", f"{info['step']} (train.steps {c.train.steps})"),
          ("weights", f"EMA (optim.ema_decay {c.optim.ema_decay})" if info["ema"] else "live (no EMA)"),
          ("parameters", f"{info['parameters']:,} (trainable {info['trainable']:,}, frozen {info['frozen']:,})"),
          ("bytes", f"{info['bytes']:,} in {len(info['files'])} file(s), {info['dtype']}"),
          ("corpus", f"data.generate_preset {d.generate_preset!r}, {d.generate_episodes} episodes; data.roots "
                     f"{', '.join(os.path.basename(os.path.normpath(r)) for r in d.roots)}; window {d.window}"),
          ("seed", str(c.seed)), ("model.condition", str(m.condition)),
          ("model.target / prediction / prior", f"{m.target} / {m.prediction} / {m.prior}"),
          ("codec", codec), ("backbone", backbone),
          ("model.trainable", ", ".join(f"`{t}`" for t in m.trainable) + lora)]
  lines += ["## Details", "", "| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows] + [""]
  lines += ["## Use", "", "```", f"python -m hydra0_jax.generate --checkpoint {info['out']} --episode ROOT:EPISODE "
            "--out out.mp4", f"python -m hydra0_jax.train --config CONFIG --config.init_from={info['out']}", "```",
            "", "## Export", "", "```", command, "```", ""]
  return "\n".join(lines)


def export(workdir, out_dir, *, step: int | None = None, use_ema: bool = True, dtype: str = "bfloat16",
           card: dict | None = None, overwrite: bool = False, max_shard_bytes: int = MAX_SHARD_BYTES,
           max_total_bytes: int = MAX_TOTAL_BYTES, command: str | None = None) -> dict:
  """Writes a run's weights into `out_dir` (module docstring); returns the index it wrote. `command`:
  the export command for the model card (default: the CLI line these arguments make)."""
  from hydra0_jax.train import inference  # noqa: PLC0415 (inference imports this module)

  given = os.fspath(out_dir)  # as the caller wrote it (weights/NAME): the card shows it
  out_dir = os.path.abspath(given)
  if os.path.exists(out_dir) and not overwrite:
    raise ValueError(f"{out_dir}: out: expected a new folder (or overwrite=True / --overwrite), got an existing path")
  limit = max_shard_bytes
  if not is_int(limit) or not 1 <= limit <= MAX_FILE_BYTES:
    raise ValueError(f"max_shard_bytes: expected an integer in [1, {MAX_FILE_BYTES}] (16 MiB a file), got {limit!r}")
  store = jnp.dtype(dtype)
  if not jnp.issubdtype(store, jnp.floating):
    raise ValueError(f"dtype: expected a floating dtype such as 'bfloat16', got {dtype!r}")
  card = _check_card(card)  # before the run is loaded: cheap errors first
  run = os.path.abspath(os.fspath(workdir))
  loaded = inference.load_run(run, step=step, use_ema=use_ema, devices=1)
  metadata = inference.read_metadata(run, loaded.step)  # the stored config JSON, verbatim
  ema = bool(use_ema) and loaded.job.optim.ema_decay is not None
  arrays, tensors = {}, {}
  for key, _, value in _flatten(loaded.params, f"{run}: params")[0]:
    array = np.asarray(jax.device_get(value))
    if jnp.issubdtype(array.dtype, jnp.floating):
      stored = array.astype(store)
    elif jnp.issubdtype(array.dtype, jnp.integer) or array.dtype == np.bool_:
      stored = array
    else:
      raise ValueError(f"{run}: parameter {key!r}: expected a floating, integer or bool array, got {array.dtype}")
    arrays[key] = np.ascontiguousarray(stored)
    tensors[key] = {"file": None, "dtype": str(array.dtype), "shape": list(array.shape)}
  shards = plan_shards(arrays, max_shard_bytes)
  trainable, frozen = step_lib.split_params(loaded.job.model, loaded.params)
  files = [shard_name(i, len(shards)) for i in range(len(shards))]
  count = lambda tree: int(sum(np.prod(np.shape(x)) for x in jax.tree.leaves(tree)))  # noqa: E731
  index = {"format": WEIGHTS_FORMAT, "version": VERSION, "step": int(loaded.step), "ema": ema, "dtype": str(store),
           "parameters": count(loaded.params), "bytes": int(sum(a.nbytes for a in arrays.values())), "files": files,
           "source": {"workdir": run, "step": int(loaded.step)}, "tensors": tensors}
  if command is None:
    command = (f"python -m hydra0_jax.train.weights export --run {os.fspath(workdir)} --out {given}"
               f" --step {int(loaded.step)}" + ("" if use_ema else " --no-ema"))
  tmp = out_dir + ".tmp"
  if os.path.exists(tmp):
    shutil.rmtree(tmp)  # left by a killed export
  os.makedirs(tmp)
  try:
    for name, keys in zip(files, shards):
      path = os.path.join(tmp, name)
      save_file({k: arrays[k] for k in keys}, path, metadata={"format": WEIGHTS_FORMAT})
      if os.path.getsize(path) > max_shard_bytes:  # the plan's bound is conservative: never expected
        raise ValueError(f"{path}: size: expected at most max_shard_bytes = {max_shard_bytes}, got "
                         f"{os.path.getsize(path)}")
      for k in keys:
        tensors[k]["file"] = name
    write_json(os.path.join(tmp, CONFIG), metadata["config"])
    write_json(os.path.join(tmp, INDEX), index)
    info = {**index, "trainable": count(trainable), "frozen": count(frozen), "out": given}
    write_text(os.path.join(tmp, CARD), _card(os.path.basename(out_dir), card, info, loaded.config, command))
    for f in os.listdir(tmp):  # readable by all, like any file of the repository (temporary files are 0600)
      os.chmod(os.path.join(tmp, f), 0o644)
    total = sum(os.path.getsize(os.path.join(tmp, f)) for f in os.listdir(tmp))
    if total > max_total_bytes:
      raise ValueError(f"{out_dir}: size: expected at most max_total_bytes = {_mib(max_total_bytes)} for all files, "
                       f"got {_mib(total)} ({len(files)} shards of {index['parameters']:,} parameters in {store})")
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  if os.path.exists(out_dir):  # overwrite: the old folder leaves only once the new one is complete
    old = out_dir + ".old"
    shutil.rmtree(old, ignore_errors=True)
    os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    shutil.rmtree(old)
  else:
    os.rename(tmp, out_dir)
  return index


# ----------------------------------------------------------------------------------- load


def read_index(path) -> dict:
  """The folder's validated index.json."""
  path = os.path.abspath(os.fspath(path))
  if not os.path.isdir(path):
    raise ValueError(f"{path}: weights: expected a weights folder (python -m hydra0_jax.train.weights export), got "
                     "no such directory")
  index = read_json(os.path.join(path, INDEX))
  where = os.path.join(path, INDEX)
  if not isinstance(index, dict) or index.get("format") != WEIGHTS_FORMAT:
    raise ValueError(f"{where}: format: expected {WEIGHTS_FORMAT!r}, got "
                     f"{index.get('format') if isinstance(index, dict) else type(index).__name__!r}")
  if index.get("version") != VERSION:
    raise ValueError(f"{where}: version: expected {VERSION} (this code's), got {index.get('version')!r}")
  tensors, files = index.get("tensors"), index.get("files")
  if not isinstance(tensors, dict) or not tensors or not isinstance(files, list):
    raise ValueError(f"{where}: tensors / files: expected a non-empty object and a list, got "
                     f"{type(tensors).__name__} / {type(files).__name__}")
  for key, entry in tensors.items():
    if not (isinstance(entry, dict) and entry.get("file") in files and isinstance(entry.get("shape"), list)
            and isinstance(entry.get("dtype"), str)):
      raise ValueError(f"{where}: tensor {key!r}: expected {{'file': one of {files}, 'dtype', 'shape'}}, got {entry!r}")
  return index


def read_config(path) -> ml_collections.ConfigDict:
  """The folder's config, `base_config()` updated with config.json and locked (`inference.run_config`)."""
  from hydra0_jax.train import inference  # noqa: PLC0415 (inference imports this module)

  path = os.path.abspath(os.fspath(path))
  return inference.run_config(read_json(os.path.join(path, CONFIG)), where=os.path.join(path, CONFIG))


def abstract_params(c: ml_collections.ConfigDict) -> nnx.State:
  """The full parameters (trainable + frozen) of the config's model as ShapeDtypeStructs, no mesh."""
  model = config_lib.make_world_model(c)
  init = step_lib.make_init(model, step_lib.make_tx(config_lib.make_optim(c)), ema=False,
                            frozen_dtype=c.model.frozen_dtype or None)
  state, frozen = jax.eval_shape(init, jax.random.key(0))
  return step_lib.merge_params(state["params"], frozen)


def _place(array: np.ndarray, struct):
  sharding = getattr(struct, "sharding", None)
  if sharding is None:
    return jnp.asarray(array)
  return jax.make_array_from_callback(array.shape, sharding, lambda i: array[i])


def fill(path, *abstracts):
  """Each of `abstracts` (nnx.States of ShapeDtypeStructs, optionally with `.sharding`: e.g. the trainable
  and the frozen part of a run) filled from the folder's shards, each array cast to its leaf's dtype and
  put into its sharding. Together they must hold exactly the folder's tensors with their shapes."""
  path = os.path.abspath(os.fspath(path))
  index = read_index(path)
  tensors = index["tensors"]
  parts = [_flatten(a, f"{path}: abstract params") for a in abstracts]
  wanted = [(key, value) for flat, _ in parts for key, _, value in flat]
  if not wanted:
    raise ValueError(f"{path}: abstract params: expected at least one parameter to fill, got none")
  missing = [k for k, _ in wanted if k not in tensors]
  names = {k for k, _ in wanted}
  unexpected = [k for k in tensors if k not in names]
  if missing or unexpected:
    show = lambda keys: f"{keys[:5]}{' ...' if len(keys) > 5 else ''} ({len(keys)})"  # noqa: E731
    raise ValueError(f"{path}: tensors: expected the model's {len(wanted)} parameters, got {len(tensors)}: missing "
                     f"{show(missing) if missing else 'none'}, unexpected {show(unexpected) if unexpected else 'none'}")
  for key, struct in wanted:  # the first differing parameter, in the model's order
    have = tuple(tensors[key]["shape"])
    if have != tuple(struct.shape):
      raise ValueError(f"{path}: parameter {key!r} shape: expected {tuple(struct.shape)} (the model's), got {have} "
                       f"({tensors[key]['file']})")
  want = dict(wanted)
  values = {}
  for name in index["files"]:
    file = os.path.join(path, name)
    if not os.path.isfile(file):
      raise ValueError(f"{file}: shard: expected the file index.json lists, got no such file")
    mine = {k for k, e in tensors.items() if e["file"] == name}
    with safe_open(file, framework="numpy") as reader:
      keys = set(reader.keys())
      if keys != mine:
        extra, lost = sorted(keys - mine), sorted(mine - keys)
        raise ValueError(f"{file}: tensors: expected the {len(mine)} index.json assigns it, got missing {lost[:5]}, "
                         f"unexpected {extra[:5]}")
      for key in sorted(mine):
        array, struct = reader.get_tensor(key), want[key]
        if tuple(array.shape) != tuple(struct.shape):
          raise ValueError(f"{file}: tensor {key!r} shape: expected {tuple(struct.shape)} (index.json and the model), "
                           f"got {tuple(array.shape)}")
        floating = jnp.issubdtype(struct.dtype, jnp.floating)
        if floating != bool(jnp.issubdtype(array.dtype, jnp.floating)):
          raise ValueError(f"{file}: tensor {key!r} dtype: expected a dtype castable to {struct.dtype} (the "
                           f"model's), got {array.dtype}")
        values[key] = _place(np.asarray(array).astype(struct.dtype), struct)
  out = []
  for flat, treedef in parts:
    leaves = [leaf.replace(values[k]) if _is_variable(leaf) else values[k] for k, leaf, _ in flat]
    out.append(jax.tree_util.tree_unflatten(treedef, leaves))
  return tuple(out)


def load(path) -> tuple[ml_collections.ConfigDict, nnx.State]:
  """(config, full parameters) of a weights folder: the config locked (`read_config`), the parameters
  in the model's dtypes on the default device."""
  c = read_config(path)
  (params,) = fill(path, abstract_params(c))
  return c, params


# ----------------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
  os.environ.setdefault("MUJOCO_GL", "egl")
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.train.weights", description=__doc__.splitlines()[0])
  sub = parser.add_subparsers(dest="command", required=True)
  ex = sub.add_parser("export", help="a run's weights into a folder for the repository (weights/NAME)")
  ex.add_argument("--run", required=True, help="the training run's workdir")
  ex.add_argument("--out", required=True, help="the new folder, e.g. weights/NAME")
  ex.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
  ex.add_argument("--card-json", default=None, help="JSON object {section heading: markdown text} for model_card.md")
  ex.add_argument("--no-ema", action="store_true", help="the live weights even when the run kept an EMA")
  ex.add_argument("--overwrite", action="store_true", help="replace an existing folder")
  args = parser.parse_args(argv)
  line = " ".join(["python -m hydra0_jax.train.weights", *(sys.argv[1:] if argv is None else argv)])
  try:
    card = None if args.card_json is None else read_json(args.card_json)
    index = export(args.run, args.out, step=args.step, use_ema=not args.no_ema, card=card, overwrite=args.overwrite,
                   command=line)
  except ValueError as err:
    print(f"python -m hydra0_jax.train.weights: {err}", file=sys.stderr)
    return 2
  print(json.dumps({k: index[k] for k in ("step", "ema", "dtype", "parameters", "bytes", "files")} |
                   {"out": os.path.abspath(args.out)}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
