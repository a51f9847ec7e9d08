"""Helpers shared by the model tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx


def randomise(state, filt, seed, scale=0.2):
  """Random values added to the leaves an nnx filter selects (zero-initialised heads, LoRA B, adapters),
  so that tests can see what those parameters change."""
  chosen, rest = nnx.split_state(state, filt, ...)
  leaves, treedef = jax.tree.flatten(chosen)
  rng = np.random.default_rng(seed)  # numpy: a jax.random draw per leaf shape is a ~0.5 s CPU compile each
  leaves = [jnp.asarray(np.asarray(a) + scale * rng.standard_normal(a.shape).astype(a.dtype)) for a in leaves]
  return nnx.merge_state(jax.tree.unflatten(treedef, leaves), rest)
