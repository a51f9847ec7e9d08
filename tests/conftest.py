"""Test-wide settings: CPU JAX, offscreen MuJoCo through EGL, a few fake CPU devices for sharding tests."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)


import pytest  # noqa: E402

# XLA's optimisations cost more than they save for these files' programs: tiny models compiled, run once or a
# few times, and compiled again for the next shape, jitted or op by op. They compile with
# `jax_disable_most_optimizations` (backend optimisation level 0 and no expensive LLVM passes: the same XLA
# programs, ~2x faster CPU compiles of a model, ~25% faster op-by-op compiles; float rounding may differ in the
# last bits, so no file here compares bits with a program compiled elsewhere). Every other file (MJX physics,
# trackers, corpus generation, the CLI subprocesses) keeps XLA's defaults. HYDRA0_TEST_XLA_OPT=full: the
# defaults everywhere.
LESS_OPTIMIZATION = frozenset({
    "bench/test_bench_dit.py", "bench/test_bench_rollout.py", "causal/test_causal_rollout.py",
    "causal/test_causal_stage.py", "convert/test_train_from_converted.py", "data/test_pipeline.py",
    "diffusion/test_schedule.py", "distill/test_dmd.py", "eval/test_fid.py", "eval/test_inverse.py",
    "eval/test_lpips.py", "eval/test_runner.py", "flow/test_egomotion.py", "flow/test_motion.py",
    "flow/test_sampling.py", "models/test_attention.py", "models/test_codec.py", "models/test_conditioning.py",
    "models/test_dit.py", "models/test_layers.py", "models/test_lora.py", "models/test_pristine.py",
    "models/test_umt5_text.py", "models/test_vae.py", "models/test_world.py",
})
TESTS = os.path.dirname(os.path.abspath(__file__))


def set_less_optimization(on: bool) -> None:
  """Switches `jax_disable_most_optimizations`, dropping the compiled executables on a change: the flag is no
  part of jax's cache keys, and a file must not run what was compiled under the other setting."""
  if bool(jax.config.read("jax_disable_most_optimizations")) != on:
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", on)


@pytest.fixture(autouse=True, scope="module")
def _xla_optimization(request):
  """Less optimisation for the files in LESS_OPTIMIZATION, XLA's defaults for the others."""
  module = os.path.relpath(str(request.path), TESTS)
  set_less_optimization(module in LESS_OPTIMIZATION and os.environ.get("HYDRA0_TEST_XLA_OPT") != "full")
  yield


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
  less = bool(jax.config.read("jax_disable_most_optimizations"))
  set_less_optimization(False)  # the corpus the CLI writes, whichever file asks for it first
  try:
    with tiny_run.locked(base / "tiny_corpus.lock"):
      generate.generate(root, "tiny", 8, seed=0, workers=1, progress=False)  # skips finished episodes
  finally:
    set_less_optimization(less)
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
