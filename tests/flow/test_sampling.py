"""Training-time track sampling (paper appendix "Training-Time Track Sampling"): statistics over many
keys against probabilities renormalised in numpy from the appendix's rule, subset and count checks,
overrides and bad input."""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from hydra0_jax.flow import sampling
from hydra0_jax.flow.tracks import ActionFlow

NUM_KEYS = 20000
N = 64


def _category(num_scene, num_embodiment, num_object, num_points=N, seed=0):
  """A shuffled category vector with the given pool sizes, the rest padding."""
  assert num_scene + num_embodiment + num_object <= num_points
  cat = np.full(num_points, -1, np.int8)
  cat[:num_scene] = 0
  cat[num_scene:num_scene + num_embodiment] = 1
  cat[num_scene + num_embodiment:num_scene + num_embodiment + num_object] = 2
  return np.random.default_rng(seed).permutation(cat)


@functools.lru_cache(maxsize=None)
def _vmapped_sampler(probs, part_range, all_range):
  """One compiled sampler per static setting, shared by the tests (compiles dominate their runtime)."""
  def draw(key, category):
    return sampling.sample_tracks(key, category, probs=probs, part_range=part_range, all_range=all_range)
  return jax.jit(jax.vmap(draw, in_axes=(0, None)))


def _draw(category, num_keys=NUM_KEYS, seed=0, probs=sampling.DEFAULT_PROBS,
          part_range=sampling.DEFAULT_PART_RANGE, all_range=sampling.DEFAULT_ALL_RANGE):
  keys = jax.random.split(jax.random.key(seed), num_keys)
  fn = _vmapped_sampler(tuple(probs), tuple(part_range), tuple(all_range))
  mode, selected = fn(keys, jnp.asarray(category))
  return np.asarray(mode), np.asarray(selected)


def _reference_probs(category, probs):
  """The appendix's rule in float64: drop modes with empty pools, renormalise, else fall back to none."""
  category = np.asarray(category)
  available = np.array([True, (category == 1).any(), (category == 2).any(), (category >= 0).any()])
  weights = np.asarray(probs, np.float64) * available
  if weights.sum() == 0:
    return np.array([1.0, 0.0, 0.0, 0.0])
  return weights / weights.sum()


SMALL_RANGES = dict(part_range=(4, 16), all_range=(40, 80))


@pytest.mark.parametrize("pools, kwargs", [
    ((20, 10, 10), {}),
    ((20, 10, 0), {}),  # no object
    ((20, 0, 10), {}),  # no embodiment
    ((30, 0, 0), {}),  # only scene: none or all
    ((0, 0, 0), {}),  # only padding: always none
    ((0, 5, 0), dict(probs=(0.0, 0.3, 0.5, 0.2))),  # none has probability 0; object dropped
    ((30, 0, 0), dict(probs=(0.0, 1.0, 0.0, 0.0), part_range=(4, 4))),  # nothing positive left: none
])
def test_mode_frequencies_match_renormalised_probs(pools, kwargs):
  category = _category(*pools)
  mode, _ = _draw(category, **kwargs)
  probs = kwargs.get("probs", sampling.DEFAULT_PROBS)
  expected = _reference_probs(category, probs)
  freq = np.bincount(mode, minlength=4) / NUM_KEYS
  assert mode.min() >= 0 and mode.max() <= 3
  for m in range(4):
    if expected[m] == 0:
      assert freq[m] == 0, (m, freq)
    else:
      sigma = math.sqrt(expected[m] * (1 - expected[m]) / NUM_KEYS)
      assert abs(freq[m] - expected[m]) <= 5 * sigma + 1e-12, (m, freq, expected)
  np.testing.assert_allclose(np.asarray(sampling.mode_probabilities(category, probs)), expected, atol=1e-6)


