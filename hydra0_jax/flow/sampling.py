"""Training-time track sampling: which tracks populate the motion tensor at each step.

Paper §2.1 "Training-time flow sampling" and appendix "Training-Time Track Sampling" (architecture.md §1.2, §3).
Each training sample draws one of four modes, none / embodiment / object / all, with probabilities
(0.05, 0.40, 0.40, 0.15) in that order. A mode whose track pool is empty is removed and the positive
probabilities of the remaining modes are renormalised; with nothing left the mode falls back to none.
Embodiment and object draw 1-128 tracks, all draws 256-1024 from the union of embodiment, object and
unassigned scene tracks; the count is clipped to the pool's size and a uniform subset is marked.

`sample_tracks` is a pure function of a typed key and `category[N]` (fixed N, padding = -1), so it
jits and vmaps over keys. Probabilities and ranges are static: dataset- and camera-specific overrides
(`SamplingConfig`, `resolve_probs`) are resolved on the host before the jitted step is traced.
"""

from __future__ import annotations

import dataclasses
import functools
from types import MappingProxyType
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hydra0_jax.files import is_int
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, ActionFlow

MODE_NONE, MODE_EMBODIMENT, MODE_OBJECT, MODE_ALL = 0, 1, 2, 3
MODE_NAMES = ("none", "embodiment", "object", "all")
DEFAULT_PROBS = (0.05, 0.40, 0.40, 0.15)  # appendix "Training-Time Track Sampling", canonical I2V mixture
DEFAULT_PART_RANGE = (1, 128)  # embodiment and object modes
DEFAULT_ALL_RANGE = (256, 1024)  # all mode

Probs = tuple[float, float, float, float]
Range = tuple[int, int]


def check_probs(probs, *, name: str = "probs") -> Probs:
  """Validates mode probabilities (none, embodiment, object, all); returns them as a float tuple."""
  try:
    values = np.asarray(probs, np.float64)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: expected 4 probabilities (none, embodiment, object, all), got {probs!r}") from None
  if values.shape != (4,):
    raise ValueError(f"{name}: expected 4 entries (none, embodiment, object, all), got shape {values.shape}")
  if not (np.isfinite(values).all() and (values >= 0).all()):
    raise ValueError(f"{name}: expected finite entries >= 0, got {tuple(values.tolist())}")
  if values.sum() <= 0:
    raise ValueError(f"{name}: expected a positive sum, got {tuple(values.tolist())}")
  return tuple(float(p) for p in values)  # type: ignore[return-value]


def check_range(count_range, *, name: str) -> Range:
  """Validates an inclusive track-count range 1 <= lo <= hi; returns it as an int pair."""
  try:
    lo, hi = count_range
  except (TypeError, ValueError):
    raise ValueError(f"{name}: expected a pair (lo, hi) with 1 <= lo <= hi, got {count_range!r}") from None
  if any(not is_int(x) for x in (lo, hi)):
    raise ValueError(f"{name}: expected integer bounds, got {count_range!r}")
  lo, hi = int(lo), int(hi)
  if not 1 <= lo <= hi:
    raise ValueError(f"{name}: expected 1 <= lo <= hi, got ({lo}, {hi})")
  return lo, hi


def mode_pools(category) -> jax.Array:
  """[4, N] bool pools of the modes: none (empty), embodiment (== 1), object (== 2), all (>= 0)."""
  category = jnp.asarray(category)
  return jnp.stack([
      jnp.zeros(category.shape, bool),
      category == EMBODIMENT,
      category == OBJECT,
      category >= 0,  # the union of scene, embodiment and object; padding (-1) is never in a pool
  ])


