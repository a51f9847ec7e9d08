"""The tiny training run that the CLI tests share (test_generate, train/test_train, train/test_weights): one
config-file writer over common settings, and the environment of the subprocesses that run it."""

from __future__ import annotations

import contextlib
import fcntl
import os
import pathlib
import shutil

def shared_base(tmp_path_factory) -> pathlib.Path:
  """A temporary folder every test process of this session sees: the base temp folder, or under pytest-xdist
  (`make test` runs two workers) the folder above the workers' own, so what one worker built (the tiny corpus,
  the shared tiny run) the other reuses instead of building it again."""
  base = tmp_path_factory.getbasetemp()
  return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def locked(path):
  """Holds an exclusive lock on the file `path` (created) while the block runs: one worker builds, the other
  waits and then finds it built."""
  with open(path, "a") as handle:
    fcntl.flock(handle, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(handle, fcntl.LOCK_UN)


# XLA options for the trainer's jits (train.compiler_options) in tests: the same numerics, compiles ~3x faster on
# CPU. Only where the program is a tiny model's train step: the MJX and tracker programs compute, and run slower.
FAST_COMPILE = ("xla_backend_optimization_level=0",)

# The settings every tiny CLI run shares: the built-in tiny corpus, a 1-block 32-wide DiT, 2-sample batches.
BASE = {
    "data.generate_preset": "tiny", "data.generate_episodes": 8, "data.generate_workers": 1, "data.batch_size": 2,
    "data.num_threads": 1, "model.dim": 32, "model.ffn_dim": 64, "model.num_heads": 2, "model.num_layers": 1,
    "model.text_dim": 16, "model.text_len": 8, "model.trainable": (".*",), "optim.warmup_steps": 2,
    "optim.learning_rate": 1e-3, "train.progress": False, "eval.num_windows": 1, "eval.num_steps": 2,
    "eval.flow_epe": False, "train.compiler_options": FAST_COMPILE,
}


def write_config(path, workdir, root, settings: dict | None = None) -> str:
  """A config file at `path` for a run in `workdir` on the corpus `root`: `BASE` updated with `settings`
  (dotted keys of train/config.py). Returns the path."""
  lines = ["from hydra0_jax.train.config import base_config", "", "", "def get_config():", "  c = base_config()",
           f"  c.workdir = {str(workdir)!r}", f"  c.data.roots = ({str(root)!r},)"]
  lines += [f"  c.{key} = {value!r}" for key, value in {**BASE, **(settings or {})}.items()]
  lines += ["  return c.lock()", ""]
  with open(path, "w") as handle:
    handle.write("\n".join(lines))
  return str(path)


def subprocess_env(cache_dir=None) -> dict:
  """One CPU device (no fake devices), offscreen EGL, and optionally a persistent compilation cache."""
  env = dict(os.environ, JAX_PLATFORMS="cpu", MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", PYTHONUNBUFFERED="1")
  if cache_dir is not None:
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
  env.pop("XLA_FLAGS", None)
  return env


def copy_corpus(source, dest) -> str:
  """A copy of the session's generated corpus (conftest `tiny_corpus`) at `dest`, without its window index."""
  shutil.copytree(source, dest, ignore=shutil.ignore_patterns("windows.*"))
  return str(dest)
