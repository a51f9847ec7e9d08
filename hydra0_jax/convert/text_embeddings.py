"""Precompute a corpus's caption embeddings with umT5 into the `.npz` that `model.text_encoder = "stored"` reads.

  python -m hydra0_jax.convert.text_embeddings --encoder PIPELINE_OR_TEXT_ENCODER_DIR [--tokenizer tokenizer.json] \\
      --data runs/data/NAME [--data ...] [--captions FILE] --out runs/data/NAME/umt5.npz

Captions come from every episode.json of the corpora (data/layout.py) and / or a text file of one caption a
line; they are deduplicated (first occurrence order), cleaned and tokenized as Wan's pipeline does, and
encoded `--batch-size` at a time (models/umt5_text.py). The file holds `captions[M]`, `embeddings[M, L, D]`
(models/text.py `StoredTextEmbeddings`) and `encoder` (what made it, JSON). Each row keeps the caption's
real tokens and is zero after them; L is the longest caption's token count, not `--length`: the DiT pads its
context with zeros to text_len (models/dit.py), so the trimmed rows give the same context at a fraction of
the size (512 x 4096 float32 is 8 MiB a caption).

Resumable: every `--save-every` batches the captions done so far go to OUT.partial.npz (written atomically),
and a later run with the same encoder skips every caption already in OUT or OUT.partial.npz; the final file
is written atomically (it keeps the captions an earlier OUT had) and the partial file removed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence

import numpy as np

from hydra0_jax.convert.umt5 import load_text_encoder
from hydra0_jax.data import layout
from hydra0_jax.files import fail, load_npz, write_npz
from hydra0_jax.models import umt5_text

STORE_DTYPES = ("float32", "float16")


def corpus_captions(roots: Sequence[str]) -> list[str]:
  """Every episode's caption of the corpora under `roots`, in episode order (duplicates kept)."""
  captions = []
  for root in roots:
    episodes = layout.list_episodes(root)
    if not episodes:
      fail(os.path.join(os.fspath(root), layout.EPISODES), "episodes", "at least one episode folder with an "
           "episode.json", "none")
    captions += [layout.read_episode_info(root, e)["caption"] for e in episodes]
  return captions


def file_captions(path: str) -> list[str]:
  """One caption per line of a UTF-8 text file (blank lines skipped)."""
  with open(path, encoding="utf-8") as f:
    return [line.rstrip("\n") for line in f if line.strip()]


def unique(captions: Sequence[str]) -> list[str]:
  return list(dict.fromkeys(str(c) for c in captions))


def partial_path(out: str) -> str:
  return out[:-len(".npz")] + ".partial.npz" if out.endswith(".npz") else out + ".partial.npz"


def _read_done(path: str, encoder: dict) -> dict[str, np.ndarray]:
  """{caption: rows [n, D]} of an earlier output or partial file, which must come from the same encoder."""
  if not os.path.isfile(path):
    return {}
  arrays = load_npz(path, ("captions", "embeddings"), ("encoder",))
  made_by = json.loads(str(arrays["encoder"])) if "encoder" in arrays else None
  if made_by != encoder:
    fail(path, "encoder", f"{encoder} (to resume; remove the file to start over)", made_by)
  return {str(c): e for c, e in zip(arrays["captions"], arrays["embeddings"])}


def _write(path: str, done: dict[str, np.ndarray], encoder: dict, store_dtype: str) -> None:
  length = max(max(len(e) for e in done.values()), 1)
  dim = next(iter(done.values())).shape[1]
  embeddings = np.zeros((len(done), length, dim), store_dtype)
  for i, rows in enumerate(done.values()):
    embeddings[i, :len(rows)] = rows
  write_npz(path, captions=np.asarray(list(done), dtype=str), embeddings=embeddings,
            encoder=np.str_(json.dumps(encoder, sort_keys=True)))


def precompute(encoder: umt5_text.UMT5TextEncoder, captions: Sequence[str], out: str, *, source: str,
               store_dtype: str = "float32", save_every: int = 16,
               progress: Callable[[int, int], None] | None = None) -> dict:
  """Encodes the captions not yet in `out` (or its partial file) and writes `out` (module docstring).
  Returns {"captions": total in the file, "encoded": encoded now, "skipped": found done}."""
  if store_dtype not in STORE_DTYPES:
    raise ValueError(f"store_dtype: expected one of {STORE_DTYPES}, got {store_dtype!r}")
  made_by = dict(encoder=os.path.abspath(source), length=encoder.length, dtype=encoder.config.dtype,
                 param_dtype=encoder.config.param_dtype, tokenizer=os.path.abspath(encoder.tokenizer.path))
  partial = partial_path(out)
  done = {**_read_done(out, made_by), **_read_done(partial, made_by)}
  wanted = unique(captions)
  todo = [c for c in wanted if c not in done]
  size = encoder.batch_size
  for number, start in enumerate(range(0, len(todo), size), 1):
    batch = todo[start:start + size]
    ids, mask = encoder.tokenize(batch)
    rows = umt5_text.encode_tokens(encoder.config, encoder.params, ids, mask, size)
    for caption, row, n in zip(batch, rows, mask.sum(1)):
      done[caption] = row[:max(int(n), 1)]
    if number % save_every == 0 and start + size < len(todo):
      _write(partial, done, made_by, store_dtype)
    if progress is not None:
      progress(min(start + size, len(todo)), len(todo))
  if not done:
    raise ValueError("captions: expected at least one caption to encode, got none")
  _write(out, done, made_by, store_dtype)
  if os.path.exists(partial):
    os.remove(partial)
  return dict(captions=len(done), encoded=len(todo), skipped=len(wanted) - len(todo))


def parse_args(argv=None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.convert.text_embeddings",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--encoder", required=True, help="umT5 checkpoint: a UMT5EncoderModel dir, a diffusers Wan "
                      "pipeline dir (its text_encoder/), or official-layout safetensors")
  parser.add_argument("--tokenizer", default=None, help="tokenizer.json (default: the pipeline's tokenizer/)")
  parser.add_argument("--data", action="append", default=[], help="a corpus root (repeatable)")
  parser.add_argument("--captions", default=None, help="a text file of captions, one a line")
  parser.add_argument("--out", required=True, help="the .npz to write")
  parser.add_argument("--length", type=int, default=512, help="tokens per caption (Wan: 512)")
  parser.add_argument("--batch-size", type=int, default=8)
  parser.add_argument("--dtype", default="float32", help="compute and parameter dtype (bfloat16 on GPU)")
  parser.add_argument("--store", default="float32", choices=STORE_DTYPES, help="dtype of the stored embeddings")
  parser.add_argument("--save-every", type=int, default=16, help="batches between partial saves")
  args = parser.parse_args(argv)
  if not args.data and not args.captions:
    parser.error("expected --data and / or --captions")
  if args.save_every < 1:
    parser.error(f"--save-every: expected a positive integer, got {args.save_every}")
  return args


def main(argv=None) -> int:
  args = parse_args(argv)
  captions = corpus_captions(args.data) + (file_captions(args.captions) if args.captions else [])
  encoder = load_text_encoder(args.encoder, args.tokenizer, length=args.length, batch_size=args.batch_size,
                              dtype=args.dtype, param_dtype=args.dtype)

  def progress(n, total):
    print(f"encoded {n}/{total} captions", file=sys.stderr, flush=True)

  result = precompute(encoder, captions, args.out, source=args.encoder, store_dtype=args.store,
                      save_every=args.save_every, progress=progress)
  print(f"{args.out}: {result['captions']} captions ({result['encoded']} encoded now, {result['skipped']} "
        f"already done)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