@pytest.mark.parametrize("pools, kwargs, num_points, num_keys", [
    # Default ranges: 5 embodiment tracks (clipped from 1..128), 200 object (never clipped), 300 in all
    # (clipped from 256..1024).
    ((95, 5, 200), {}, 400, 5000),
    # Small ranges at small N: embodiment partly clipped, object not, all partly clipped ...
    ((10, 5, 30), SMALL_RANGES, N, NUM_KEYS),
    # ... and pools below lo: always the whole pool.
    ((2, 3, 20), SMALL_RANGES, N, NUM_KEYS),
])
def test_selection_is_subset_of_pool_and_counts_in_range_clipped(pools, kwargs, num_points, num_keys):
  category = _category(*pools, num_points=num_points, seed=1)
  mode, selected = _draw(category, num_keys=num_keys, seed=1, **kwargs)
  part_range = kwargs.get("part_range", sampling.DEFAULT_PART_RANGE)
  all_range = kwargs.get("all_range", sampling.DEFAULT_ALL_RANGE)
  pool_of = {1: category == 1, 2: category == 2, 3: category >= 0}
  range_of = {1: part_range, 2: part_range, 3: all_range}
  assert not selected[mode == 0].any()
  for m, pool in pool_of.items():
    rows = selected[mode == m]
    assert rows.shape[0] > 0.1 * num_keys
    assert not rows[:, ~pool].any(), f"mode {m} selected outside its pool"
    lo, hi = range_of[m]
    c = rows.sum(-1)
    pool_size = int(pool.sum())
    assert c.min() >= min(lo, pool_size) and c.max() <= min(hi, pool_size)
    # count = min(U{lo..hi}, pool): P(count == pool) = P(U >= pool).
    p_clip = (hi - max(lo, pool_size) + 1) / (hi - lo + 1) if pool_size <= hi else 0.0
    sigma = math.sqrt(max(p_clip * (1 - p_clip), 1e-12) / len(c))
    assert abs(np.mean(c == pool_size) - p_clip) <= 5 * sigma + 1e-9, (m, np.mean(c == pool_size), p_clip)


def test_count_distribution_uniform():
  # Unclipped counts are uniform on the range: embodiment 4..9 (pool 10), object 4..16 (pool 40),
  # all 40..53 (pool 54); the clipped mass sits on the pool size (checked above).
  category = _category(4, 10, 40, num_points=N, seed=2)
  mode, selected = _draw(category, seed=2, **SMALL_RANGES)
  count = selected.sum(-1)
  for m, (lo, top) in {1: (4, 9), 2: (4, 16), 3: (40, 53)}.items():
    c = count[mode == m]
    c = c[c <= top]
    observed = np.bincount(c - lo, minlength=top - lo + 1)
    assert c.min() >= lo and observed.shape[0] == top - lo + 1 and observed.min() > 0
    p_value = stats.chisquare(observed).pvalue
    assert p_value > 1e-6, (m, p_value)


def test_subsets_uniform_over_pool():
  # Fixed count 4 from a pool of 8 embodiment tracks: all C(8, 4) = 70 subsets equally likely.
  category = _category(6, 8, 4, num_points=N, seed=3)
  mode, selected = _draw(category, seed=3, probs=(0.0, 1.0, 0.0, 0.0), part_range=(4, 4))
  assert (mode == 1).all()
  pool_idx = np.flatnonzero(category == 1)
  assert (selected.sum(-1) == 4).all()
  inclusion = selected[:, pool_idx].mean(0)
  sigma = math.sqrt(0.5 * 0.5 / NUM_KEYS)
  assert np.abs(inclusion - 0.5).max() <= 5 * sigma
  subsets = {s: i for i, s in enumerate(itertools.combinations(range(8), 4))}
  ids = [subsets[tuple(np.flatnonzero(row[pool_idx]))] for row in selected]
  observed = np.bincount(ids, minlength=len(subsets))
  assert stats.chisquare(observed).pvalue > 1e-6


