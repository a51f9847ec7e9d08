"""Helpers shared by the model tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import jax
from flax import nnx


def randomise(state, filt, seed, scale=0.2):
  """Random values added to the leaves an nnx filter selects (zero-initialised heads, LoRA B, adapters),
  so that tests can see what those parameters change."""
  chosen, rest = nnx.split_state(state, filt, ...)
  leaves, treedef = jax.tree.flatten(chosen)
  keys = jax.random.split(jax.random.key(seed), len(leaves))
  leaves = [a + scale * jax.random.normal(k, a.shape, a.dtype) for a, k in zip(leaves, keys)]
  return nnx.merge_state(jax.tree.unflatten(treedef, leaves), rest)
