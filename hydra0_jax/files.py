"""File helpers every layer shares (flow, models, data, train, eval; this module imports none of them):
one error format ("<file>: <field>: expected ..., got ..."), atomic JSON writes, validated JSON and .npz
reads (never unpickling), and fsyncs that make renames durable. Also the argument checks `is_int` and
`is_real` (a bool is neither, though Python counts it as an int).
"""

from __future__ import annotations

import json
import numbers
import os
import tempfile
import threading
import zipfile
import zlib
from typing import Callable, Sequence

import numpy as np


def is_int(value) -> bool:
  """An integer argument: Python or numpy integers, not bools (`True` would pass for 1 otherwise)."""
  return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def is_real(value) -> bool:
  """A real-number argument: Python or numpy integers and floats, not bools."""
  return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def split_csv(text) -> list[str]:
  """The non-empty items of a comma-separated command-line value ("a,b," -> ["a", "b"])."""
  return [t for t in str(text).split(",") if t]


def fail(where: str, field: str, expected, got):
  raise ValueError(f"{where}: {field}: expected {expected}, got {got}")


def require_keys(where: str, record, keys) -> None:
  if not isinstance(record, dict):
    fail(where, "record", "a JSON object", type(record).__name__)
  for key in keys:
    if key not in record:
      fail(where, key, "a field of this name", f"fields {sorted(record)}")


def write_file(path: str, write: Callable, *, mode: str = "wb") -> None:
  """Atomic write: `write(handle)` fills a temporary file in `path`'s folder (created), which is fsynced, made
  readable like any other file (mkstemp makes it owner-only) and renamed over `path`; removed on failure."""
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=folder)
  try:
    with os.fdopen(fd, mode) as handle:
      write(handle)
      handle.flush()
      os.fsync(handle.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def write_text(path: str, text: str) -> None:
  """Atomic text write (`write_file`)."""
  write_file(path, lambda handle: handle.write(text), mode="w")


def write_npz(path: str, **arrays) -> None:
  """Atomic uncompressed .npz write (`write_file`)."""
  write_file(path, lambda handle: np.savez(handle, **arrays))


def write_npy(path: str, array) -> None:
  """Atomic .npy write (`write_file`)."""
  write_file(path, lambda handle: np.save(handle, np.asarray(array)))


def write_json(path: str, record: dict) -> None:
  """Atomic JSON write (`write_text`); NaN and inf are refused."""
  write_text(path, json.dumps(record, indent=1, sort_keys=False, allow_nan=False))


def read_jsonl(path: str) -> tuple[list, bool]:
  """(records, torn) of a JSON-lines file ([] without one). A last line that does not parse and has no
  newline after it is the tail of an append cut by a kill: it is dropped and `torn` is True. Any other line
  that does not parse is an error naming the file and the line."""
  if not os.path.isfile(path):
    return [], False
  with open(path) as handle:
    lines = handle.read().split("\n")
  records = []
  for i, line in enumerate(lines):
    if not line.strip():
      continue
    try:
      records.append(json.loads(line))
    except json.JSONDecodeError as err:
      if i == len(lines) - 1:
        return records, True
      fail(f"{path}:{i + 1}", "line", "a JSON object", f"{type(err).__name__}: {err}")
  return records, False


def read_json(path: str):
  if not os.path.isfile(path):
    fail(path, "file", "a JSON file", "no such file")
  try:
    with open(path) as handle:
      return json.load(handle)
  except (json.JSONDecodeError, UnicodeDecodeError) as err:
    fail(path, "json", "valid JSON", f"{type(err).__name__}: {err}")


# numpy parses .npy headers with ast.literal_eval, which CPython 3.11 (before 3.11.8) does not make thread-safe:
# two grain reader threads parsing at once raised "SystemError: AST constructor recursion depth mismatch"
# (seen here, Python 3.11.7, two data threads). Reads of the small track / depth archives are serialised;
# video decoding, the costly part of loading a window, is not under the lock.
NPY_LOCK = threading.Lock()


def load_npz(path: str, required: Sequence[str], optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
  """Reads only the named fields of an .npz (never unpickling); missing or corrupt files name the file."""
  if not os.path.isfile(path):
    fail(path, "file", "an .npz file", "no such file")
  try:
    with NPY_LOCK, np.load(path, allow_pickle=False) as archive:
      for key in required:
        if key not in archive.files:
          fail(path, key, "a field of this name", f"fields {sorted(archive.files)}")
      return {key: archive[key] for key in (*required, *optional) if key in archive.files}
  except (OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
    fail(path, "file", "a readable .npz archive", f"{type(err).__name__}: {err}")


def fsync_tree(folder: str) -> None:
  """Flushes every file and folder below `folder` so that the rename publishes complete data."""
  for dirpath, _, files in os.walk(folder):
    for name in files:
      with open(os.path.join(dirpath, name), "rb") as handle:
        os.fsync(handle.fileno())
    fsync_dir(dirpath)


def fsync_dir(folder: str) -> None:
  fd = os.open(folder, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)
