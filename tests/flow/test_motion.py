"""Tests for hydra0_jax.flow.motion (appendix "Motion-Feature Aggregation", architecture.md §1.3 / §3).

References are written here from the equations in numpy float64 (explicit loops over cells, stable
argsort top-k, bilinear sampling with zero padding), independent of the jnp code; the scatter path is
checked against the dense one on random inputs and edge cases, under jit and vmap.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.bench.common import compiled_temp_bytes
from hydra0_jax.flow import motion


# --- numpy float64 references, from the appendix and architecture.md §3 -------------------------------------

def ref_pool(tracks, visible, stride):
  t, n = visible.shape
  k_total = 1 + (t - 1) // stride
  pooled = np.zeros((k_total, n, 2))
  pooled_visible = np.zeros((k_total, n), bool)
  for k in range(k_total):
    frames = [0] if k == 0 else list(range(stride * k - (stride - 1), stride * k + 1))
    for i in range(n):
      seen = [f for f in frames if visible[f, i]]
      if seen:
        pooled_visible[k, i] = True
        pooled[k, i] = np.mean([tracks[f, i] for f in seen], axis=0)
  return pooled, pooled_visible


def ref_bilinear(latent, points):
  """align_corners=False: continuous index (x s + w)/2 - 0.5; out-of-grid corners contribute 0."""
  latent = np.asarray(latent, np.float64)
  h, w, c = latent.shape
  s = min(h, w)
  out = np.zeros((len(points), c))
  for n, (x, y) in enumerate(np.asarray(points, np.float64)):
    cx, cy = (x * s + w) / 2 - 0.5, (y * s + h) / 2 - 0.5
    j0, i0 = int(np.floor(cx)), int(np.floor(cy))
    for i, wy in ((i0, 1 - (cy - i0)), (i0 + 1, cy - i0)):
      for j, wx in ((j0, 1 - (cx - j0)), (j0 + 1, cx - j0)):
        if 0 <= i < h and 0 <= j < w:
          out[n] += wy * wx * latent[i, j]
  return out


def ref_propagate(latent, tracks, visible, beta, top_k):
  latent = np.asarray(latent, np.float64)
  tracks = np.asarray(tracks, np.float64)
  visible = np.asarray(visible, bool)
  h, w, c = latent.shape
  k_total = tracks.shape[0]
  s = min(h, w)
  feats = ref_bilinear(latent, tracks[0])
  out_m = np.zeros((k_total, h, w, c))
  out_g = np.zeros((k_total, h, w))
  for k in range(k_total):
    mask = (visible[0] & visible[k]).astype(np.float64)
    for i in range(h):
      for j in range(w):
        p = np.array([(2 * j + 1 - w) / s, (2 * i + 1 - h) / s])
        wts = mask * np.exp(-beta * np.sum((p - tracks[k]) ** 2, axis=-1))
        keep = np.argsort(-wts, kind="stable")[:top_k]  # ties: lower track index first
        out_m[k, i, j] = np.sum(wts[keep, None] * feats[keep], axis=0)
        out_g[k, i, j] = np.clip(np.sum(wts[keep]), 0.0, 1.0)
  return out_m, out_g


def random_inputs(rng, h, w, c, k, n, p_visible=0.8, margin=0.3):
  s = min(h, w)
  latent = rng.normal(size=(h, w, c)).astype(np.float32)
  extent = np.array([w / s + margin, h / s + margin])
  tracks = rng.uniform(-extent, extent, size=(k, n, 2)).astype(np.float32)
  visible = rng.random((k, n)) < p_visible
  return latent, tracks, visible


# --- pool_to_latent --------------------------------------------------------------------------------

@pytest.mark.parametrize("stride,t", [(4, 13), (4, 1), (2, 7), (1, 3)])
def test_pool_matches_numpy_loop(stride, t):
  rng = np.random.default_rng(t + 10 * stride)
  n = 9
  tracks = rng.uniform(0, 100, size=(t, n, 2)).astype(np.float32)
  visible = rng.random((t, n)) < 0.5
  visible[:, 0] = False  # never visible
  if t > 1:
    visible[1:1 + stride, 1] = False  # all-invisible window at latent 1
  got_tracks, got_visible = motion.pool_to_latent(tracks, visible, stride)
  want_tracks, want_visible = ref_pool(tracks, visible, stride)
  np.testing.assert_array_equal(np.asarray(got_visible), want_visible)
  np.testing.assert_allclose(np.asarray(got_tracks), want_tracks, rtol=1e-6, atol=1e-4)
  assert not np.asarray(got_visible)[:, 0].any() and np.all(np.asarray(got_tracks)[:, 0] == 0)


def test_pool_bad_inputs():
  with pytest.raises(ValueError, match=r"T = 1 \+ 4 \(K - 1\).*got T = 6"):
    motion.pool_to_latent(np.zeros((6, 3, 2), np.float32), np.zeros((6, 3), bool))
  with pytest.raises(ValueError, match=r"tracks: expected shape \[T, N, 2\]"):
    motion.pool_to_latent(np.zeros((5, 3), np.float32), np.zeros((5, 3), bool))
  with pytest.raises(ValueError, match=r"visible: expected shape \[T, N\]"):
    motion.pool_to_latent(np.zeros((5, 3, 2), np.float32), np.zeros((5, 4), bool))
  with pytest.raises(ValueError, match="temporal_stride"):
    motion.pool_to_latent(np.zeros((5, 3, 2), np.float32), np.zeros((5, 3), bool), 0)


# --- dense against the numpy reference --------------------------------------------------------------

@pytest.mark.parametrize("h,w,c,k,beta", [
    (5, 8, 4, 3, 220.0),  # w > h
    (8, 5, 1, 3, 220.0),  # h > w
    (6, 6, 4, 1, 220.0),
    (7, 4, 1, 1, 20.0),  # wide kernels: top-k really chooses among overlapping tracks
    (4, 9, 4, 3, 20.0),
])
def test_dense_matches_numpy_reference(h, w, c, k, beta):
  rng = np.random.default_rng(h * 100 + w * 10 + c + k)
  latent, tracks, visible = random_inputs(rng, h, w, c, k, n=24)
  for top_k in (1, 2):
    got_m, got_g = motion.propagate(latent, tracks, visible, beta=beta, top_k=top_k, impl="dense")
    want_m, want_g = ref_propagate(latent, tracks, visible, beta, top_k)
    assert got_m.shape == (k, h, w, c) and got_g.shape == (k, h, w)
    assert got_m.dtype == jnp.float32 and got_g.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got_m), want_m, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got_g), want_g, rtol=1e-5, atol=1e-6)
  assert want_g.max() > 0.1  # the splat actually reached some cells


def test_source_features_match_bilinear_reference():
  rng = np.random.default_rng(3)
  latent = rng.normal(size=(5, 7, 3)).astype(np.float32)
  points = rng.uniform(-2.0, 2.0, size=(50, 2)).astype(np.float32)  # many corners off the grid
  points[0] = [-1e9, 1e9]  # far away: must not overflow, must be zero
  got = motion.sample_source_features(latent, jnp.asarray(points))
  np.testing.assert_allclose(np.asarray(got), ref_bilinear(latent, points), rtol=1e-5, atol=1e-5)
  assert np.all(np.asarray(got)[0] == 0)


# --- scatter against dense ---------------------------------------------------------------------------

def assert_scatter_matches_dense(latent, tracks, visible, beta, top_k):
  dense_m, dense_g = motion.propagate(latent, tracks, visible, beta=beta, top_k=top_k, impl="dense")
  scat_m, scat_g = motion.propagate(latent, tracks, visible, beta=beta, top_k=top_k, impl="scatter")
  # Scatter drops weights below 1e-6 that dense may keep: at most top_k * 1e-6 * |h| per cell.
  feature_scale = float(np.max(np.abs(latent))) if np.size(latent) else 0.0
  tol = top_k * motion.WEIGHT_FLOOR * (feature_scale + 1.0) + 1e-6
  np.testing.assert_allclose(np.asarray(scat_m), np.asarray(dense_m), rtol=0, atol=tol)
  np.testing.assert_allclose(np.asarray(scat_g), np.asarray(dense_g), rtol=0, atol=tol)
  return scat_m, scat_g


@pytest.mark.parametrize("beta", [220.0, 50.0])
@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_scatter_matches_dense_random(beta, top_k):
  rng = np.random.default_rng(int(beta) + top_k)
  # s = 14 makes the static window tight for both betas (r s / 2 = 1.75 and 3.68 cells): one cell less
  # would drop weights well above the 1e-6 floor.
  h, w = (14, 20) if top_k % 2 else (20, 14)
  latent, tracks, visible = random_inputs(rng, h, w, 3, 3, n=80)
  _, g = assert_scatter_matches_dense(latent, tracks, visible, beta, top_k)
  assert float(jnp.max(g)) > 0.5


def edge_case_flows(rng, h, w, k, n=8):
  """Named (tracks[K, n, 2], visible[K, n]) edge cases of one shape, so that one compile serves all."""
  s = min(h, w)
  cases = {}
  tracks = rng.uniform(-1, 1, size=(k, n, 2)).astype(np.float32)
  cases["no visible track"] = (tracks, np.zeros((k, n), bool))

  tracks = rng.uniform(-1, 1, size=(k, n, 2)).astype(np.float32)
  vis = np.zeros((k, n), bool)
  vis[:, 3] = True  # one real track among invisible padding slots
  cases["one track"] = (tracks, vis)

  # Identical tracks at k >= 1 with different frame-0 features: exact weight ties, so the lower track
  # index must win (its feature differs, so a wrong winner shows in M).
  tracks = rng.uniform(-0.8, 0.8, size=(k, n, 2)).astype(np.float32)
  tracks[1:, :] = tracks[1:, :1]
  cases["identical tracks"] = (tracks, np.ones((k, n), bool))

  # Just outside the grid (windows partly on it), further out, far away, huge, and one inside.
  edge = np.array([w / s, h / s], np.float32)
  tracks = np.array([
      [edge[0] + 0.05, 0.0], [-edge[0] - 0.1, 0.3], [0.2, edge[1] + 0.07], [0.0, -edge[1] - 0.02],
      [edge[0] + 0.3, edge[1] + 0.3], [40.0, -40.0], [1e9, -1e9], [0.1, 0.1]], np.float32)[None].repeat(k, 0)
  tracks[1:] += rng.normal(scale=0.05, size=tracks[1:].shape).astype(np.float32)
  cases["outside the grid"] = (tracks, np.ones((k, n), bool))

  # Invisible at frame 0 (m_{n,0} = 0): never splats. Visible only at frame 0: splats at k = 0 only.
  tracks = rng.uniform(-1, 1, size=(k, n, 2)).astype(np.float32)
  vis = np.ones((k, n), bool)
  vis[0, : n // 2] = False
  vis[1:, n // 2:] = False
  cases["invisible at 0 / visible only at 0"] = (tracks, vis)
  return cases


@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_scatter_edge_cases(top_k):
  rng = np.random.default_rng(top_k)
  h, w, c, k = 8, 12, 2, 3
  latent = rng.normal(size=(h, w, c)).astype(np.float32)
  cases = edge_case_flows(rng, h, w, k)
  tracks, visible = (np.stack(x) for x in zip(*cases.values()))
  tol = top_k * motion.WEIGHT_FLOOR * (float(np.abs(latent).max()) + 1.0) + 1e-6
  for beta in (220.0, 50.0):
    results = {}
    for impl in motion.IMPLS:
      fn = jax.vmap(functools.partial(motion.propagate, beta=beta, top_k=top_k, impl=impl), in_axes=(None, 0, 0))
      results[impl] = [np.asarray(x) for x in fn(latent, tracks, visible)]
    for b, name in enumerate(cases):
      for got, want in zip(results["scatter"], results["dense"]):
        np.testing.assert_allclose(got[b], want[b], rtol=0, atol=tol, err_msg=name)
      if name != "no visible track":
        want_m, want_g = ref_propagate(latent, tracks[b], visible[b], beta, top_k)
        np.testing.assert_allclose(results["scatter"][0][b], want_m, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(results["scatter"][1][b], want_g, atol=1e-5, err_msg=name)
    m, g = results["scatter"]
    assert not m[0].any() and not g[0].any()  # no visible track: exactly zero
    last = len(cases) - 1  # invisible at frame 0 never splats; visible only at frame 0 splats at k = 0 only
    assert not m[last, 1:].any() and not g[last, 1:].any() and g[last, 0].max() > 0
  # A single track (N = 1) of its own shape, always visible.
  one_tracks, one_visible = tracks[1][:, 3:4], np.ones((k, 1), bool)
  m, _ = assert_scatter_matches_dense(latent, one_tracks, one_visible, 220.0, top_k)
  np.testing.assert_allclose(np.asarray(m), ref_propagate(latent, one_tracks, one_visible, 220.0, top_k)[0], atol=1e-5)


def test_scatter_under_vmap_and_jit():
  rng = np.random.default_rng(7)
  batch = [random_inputs(rng, 10, 13, 4, 3, n=30) for _ in range(3)]
  latents, tracks, visible = (np.stack(x) for x in zip(*batch))
  batched = jax.vmap(functools.partial(motion.propagate, impl="scatter"))(latents, tracks, visible)
  jitted = jax.jit(functools.partial(motion.propagate, beta=50.0, top_k=3, impl="scatter"))
  for b in range(3):
    dense_m, dense_g = motion.propagate(latents[b], tracks[b], visible[b], impl="dense")
    np.testing.assert_allclose(np.asarray(batched[0][b]), np.asarray(dense_m), atol=1e-5)
    np.testing.assert_allclose(np.asarray(batched[1][b]), np.asarray(dense_g), atol=1e-5)
    jit_m, jit_g = jitted(latents[b], tracks[b], visible[b])
    dense_m, dense_g = motion.propagate(latents[b], tracks[b], visible[b], beta=50.0, top_k=3, impl="dense")
    np.testing.assert_allclose(np.asarray(jit_m), np.asarray(dense_m), atol=1e-5)
    np.testing.assert_allclose(np.asarray(jit_g), np.asarray(dense_g), atol=1e-5)


def test_bf16_latent_is_cast_up():
  rng = np.random.default_rng(11)
  latent, tracks, visible = random_inputs(rng, 6, 9, 4, 3, n=20)
  latent_bf16 = jnp.asarray(latent, jnp.bfloat16)
  for impl in motion.IMPLS:
    m, g = motion.propagate(latent_bf16, tracks, visible, impl=impl)
    want_m, want_g = motion.propagate(latent_bf16.astype(jnp.float32), tracks, visible, impl=impl)
    assert m.dtype == jnp.float32 and g.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(m), np.asarray(want_m))
    np.testing.assert_array_equal(np.asarray(g), np.asarray(want_g))


def test_scatter_memory_grows_much_less_than_dense():
  h, w, c, k = 30, 52, 4, 5
  growth = {}
  for impl in motion.IMPLS:
    fn = jax.jit(functools.partial(motion.propagate, impl=impl))
    sizes = []
    for n in (64, 512):
      args = (jnp.zeros((h, w, c)), jnp.zeros((k, n, 2)), jnp.zeros((k, n), bool))
      sizes.append(compiled_temp_bytes(fn, *args))
    if None in sizes:
      pytest.skip("the backend reports no compiled memory analysis")
    growth[impl] = sizes[1] - sizes[0]
  # Dense grows with K h w N (4 bytes each: 28 MB here); scatter with K N window (81 cells at beta 220).
  assert growth["dense"] >= k * h * w * (512 - 64) * 4
  assert growth["scatter"] * 4 < growth["dense"], growth


# --- motion_condition and bad inputs ---------------------------------------------------------------

def test_motion_condition_matches_reference_composition():
  rng = np.random.default_rng(5)
  width, height, t, n = 64, 40, 9, 12
  latent = rng.normal(size=(5, 8, 3)).astype(np.float32)
  tracks_px = rng.uniform([-5, -5], [width + 5, height + 5], size=(t, n, 2)).astype(np.float32)
  visible = rng.random((t, n)) < 0.7
  short = min(width, height)
  tracks_norm = (2.0 * tracks_px.astype(np.float64) - np.array([width, height])) / short  # architecture.md §3
  pooled, pooled_visible = ref_pool(tracks_norm, visible, 4)
  want_m, want_g = ref_propagate(latent, pooled, pooled_visible, 220.0, 2)
  for impl in motion.IMPLS:
    m, g = motion.motion_condition(latent, tracks_px, visible, width=width, height=height, impl=impl)
    assert m.shape == (3, 5, 8, 3) and g.shape == (3, 5, 8)
    np.testing.assert_allclose(np.asarray(m), want_m, atol=1e-5)
    np.testing.assert_allclose(np.asarray(g), want_g, atol=1e-5)


def test_propagate_bad_inputs():
  latent, tracks, visible = np.zeros((4, 5, 2), np.float32), np.zeros((3, 6, 2), np.float32), np.ones((3, 6), bool)
  cases = [
      (dict(first_latent=np.zeros((4, 5), np.float32)), r"first_latent: expected shape \[h, w, C\].*got \(4, 5\)"),
      (dict(first_latent=np.zeros((4, 5, 2), np.int32)), r"first_latent: expected a floating dtype"),
      (dict(tracks_norm=np.zeros((3, 6, 3), np.float32)), r"tracks_norm: expected shape \[K, N, 2\].*got \(3, 6, 3\)"),
      (dict(visible=np.ones((3, 5), bool)), r"visible: expected shape \[K, N\] = \(3, 6\), got \(3, 5\)"),
      (dict(beta=-1.0), r"beta: expected .* > 0"),
      (dict(top_k=0), r"top_k: expected an integer >= 1, got 0"),
      (dict(impl="sparse"), r"impl: expected one of \('scatter', 'dense'\), got 'sparse'"),
  ]
  for override, message in cases:
    kwargs = dict(first_latent=latent, tracks_norm=tracks, visible=visible, beta=220.0, top_k=2, impl="scatter")
    kwargs.update(override)
    with pytest.raises(ValueError, match=message):
      motion.propagate(kwargs.pop("first_latent"), kwargs.pop("tracks_norm"), kwargs.pop("visible"), **kwargs)
  with pytest.raises(ValueError, match="width"):
    motion.motion_condition(latent, np.zeros((5, 6, 2), np.float32), np.ones((5, 6), bool), width=0, height=10)
