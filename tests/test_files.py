"""The shared file helpers (hydra0_jax/files.py): the atomic writer every format goes through, and the
argument checks."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from hydra0_jax import files


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
  path = tmp_path / "sub" / "a.npz"
  files.write_npz(path, x=np.arange(3))  # the folder is created
  np.testing.assert_array_equal(np.load(path)["x"], np.arange(3))
  assert stat.S_IMODE(os.stat(path).st_mode) == 0o644  # readable by others, unlike a bare mkstemp file

  def broken(handle):
    handle.write(b"half")
    raise RuntimeError("disk full")

  with pytest.raises(RuntimeError, match="disk full"):
    files.write_file(path, broken)
  np.testing.assert_array_equal(np.load(path)["x"], np.arange(3))  # untouched
  assert os.listdir(path.parent) == ["a.npz"]  # no temporary left

  files.write_npy(tmp_path / "b.npy", [[1.5, 2.0]])
  np.testing.assert_array_equal(np.load(tmp_path / "b.npy"), [[1.5, 2.0]])
  files.write_text(tmp_path / "c.txt", "line\n")
  assert (tmp_path / "c.txt").read_text() == "line\n"


def test_is_int_and_is_real_refuse_bools():
  assert files.is_int(3) and files.is_int(np.int64(3)) and not files.is_int(3.0) and not files.is_int(True)
  assert not files.is_int(np.bool_(True)) and not files.is_int("3")
  assert files.is_real(2.5) and files.is_real(np.float32(2.5)) and files.is_real(4) and not files.is_real(False)
