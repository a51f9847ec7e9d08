"""Text context for the DiT's cross-attention: a weight-free hashed-word encoder, stored embeddings, and
the umT5 encoder itself.

The paper conditions every backbone on a caption through its pretrained text encoder (umT5-XXL for Wan,
4096-wide, 512 tokens, zero-padded; paper §4.1). Its weights are not bundled (11 GB); models/umt5.py
runs it in JAX from a checkpoint the user supplies. What the training system needs from a text encoder
is only `encode(captions) -> context[B, L, D]`, so three implementations share that contract:

- `HashedTextEncoder`: deterministic and parameter-free. Each lower-cased word maps to a fixed Gaussian
  vector seeded by a stable hash of the word (CRC-32, not Python's salted `hash`), plus a sinusoidal
  position code so word order is not lost; the DiT's own text-embedding MLP learns what to make of it.
  Captions of the built-in corpus come from templates ("the bimanual arms drag the blue rope to the
  left"), so this is enough to tell embodiments, objects and directions apart in small experiments.
- `StoredTextEmbeddings`: embeddings precomputed with the real encoder, looked up by caption from an
  `.npz` of `captions[M]` (str) and `embeddings[M, L, D]` (`python -m hydra0_jax.convert.text_embeddings`
  writes it from a corpus's captions).
- `UMT5TextEncoder` (models/umt5_text.py): umT5 online, from a UMT5EncoderModel checkpoint and a
  tokenizer.json (convert/umt5.py `load_text_encoder` builds it); `umt5_encode(config, params, input_ids,
  attention_mask)` is the bare encoder.

All return float32 numpy arrays on the host: the context enters the jitted step as data.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import zlib
from collections.abc import Sequence

import numpy as np

from hydra0_jax.files import is_int
from hydra0_jax.models.umt5 import umt5_encode, zero_padded
from hydra0_jax.models.umt5_text import UMT5TextEncoder, UMT5Tokenizer, prompt_clean

__all__ = ["HashedTextEncoder", "StoredTextEmbeddings", "UMT5TextEncoder", "UMT5Tokenizer", "prompt_clean",
           "umt5_encode", "words", "zero_padded"]
_WORD = re.compile(r"[a-z0-9]+")


def words(caption: str) -> list[str]:
  """Lower-cased alphanumeric words of a caption (punctuation dropped)."""
  return _WORD.findall(str(caption).lower())


def _positions(length: int, dim: int) -> np.ndarray:
  """Sinusoidal position codes `[length, dim]` (Vaswani et al.), scaled to unit RMS."""
  half = dim // 2
  freqs = np.exp(-math.log(10000.0) * np.arange(half) / max(half, 1))
  angles = np.arange(length)[:, None] * freqs[None]
  codes = np.zeros((length, dim))
  codes[:, 0:2 * half:2], codes[:, 1:2 * half:2] = np.sin(angles), np.cos(angles)
  return codes


@functools.lru_cache(maxsize=65536)
def _word_vector(word: str, dim: int) -> np.ndarray:
  """A word's vector, N(0, 1/dim) seeded by its CRC-32 (cached: the loop encodes every batch's captions,
  and a generator per word costs more than the rest of the encoding). Read-only, as it is shared."""
  rng = np.random.default_rng(zlib.crc32(word.encode("utf-8")))
  vector = rng.standard_normal(dim) / math.sqrt(dim)
  vector.flags.writeable = False
  return vector


@dataclasses.dataclass(frozen=True)
class HashedTextEncoder:
  """`encode(captions) -> [B, length, dim]` float32: word vectors N(0, 1/dim) + 0.5 * position codes;
  rows after the last word are zero (the DiT pads its context with zeros to text_len, as Wan does).
  Words beyond `length` are dropped."""
  dim: int
  length: int

  def __post_init__(self):
    for name in ("dim", "length"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"HashedTextEncoder.{name}: expected a positive integer, got {value!r}")

  def word_vector(self, word: str) -> np.ndarray:
    return _word_vector(word, int(self.dim))

  def encode(self, captions: Sequence[str]) -> np.ndarray:
    if isinstance(captions, str):
      raise ValueError(f"captions: expected a sequence of strings, got the string {captions!r}")
    out = np.zeros((len(captions), self.length, self.dim), np.float32)
    codes = _positions(self.length, self.dim) * (0.5 / math.sqrt(self.dim))
    for i, caption in enumerate(captions):
      for j, word in enumerate(words(caption)[:self.length]):
        out[i, j] = self.word_vector(word) + codes[j]
    return out


@dataclasses.dataclass
class StoredTextEmbeddings:
  """Precomputed caption embeddings from `path` (.npz with `captions[M]` and `embeddings[M, L, D]`)."""
  path: str

  def __post_init__(self):
    from hydra0_jax.files import load_npz  # noqa: PLC0415 

    arrays = load_npz(self.path, ("captions", "embeddings"))
    captions, embeddings = arrays["captions"], arrays["embeddings"]
    if embeddings.ndim != 3 or captions.shape != embeddings.shape[:1]:
      raise ValueError(f"{self.path}: expected captions [M] and embeddings [M, L, D], got captions "
                       f"{captions.shape} and embeddings {embeddings.shape}")
    self._rows = {str(c): i for i, c in enumerate(captions)}
    self._embeddings = np.asarray(embeddings, np.float32)

  @property
  def dim(self) -> int:
    return int(self._embeddings.shape[2])

  @property
  def length(self) -> int:
    return int(self._embeddings.shape[1])

  def encode(self, captions: Sequence[str]) -> np.ndarray:
    missing = [c for c in captions if str(c) not in self._rows]
    if missing:
      raise ValueError(f"{self.path}: captions: expected every caption to have a stored embedding, "
                       f"missing {len(missing)}, e.g. {missing[0]!r}")
    return self._embeddings[[self._rows[str(c)] for c in captions]]
