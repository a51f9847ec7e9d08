"""`python -m hydra0_jax.convert --from DIR --to DIR --model NAME`: a pretrained Wan checkpoint (official
Wan2.1 / Wan2.2 or diffusers layout, safetensors, sharded or not) -> an Orbax checkpoint that
`--config.model.pretrained=DIR` (the trainer) and `convert.load_pretrained` read.

  python -m hydra0_jax.convert --from Wan2.2-TI2V-5B --to ckpt/ti2v-5b --model ti2v-5b
  python -m hydra0_jax.convert --from Wan2.2-I2V-A14B --to ckpt/i2v-a14b --model i2v-a14b   # -> high/, low/
  python -m hydra0_jax.convert --from Wan2.2-TI2V-5B-Diffusers/vae --to ckpt/vae22 --model vae2.2

The source is discovered as in convert/pretrained.py; `--model` (pretrained.MODELS) is checked against
its config before any tensor is read (an error names the field, expected and actual; "auto" accepts
any architecture). Tensors stream one at a time into one preallocated buffer per parameter, which is
written as is (convert/export.py: one model copy in host memory, one expert at a time for A14B). Every
expected parameter must be present with its shape (errors name the tensor); unused source tensors are
listed (an error with --strict) and recorded in the manifest; `.pth` pickles are skipped and listed.
The output is written to `<to>.tmp` and renamed into place; an existing non-empty `--to` is refused
unless `--overwrite`.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

from flax import nnx

from hydra0_jax.convert import diffusers_wan, export, pretrained
from hydra0_jax.models.dit import abstract_params


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.convert", description=__doc__.split("\n\n")[0])
  parser.add_argument("--from", dest="source", required=True, help="the source checkpoint directory")
  parser.add_argument("--to", dest="target", required=True, help="the output directory")
  parser.add_argument("--model", required=True, choices=pretrained.MODELS,
                      help="the expected architecture ('auto': whatever the source config says)")
  parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                      help="stored parameter dtype (the DiT's param_dtype; default float32)")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --to")
  parser.add_argument("--strict", action="store_true", help="unused source tensors are an error")
  parser.add_argument("--quiet", action="store_true", help="no progress bar")
  return parser


def _log(*args) -> None:
  print(*args, flush=True)


def _prepare(target: str, overwrite: bool) -> str:
  if os.path.exists(target) and not os.path.isdir(target):
    raise FileExistsError(f"{target}: --to: expected a directory (or nothing), got a file")
  if os.path.isdir(target) and os.listdir(target) and not overwrite:
    raise FileExistsError(f"{target}: --to: expected an empty or new directory, got one with "
                          f"{len(os.listdir(target))} entries (pass --overwrite to replace it)")
  tmp = target.rstrip(os.sep) + ".tmp"
  if os.path.exists(tmp):
    _log(f"removing {tmp} (left by an interrupted conversion)")
    shutil.rmtree(tmp)
  return tmp


def _commit(tmp: str, target: str) -> None:
  """Renames the finished `tmp` into place; an overwritten target is moved aside to `<to>.old` first and
  deleted last, so an interruption leaves a complete checkpoint at `<to>` or (between the two renames)
  the old one at `<to>.old`, never a partial one at `<to>`."""
  old = None
  if os.path.isdir(target):
    if os.listdir(target):
      old = target.rstrip(os.sep) + ".old"
      if os.path.exists(old):
        shutil.rmtree(old)
      os.rename(target, old)
    else:
      os.rmdir(target)
  os.rename(tmp, target)
  if old is not None:
    shutil.rmtree(old)


def _bar(total: int, quiet: bool):
  from tqdm import tqdm  # noqa: PLC0415

  return tqdm(total=total, unit="tensor", disable=quiet, file=sys.stderr, dynamic_ncols=True)


def _convert_expert(expert: pretrained.ExpertSource, directory: str, record: dict, bar, strict: bool) -> dict:
  buffers, unused = diffusers_wan.fill_buffers(expert.tensors, expert.rules, abstract_params(expert.config),
                                               expert.config.num_layers, progress=lambda name: bar.update(1))
  if unused:
    message = f"{expert.path}: {len(unused)} unused source tensors: {', '.join(unused)}"
    if strict:
      raise ValueError(message + " (--strict)")
    bar.write(message)
  count = sum(b.size for b in buffers.values())
  size = sum(b.nbytes for b in buffers.values())
  export.write_params(os.path.join(directory, export.BACKBONE), buffers)
  del buffers
  info = dict(record, source=os.path.abspath(expert.path), layout=expert.layout,
              config=export.config_record(expert.config), parameters=int(count), bytes=int(size), unused=unused)
  return export.write_manifest(directory, info)


def convert_dit(source: str, tmp: str, model: str, dtype: str, strict: bool, quiet: bool) -> dict:
  dit = pretrained.open_dit(source, param_dtype=dtype)
  pretrained.check_model(model, dit.config, source)
  config = dit.config
  _log(f"source: {source} ({dit.layout} layout, {dit.kind}, {len(dit.experts)} expert(s)); dim {config.dim}, "
       f"{config.num_layers} layers, {config.in_channels} -> {config.out_channels} channels"
       + (f", boundary {config.boundary}" if config.experts else ""))
  if dit.skipped:
    _log(f"skipped (pickle files are never loaded): {', '.join(dit.skipped)}")
  record = dict(kind="dit", model=model, dtype=dtype, skipped=dit.skipped)
  total = sum(len(e.tensors.names()) for e in dit.experts.values())
  with _bar(total, quiet) as bar:
    if dit.boundary is None:
      return _convert_expert(dit.experts[""], tmp, record, bar, strict)
    infos = {name: _convert_expert(e, os.path.join(tmp, name), record, bar, strict)
             for name, e in dit.experts.items()}
  top = dict(record, source=os.path.abspath(source), layout=dit.layout, config=export.config_record(config),
             experts=list(dit.experts), boundary=dit.boundary, expert_dirs={n: n for n in dit.experts},
             parameters=sum(i["parameters"] for i in infos.values()), bytes=sum(i["bytes"] for i in infos.values()),
             unused={n: i["unused"] for n, i in infos.items()})
  return export.write_manifest(tmp, top)


def convert_vae(source: str, tmp: str, model: str, dtype: str, strict: bool) -> dict:
  source = pretrained.vae_path(source)
  skipped = pretrained.pth_files(source) if os.path.isdir(source) else []
  if skipped:
    _log(f"skipped (pickle files are never loaded): {', '.join(skipped)}")
  config, params = pretrained.load_vae(source, strict=strict, model=model, param_dtype=dtype)
  _log(f"source: {source} (Wan VAE {config.name}: z {config.z_dim}, base {config.base_dim})")
  flat = {".".join(map(str, p)): v.get_value() for p, v in nnx.to_flat_state(params)}
  del params
  export.write_params(os.path.join(tmp, export.BACKBONE), flat)
  record = dict(kind="vae", model=model, dtype=dtype, skipped=skipped, source=os.path.abspath(source),
                layout="vae", config=export.config_record(config), parameters=int(sum(v.size for v in flat.values())),
                bytes=int(sum(v.nbytes for v in flat.values())), unused=[])
  return export.write_manifest(tmp, record)


def main(argv=None) -> dict:
  """Runs the conversion; returns the manifest written. Errors raise (ValueError, FileNotFoundError,
  FileExistsError) with the file or field, the expected and the actual value."""
  args = _parser().parse_args(argv)
  source, target = os.path.abspath(args.source), os.path.abspath(args.target)
  if not os.path.exists(source):
    raise FileNotFoundError(f"{source}: --from: expected a checkpoint directory, got no such path")
  if os.path.commonpath([source, target]) in (source, target):
    raise ValueError(f"{target}: --to: expected a directory outside --from {source} (and not above it)")
  started = time.time()
  tmp = _prepare(target, args.overwrite)
  try:
    if args.model in pretrained.VAE_MODELS or (args.model == "auto" and pretrained.is_vae(source)):
      record = convert_vae(source, tmp, args.model, args.dtype, args.strict)
    else:
      record = convert_dit(source, tmp, args.model, args.dtype, args.strict, args.quiet)
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  _commit(tmp, target)
  _log(f"wrote {target}: {record['parameters']:,} parameters, {record['bytes'] / 2**30:.2f} GiB {args.dtype}, "
       f"{time.time() - started:.1f} s")
  return record


if __name__ == "__main__":
  try:
    main()
  except (ValueError, FileNotFoundError, FileExistsError) as err:
    print(f"error: {err}", file=sys.stderr)
    sys.exit(1)
