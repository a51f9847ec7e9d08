"""Captions -> Wan's text context through umT5: the tokenizer and the online encoder (paper §4.1).

What diffusers' `WanPipeline._get_t5_prompt_embeds` does, step for step: clean the prompt (`prompt_clean`:
ftfy when installed, HTML unescaped twice, whitespace collapsed), tokenize with the umT5 tokenizer
(`tokenizer.json`, the `tokenizers` package; `</s>` appended by its post-processor), pad and truncate to
`max_length` (512), encode (models/umt5.py), keep each caption's `sum(mask)` rows and zero the rest.
`UMT5TextEncoder.encode(captions) -> float32 [B, max_length, D]` has the contract of models/text.py's
encoders, so the trainer can encode captions online (`model.text_encoder = "umt5"`; built from a checkpoint
by convert/umt5.py `load_text_encoder`); the `.npz` of `convert/text_embeddings.py` stores the same rows for
`"stored"`.
"""

from __future__ import annotations

import functools
import html
import os
import re
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int
from hydra0_jax.models import umt5

PAD_TOKEN = "<pad>"


def prompt_clean(text: str) -> str:
  """diffusers' Wan `prompt_clean`: ftfy's fix (when installed), HTML entities unescaped twice, runs of
  whitespace to one space, stripped."""
  try:
    import ftfy  # noqa: PLC0415 (optional, as in diffusers)
    text = ftfy.fix_text(text)
  except ImportError:
    pass
  text = html.unescape(html.unescape(text)).strip()
  return re.sub(r"\s+", " ", text).strip()


class UMT5Tokenizer:
  """`tokenizer(captions) -> (input_ids int32 [B, max_length], attention_mask int32 [B, max_length])` from a
  `tokenizer.json` (diffusers' Wan pipelines: `tokenizer/tokenizer.json`, google/umt5-xxl's): special tokens
  added, truncated to max_length, padded with `<pad>` (or the file's own padding token)."""

  def __init__(self, path: str, max_length: int = 512):
    path = os.fspath(path)
    if os.path.isdir(path):
      path = os.path.join(path, "tokenizer.json")
    if not os.path.isfile(path):
      raise FileNotFoundError(f"{path}: expected a tokenizer.json (the tokenizers package's format; diffusers' "
                              f"Wan pipelines ship it in tokenizer/), got no such file")
    if not is_int(max_length) or max_length < 1:
      raise ValueError(f"max_length: expected a positive integer, got {max_length!r}")
    from tokenizers import Tokenizer  # noqa: PLC0415 (only text encoding needs it)

    self.path, self.max_length = path, int(max_length)
    self._tokenizer = Tokenizer.from_file(path)
    padding = self._tokenizer.padding or {}
    pad_token = padding.get("pad_token") or PAD_TOKEN
    pad_id = self._tokenizer.token_to_id(pad_token)
    if pad_id is None:
      raise ValueError(f"{path}: pad token: expected {pad_token!r} in the vocabulary, got none")
    self.pad_id = int(pad_id)
    self._tokenizer.enable_truncation(self.max_length)
    self._tokenizer.enable_padding(length=self.max_length, pad_id=self.pad_id, pad_token=pad_token)

  def __call__(self, captions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(captions, str):
      raise ValueError(f"captions: expected a sequence of strings, got the string {captions!r}")
    encodings = self._tokenizer.encode_batch([str(c) for c in captions], add_special_tokens=True)
    ids = np.asarray([e.ids for e in encodings], np.int32).reshape(len(captions), self.max_length)
    mask = np.asarray([e.attention_mask for e in encodings], np.int32).reshape(len(captions), self.max_length)
    return ids, mask


@functools.partial(jax.jit, static_argnums=0)
def _encode_padded(config: umt5.UMT5Config, params: dict, ids: jax.Array, mask: jax.Array) -> jax.Array:
  return umt5.zero_padded(umt5.umt5_encode(config, params, ids, mask), mask)


def encode_tokens(config: umt5.UMT5Config, params: dict, ids: np.ndarray, mask: np.ndarray,
                  batch_size: int) -> np.ndarray:
  """float32 [B, L, D] zero-padded context of tokenized captions, `batch_size` rows per jitted call (the
  last batch padded with copies of its first row, so one compilation serves every call)."""
  out = []
  for start in range(0, len(ids), batch_size):
    chunk_ids, chunk_mask = ids[start:start + batch_size], mask[start:start + batch_size]
    n = len(chunk_ids)
    if n < batch_size:
      chunk_ids = np.concatenate([chunk_ids, np.repeat(chunk_ids[:1], batch_size - n, 0)])
      chunk_mask = np.concatenate([chunk_mask, np.repeat(chunk_mask[:1], batch_size - n, 0)])
    out.append(np.asarray(_encode_padded(config, params, jnp.asarray(chunk_ids), jnp.asarray(chunk_mask)))[:n])
  if not out:
    return np.zeros((0, ids.shape[1], config.d_model), np.float32)
  return np.concatenate(out).astype(np.float32, copy=False)


class UMT5TextEncoder:
  """The online umT5 text encoder: `encode(captions) -> float32 [B, length, d_model]` (module docstring).

  config, params: the encoder (models/umt5.py; `convert.umt5.load_text_encoder` builds the whole object from
  a checkpoint and its tokenizer.json); tokenizer: a `UMT5Tokenizer` (its max_length is `length`);
  batch_size: captions per jitted call.
  """

  def __init__(self, config: umt5.UMT5Config, params: dict, tokenizer: UMT5Tokenizer, *, batch_size: int = 8):
    if not is_int(batch_size) or batch_size < 1:
      raise ValueError(f"batch_size: expected a positive integer, got {batch_size!r}")
    self.config, self.params, self.tokenizer, self.batch_size = config, params, tokenizer, int(batch_size)

  @property
  def dim(self) -> int:
    return self.config.d_model

  @property
  def length(self) -> int:
    return self.tokenizer.max_length

  def tokenize(self, captions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(captions, str):
      raise ValueError(f"captions: expected a sequence of strings, got the string {captions!r}")
    return self.tokenizer([prompt_clean(str(c)) for c in captions])

  def encode(self, captions: Sequence[str]) -> np.ndarray:
    ids, mask = self.tokenize(captions)
    return encode_tokens(self.config, self.params, ids, mask, self.batch_size)