def mode_probabilities(category, probs=DEFAULT_PROBS) -> jax.Array:
  """[4] float32 effective mode probabilities for `category[N]`: empty pools removed, renormalised.

  The none mode needs no tracks, so it is always available; if every positive-probability mode is
  unavailable the result is one-hot on none (the appendix's fallback).
  """
  probs = jnp.asarray(check_probs(probs), jnp.float32)
  pools = mode_pools(category)
  available = pools.any(axis=-1).at[MODE_NONE].set(True)
  weights = jnp.where(available, probs, 0.0)
  total = weights.sum()
  fallback = jnp.zeros(4, jnp.float32).at[MODE_NONE].set(1.0)
  return jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), fallback)


def sample_tracks(key, category, *, probs=DEFAULT_PROBS, part_range=DEFAULT_PART_RANGE,
                  all_range=DEFAULT_ALL_RANGE):
  """Draws a mode and a subset of tracks: returns (mode int32 [], selected [N] bool).

  `key` is a typed key (`jax.random.key`); `category[N]` int with -1 padding. Mode 0 none selects
  nothing; modes 1/2/3 draw a count uniformly from `part_range` / `part_range` / `all_range`
  (inclusive), clip it to the pool's size and mark a uniformly random subset of that size.
  `probs`, `part_range` and `all_range` are static (validated here, on the host, at trace time).
  """
  _check_key(key)
  category = jnp.asarray(category)
  if category.ndim != 1 or not jnp.issubdtype(category.dtype, jnp.integer):
    raise ValueError(f"category: expected shape [N] with an integer dtype, got shape {category.shape} "
                     f"dtype {category.dtype}")
  return _sample_tracks(key, category, check_probs(probs), check_range(part_range, name="part_range"),
                        check_range(all_range, name="all_range"))


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _sample_tracks(key, category, probs: Probs, part_range: Range, all_range: Range):
  mode_key, count_key, subset_key = jax.random.split(key, 3)
  p = mode_probabilities(category, probs)
  # Gumbel-max over log-probabilities: removed modes have log 0 = -inf and can never win.
  logits = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
  mode = jax.random.categorical(mode_key, logits).astype(jnp.int32)

  pool = mode_pools(category)[mode]
  lo = jnp.asarray([0, part_range[0], part_range[0], all_range[0]], jnp.int32)[mode]
  hi = jnp.asarray([0, part_range[1], part_range[1], all_range[1]], jnp.int32)[mode]
  count = jax.random.randint(count_key, (), lo, hi + 1, dtype=jnp.int32)
  count = jnp.minimum(count, pool.sum(dtype=jnp.int32))

  # A uniform subset of `count` pool members: walk the slots in a uniformly random order and keep the
  # first `count` pool members met. Every ordering of the pool is equally likely, so is every subset.
  order = jax.random.permutation(subset_key, category.shape[0])
  pool_in_order = pool[order]
  keep_in_order = pool_in_order & (jnp.cumsum(pool_in_order, dtype=jnp.int32) <= count)
  selected = jnp.zeros_like(pool).at[order].set(keep_in_order)
  return mode, selected


def apply_selection(flow: ActionFlow, selected) -> ActionFlow:
  """Keeps the selected tracks; the rest become padding (shape-preserving, via `ActionFlow.select`)."""
  selected = jnp.asarray(selected)
  if selected.shape != (flow.num_points,):
    raise ValueError(f"selected: expected shape [N] = ({flow.num_points},), got {selected.shape}")
  return flow.select(selected)