def test_inclusion_uniform_with_random_count():
  # Object mode draws 1..128 from 40 object tracks: each member's inclusion rate is E[min(c, 40)] / 40.
  category = _category(10, 4, 40, num_points=N, seed=4)
  mode, selected = _draw(category, seed=4)
  rows = selected[mode == 2][:, category == 2]
  expected = np.mean(np.minimum(np.arange(1, 129), 40)) / 40
  inclusion = rows.mean(0)
  sigma = math.sqrt(expected * (1 - expected) / rows.shape[0])
  assert np.abs(inclusion - expected).max() <= 5 * sigma, (inclusion.min(), inclusion.max(), expected)


def test_single_key_matches_vmapped_and_is_deterministic():
  category = _category(20, 10, 10)
  keys = jax.random.split(jax.random.key(0), NUM_KEYS)
  mode_v, selected_v = _draw(category)
  for i in (0, 1, 17):
    mode, selected = sampling.sample_tracks(keys[i], jnp.asarray(category))
    assert mode.dtype == jnp.int32 and mode.shape == () and selected.shape == (N,) and selected.dtype == bool
    assert int(mode) == mode_v[i] and np.array_equal(np.asarray(selected), selected_v[i])
  again = sampling.sample_tracks(keys[17], jnp.asarray(category))
  assert int(again[0]) == mode_v[17] and np.array_equal(np.asarray(again[1]), selected_v[17])
  assert len(set(mode_v[:64].tolist())) > 1  # different keys give different draws


def test_apply_selection_and_sample_flow():
  rng = np.random.default_rng(5)
  category = _category(20, 10, 10, seed=5)
  flow = ActionFlow.create(rng.uniform(0, 60, (3, N, 2)).astype(np.float32), rng.random((3, N)) < 0.7,
                           category, width=64, height=48)
  selected = rng.random(N) < 0.5
  out = sampling.apply_selection(flow, selected)
  keep = selected & (category >= 0)
  np.testing.assert_array_equal(np.asarray(out.category), np.where(keep, category, -1))
  np.testing.assert_array_equal(np.asarray(out.visible), np.asarray(flow.visible) & keep[None])
  np.testing.assert_array_equal(np.asarray(out.tracks), np.asarray(flow.tracks))
  with pytest.raises(ValueError, match=r"selected: expected shape \[N\]"):
    sampling.apply_selection(flow, selected[:-1])

  config = sampling.SamplingConfig(camera_probs={("droid", "wrist"): (0, 0, 1, 0)})
  for key in jax.random.split(jax.random.key(1), 8):
    mode, sub = sampling.sample_flow(key, flow, config, "droid", "wrist")
    assert int(mode) == 2
    cat = np.asarray(sub.category)
    assert set(np.unique(cat)) <= {-1, 2} and 1 <= (cat == 2).sum() <= 10


def test_resolve_probs_order():
  config = sampling.SamplingConfig(
      probs=(0.1, 0.3, 0.3, 0.3),
      dataset_probs={"droid": (0.0, 1.0, 1.0, 0.0), "bridge": [0.2, 0.8, 0.0, 0.0]},
      camera_probs={("droid", "wrist_left"): (1.0, 0.0, 0.0, 0.0), ("aloha", "top"): (0, 0, 0, 1)})
  assert sampling.resolve_probs(config, "droid", "wrist_left") == (1.0, 0.0, 0.0, 0.0)  # camera beats dataset
  assert sampling.resolve_probs(config, "droid", "exterior_1_left") == (0.0, 1.0, 1.0, 0.0)
  assert sampling.resolve_probs(config, "droid") == (0.0, 1.0, 1.0, 0.0)
  assert sampling.resolve_probs(config, "bridge", "cam0") == (0.2, 0.8, 0.0, 0.0)
  assert sampling.resolve_probs(config, "aloha", "top") == (0.0, 0.0, 0.0, 1.0)  # camera without dataset entry
  assert sampling.resolve_probs(config, "aloha", "left_wrist") == (0.1, 0.3, 0.3, 0.3)
  assert sampling.resolve_probs(config, "other", "wrist_left") == (0.1, 0.3, 0.3, 0.3)
  assert sampling.resolve_probs(config) == (0.1, 0.3, 0.3, 0.3)
  assert sampling.resolve_probs(sampling.SamplingConfig()) == sampling.DEFAULT_PROBS
  # Immutable and hashable (a static argument of a jitted step); equal configs hash equal.
  twin = sampling.SamplingConfig(probs=[0.1, 0.3, 0.3, 0.3], dataset_probs=dict(config.dataset_probs),
                                 camera_probs=dict(config.camera_probs))
  assert twin == config and hash(twin) == hash(config)
  with pytest.raises(TypeError):
    config.dataset_probs["new"] = (1, 0, 0, 0)
  with pytest.raises(ValueError, match="config: expected a SamplingConfig"):
    sampling.resolve_probs({"probs": sampling.DEFAULT_PROBS}, "droid")


