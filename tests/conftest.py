"""Test-wide settings: CPU JAX, offscreen MuJoCo through EGL, a few fake CPU devices for sharding tests."""

import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# One persistent compilation cache per session, inherited by the CLI subprocesses the tests start: tests that
# build the same tiny programs, and a killed run's resume, load the executable instead of compiling it again
# (compiles are most of the suite's time on 2 CPU cores).
_CACHE_DIR = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _CACHE_DIR = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="hydra0-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory):
  """The built-in `tiny` corpus as the training CLI generates it by default (8 episodes, seed 0, one
  worker), generated once per session. Tests copy it (tiny_run.copy_corpus) instead of each generating
  the same episodes again; the copy has no window index, so every run builds its own."""
  from hydra0_jax.data.synth import generate  # noqa: PLC0415

  root = tmp_path_factory.getbasetemp() / "tiny_corpus"
  generate.generate(root, "tiny", 8, seed=0, workers=1, progress=False)  # skips finished episodes
  return root


def pytest_sessionfinish(session, exitstatus):
  if _CACHE_DIR is not None:
    shutil.rmtree(_CACHE_DIR, ignore_errors=True)