def _frozen_overrides(overrides, *, name: str, key_kind: str) -> Mapping:
  if not isinstance(overrides, Mapping):
    raise ValueError(f"{name}: expected a mapping {{{key_kind}: probs}}, got {type(overrides).__name__}")
  out = {}
  for key, probs in overrides.items():
    if key_kind == "dataset" and not isinstance(key, str):
      raise ValueError(f"{name}: expected dataset-name keys (str), got {key!r}")
    if key_kind == "(dataset, camera)" and not (
        isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, str) for k in key)):
      raise ValueError(f"{name}: expected (dataset, camera) string-pair keys, got {key!r}")
    out[key] = check_probs(probs, name=f"{name}[{key!r}]")
  return MappingProxyType(out)


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
  """Mode probabilities and count ranges, with per-dataset and per-(dataset, camera) overrides.

  The appendix: "dataset- and camera-specific overrides accommodate sources whose annotations or
  viewpoints make particular pools unavailable or unreliable". Immutable and hashable, so it can be
  a static argument of a jitted step.
  """

  probs: Probs = DEFAULT_PROBS
  part_range: Range = DEFAULT_PART_RANGE
  all_range: Range = DEFAULT_ALL_RANGE
  dataset_probs: Mapping[str, Probs] = dataclasses.field(default_factory=dict)
  camera_probs: Mapping[tuple[str, str], Probs] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    # Normalise on construction, so every stored value is validated and immutable.
    object.__setattr__(self, "probs", check_probs(self.probs, name="SamplingConfig.probs"))
    object.__setattr__(self, "part_range", check_range(self.part_range, name="SamplingConfig.part_range"))
    object.__setattr__(self, "all_range", check_range(self.all_range, name="SamplingConfig.all_range"))
    object.__setattr__(self, "dataset_probs", _frozen_overrides(
        self.dataset_probs, name="SamplingConfig.dataset_probs", key_kind="dataset"))
    object.__setattr__(self, "camera_probs", _frozen_overrides(
        self.camera_probs, name="SamplingConfig.camera_probs", key_kind="(dataset, camera)"))

  def __hash__(self):
    return hash((self.probs, self.part_range, self.all_range, tuple(sorted(self.dataset_probs.items())),
                 tuple(sorted(self.camera_probs.items()))))


def resolve_probs(config: SamplingConfig, dataset: str | None = None, camera: str | None = None) -> Probs:
  """The probabilities for a sample: (dataset, camera) override, else dataset override, else default."""
  if not isinstance(config, SamplingConfig):
    raise ValueError(f"config: expected a SamplingConfig, got {type(config).__name__}")
  if dataset is not None and camera is not None and (dataset, camera) in config.camera_probs:
    return config.camera_probs[(dataset, camera)]
  if dataset is not None and dataset in config.dataset_probs:
    return config.dataset_probs[dataset]
  return config.probs


def sample_flow(key, flow: ActionFlow, config: SamplingConfig | None = None, dataset: str | None = None,
                camera: str | None = None):
  """`sample_tracks` + `apply_selection` with probabilities resolved for (dataset, camera): (mode, flow)."""
  config = SamplingConfig() if config is None else config
  probs = resolve_probs(config, dataset, camera)
  mode, selected = sample_tracks(key, flow.category, probs=probs, part_range=config.part_range,
                                 all_range=config.all_range)
  return mode, flow.select(selected)


def _check_key(key) -> None:
  dtype = getattr(key, "dtype", None)
  if dtype is None or not jnp.issubdtype(dtype, jax.dtypes.prng_key) or jnp.shape(key) != ():
    raise ValueError(f"key: expected a single typed key from jax.random.key, got shape {jnp.shape(key)} "
                     f"dtype {dtype}")


def single_mode(mode: str, count: int = 0, *, names: tuple[str, str] = ("mode", "count")) -> SamplingConfig:
  """Sampling that always draws flow mode `mode` ("none", "embodiment", "object", "all"); `count` > 0 draws
  exactly that many of its tracks (clipped to the pool), 0 the default ranges. Evaluation, generation and
  policy evaluation condition this way (e.g. the robot's own flow only, as at deployment). `names`: the two
  arguments' names in the errors (e.g. the config fields they come from)."""
  if mode not in MODE_NAMES:
    raise ValueError(f"{names[0]}: expected one of {MODE_NAMES}, got {mode!r}")
  if not is_int(count) or count < 0:
    raise ValueError(f"{names[1]}: expected an integer >= 0 (0: the default ranges), got {count!r}")
  probs = tuple(float(name == mode) for name in MODE_NAMES)
  if not count:
    return SamplingConfig(probs=probs)
  fixed = (int(count), int(count))
  return SamplingConfig(probs=probs, part_range=fixed, all_range=fixed)