@pytest.mark.parametrize("kwargs, match", [
    (dict(probs=(0.5, 0.5, 0.0)), r"probs: expected 4 entries"),
    (dict(probs=(0.5, -0.1, 0.3, 0.3)), r"probs: expected finite entries >= 0"),
    (dict(probs=(0.5, float("nan"), 0.3, 0.3)), r"probs: expected finite entries >= 0"),
    (dict(probs=(0, 0, 0, 0)), r"probs: expected a positive sum"),
    (dict(probs="abcd"), r"probs: expected 4"),
    (dict(part_range=(0, 10)), r"part_range: expected 1 <= lo <= hi, got \(0, 10\)"),
    (dict(part_range=(10, 5)), r"part_range: expected 1 <= lo <= hi"),
    (dict(all_range=(256,)), r"all_range: expected a pair"),
    (dict(all_range=(1.5, 4)), r"all_range: expected integer bounds"),
])
def test_bad_sampling_arguments(kwargs, match):
  with pytest.raises(ValueError, match=match):
    sampling.sample_tracks(jax.random.key(0), jnp.zeros(8, jnp.int8), **kwargs)


def test_bad_key_category_and_config():
  category = jnp.zeros(8, jnp.int8)
  with pytest.raises(ValueError, match=r"key: expected a single typed key"):
    sampling.sample_tracks(np.zeros(2, np.uint32), category)
  with pytest.raises(ValueError, match=r"key: expected a single typed key"):
    sampling.sample_tracks(jax.random.split(jax.random.key(0), 2), category)
  with pytest.raises(ValueError, match=r"category: expected shape \[N\] with an integer dtype"):
    sampling.sample_tracks(jax.random.key(0), jnp.zeros((2, 4), jnp.int8))
  with pytest.raises(ValueError, match=r"category: expected shape \[N\] with an integer dtype"):
    sampling.sample_tracks(jax.random.key(0), jnp.zeros(8, jnp.float32))
  with pytest.raises(ValueError, match=r"SamplingConfig.probs: expected 4 entries"):
    sampling.SamplingConfig(probs=(1.0, 0.0))
  with pytest.raises(ValueError, match=r"SamplingConfig.all_range: expected 1 <= lo <= hi"):
    sampling.SamplingConfig(all_range=(300, 200))
  with pytest.raises(ValueError, match=r"SamplingConfig.dataset_probs\['droid'\]: expected a positive sum"):
    sampling.SamplingConfig(dataset_probs={"droid": (0, 0, 0, 0)})
  with pytest.raises(ValueError, match=r"SamplingConfig.camera_probs: expected \(dataset, camera\)"):
    sampling.SamplingConfig(camera_probs={"wrist": (1, 0, 0, 0)})
  with pytest.raises(ValueError, match=r"SamplingConfig.dataset_probs: expected a mapping"):
    sampling.SamplingConfig(dataset_probs=[("droid", (1, 0, 0, 0))])
