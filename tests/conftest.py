"""Test-wide settings: CPU JAX, offscreen MuJoCo through EGL, a few fake CPU devices for sharding tests."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 8)
