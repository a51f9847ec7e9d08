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
  worker), generated once per session. Tests copy it (tiny_run.copy_corpus) instead of each generating
  the same episodes again; the copy has no window index, so every run builds its own."""
  from hydra0_jax.data.synth import generate  # noqa: PLC0415

  root = tmp_path_factory.getbasetemp() / "tiny_corpus"
  generate.generate(root, "tiny", 8, seed=0, workers=1, progress=False)  # skips finished episodes
  return root

