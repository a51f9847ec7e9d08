"""Test-wide settings: CPU JAX, offscreen MuJoCo through EGL, a few fake CPU devices for sharding tests."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory):
  """The built-in `tiny` corpus as the training CLI generates it by default (8 episodes, seed 0, one
  worker), generated once per session (once for both pytest-xdist workers). Tests copy it
  (tiny_run.copy_corpus) instead of each generating the same episodes again; the copy has no window index,
  so every run builds its own."""
  import tiny_run  # noqa: PLC0415

  from hydra0_jax.data.synth import generate  # noqa: PLC0415

  base = tiny_run.shared_base(tmp_path_factory)
  root = base / "tiny_corpus"
  with tiny_run.locked(base / "tiny_corpus.lock"):
    generate.generate(root, "tiny", 8, seed=0, workers=1, progress=False)  # skips finished episodes
  return root


@pytest.fixture
def compile_cache(tmp_path):
  """A persistent compilation cache in `tmp_path` for this one test, so that a second in-process run of the
  same program (a resumed training run re-jits its step) loads the executable instead of compiling it again.
  Only for tests that compile a program twice: a suite-wide cache was measured slower (docs/perf.md)."""
  from jax._src import compilation_cache  # noqa: PLC0415

  previous = jax.config.jax_compilation_cache_dir
  jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax_cache"))
  compilation_cache.reset_cache()  # the cache is set up on the next compile, in the new folder
  try:
    yield tmp_path / "jax_cache"
  finally:
    jax.config.update("jax_compilation_cache_dir", previous)
    compilation_cache.reset_cache()
