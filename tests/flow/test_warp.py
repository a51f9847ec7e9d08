"""Tests for hydra0_jax.flow.warp (the pixel-space warp prior, models/world.py `prior = "pixel_warp"`) and the
per-frame-value splat it is built on (`motion.splat`).

References are written here in numpy float64 from the docstrings' definitions (explicit loops over cells,
stable argsort top-k, bilinear upsampling with half-pixel centres and edge clamping, bilinear sampling with
clamped coordinates), independent of the jnp code.
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.flow import motion, warp
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import configs, world

# One set of small shapes for the whole file (few compilations).
GRID = (6, 9)  # the splat / displacement grid (h, w)
K, N, V = 3, 7, 3
FRAME = (12, 16)  # pixels (H, W) of the warp tests, cells of 2 x 2 pixels
CELLS = (6, 8)
CODEC = codec_lib.PixelShuffleCodec(spatial_stride=2)  # lossless, C = 4 * 3 * 2^2 = 48


# --- numpy float64 references ---------------------------------------------------------------------------------

def ref_splat(values, tracks, visible, grid, beta, top_k):
  """(sum of kept w values, sum of kept w, kept weights [K, h, w, top_k]) of the top-k Gaussian splat."""
  values = np.asarray(values, np.float64)
  tracks = np.asarray(tracks, np.float64)
  visible = np.asarray(visible, bool)
  h, w = grid
  s = min(h, w)
  k_total, _, v = values.shape
  total = np.zeros((k_total, h, w, v))
  weight = np.zeros((k_total, h, w))
  kept = np.zeros((k_total, h, w, top_k))
  for k in range(k_total):
    mask = (visible[0] & visible[k]).astype(np.float64)
    for i in range(h):
      for j in range(w):
        c = np.array([(2 * j + 1 - w) / s, (2 * i + 1 - h) / s])
        wts = mask * np.exp(-beta * np.sum((c - tracks[k]) ** 2, axis=-1))
        keep = np.argsort(-wts, kind="stable")[:top_k]  # ties: lower track index first
        total[k, i, j] = np.sum(wts[keep, None] * values[k, keep], axis=0)
        weight[k, i, j] = np.sum(wts[keep])
        kept[k, i, j, :len(keep)] = wts[keep]
  return total, weight, kept


def ref_displacement(tracks, visible, grid, beta, top_k):
  tracks = np.asarray(tracks, np.float64)
  total, weight, kept = ref_splat(tracks - tracks[:1], tracks, visible, grid, beta, top_k)
  reached = weight > 0
  mean = np.where(reached[..., None], total / np.where(reached, weight, 1.0)[..., None], 0.0)
  return mean, np.clip(weight, 0.0, 1.0), weight, kept


def ref_upsample_axis(x, axis, size):
  """Linear upsampling along one axis, half-pixel centres, edge samples clamped."""
  x = np.moveaxis(np.asarray(x, np.float64), axis, 0)
  n = x.shape[0]
  out = np.zeros((size,) + x.shape[1:])
  for p in range(size):
    c = min(max((p + 0.5) * n / size - 0.5, 0.0), n - 1.0)
    i0 = int(np.floor(c))
    i1 = min(i0 + 1, n - 1)
    f = c - i0
    out[p] = (1.0 - f) * x[i0] + f * x[i1]
  return np.moveaxis(out, 0, axis)


def ref_sample(frame, r, c):
  """Bilinear sample of frame [H, W, 3] at continuous index (r, c), coordinates clamped to the image."""
  height, width, _ = frame.shape
  r = min(max(r, 0.0), height - 1.0)
  c = min(max(c, 0.0), width - 1.0)
  r0, c0 = int(np.floor(r)), int(np.floor(c))
  r1, c1 = min(r0 + 1, height - 1), min(c0 + 1, width - 1)
  fr, fc = r - r0, c - c0
  return ((1 - fr) * (1 - fc) * frame[r0, c0] + (1 - fr) * fc * frame[r0, c1]
          + fr * (1 - fc) * frame[r1, c0] + fr * fc * frame[r1, c1])


def ref_warp(frame, displacement, gate):
  frame = np.asarray(frame, np.float64)
  height, width, _ = frame.shape
  pixels = 0.5 * min(height, width)
  d = ref_upsample_axis(ref_upsample_axis(displacement, 1, height), 2, width) * pixels  # [K, H, W, 2]
  g = ref_upsample_axis(ref_upsample_axis(gate, 1, height), 2, width)  # [K, H, W]
  out = np.zeros((d.shape[0], height, width, frame.shape[-1]))
  for k in range(d.shape[0]):
    for i in range(height):
      for j in range(width):
        moved = ref_sample(frame, i - d[k, i, j, 1], j - d[k, i, j, 0])
        out[k, i, j] = g[k, i, j] * moved + (1.0 - g[k, i, j]) * frame[i, j]
  return out


def random_tracks(rng, k=K, n=N, p_visible=0.8, extent=1.0):
  tracks = rng.uniform(-extent, extent, size=(k, n, 2)).astype(np.float32)
  visible = rng.random((k, n)) < p_visible
  visible[:, 0] = True  # at least one track seen at every frame
  visible[0, 1] = False  # one never splats (unseen at frame 0)
  visible[2, 2] = False  # one drops out at frame 2 only
  return tracks, visible


# --- motion.splat with per-frame values ------------------------------------------------------------------------

@pytest.mark.parametrize("impl", motion.IMPLS)
@pytest.mark.parametrize("beta,top_k", [(220.0, 2), (8.0, 2), (8.0, 3)])
def test_splat_matches_reference(impl, beta, top_k):
  rng = np.random.default_rng(0)
  tracks, visible = random_tracks(rng)
  values = rng.uniform(-1.0, 1.0, size=(K, N, V)).astype(np.float32)  # differ per frame
  total, weight = motion.splat(values, tracks, visible, GRID, beta=beta, top_k=top_k, impl=impl)
  ref_total, ref_weight, kept = ref_splat(values, tracks, visible, GRID, beta, top_k)
  assert total.shape == (K, *GRID, V) and weight.shape == (K, *GRID)
  assert total.dtype == jnp.float32 and weight.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(total), ref_total, atol=1e-5)
  np.testing.assert_allclose(np.asarray(weight), ref_weight, atol=1e-5)
  if beta == 8.0:
    # The test is about top-k: several tracks reach a cell, and the weight sum is not clipped.
    untruncated = ref_splat(values, tracks, visible, GRID, beta, N)[0]
    assert np.abs(untruncated - ref_total).max() > 1e-2
    assert ref_weight.max() > 1.0
  # Values differ per frame: splatting frame 0's values at every frame gives another answer.
  frozen = ref_splat(np.broadcast_to(values[:1], values.shape), tracks, visible, GRID, beta, top_k)[0]
  assert np.abs(frozen[1:] - ref_total[1:]).max() > 1e-2


@pytest.mark.parametrize("impl", motion.IMPLS)
def test_splat_ties_keep_the_lower_track_index(impl):
  # Tracks 1 and 3 sit at the same point at every frame (bit-identical weights); top_k = 1 keeps track 1.
  rng = np.random.default_rng(1)
  tracks, _ = random_tracks(rng)
  tracks[:, 3] = tracks[:, 1]
  visible = np.zeros((K, N), bool)
  visible[:, [1, 3]] = True
  values = rng.uniform(-1.0, 1.0, size=(K, N, V)).astype(np.float32)
  total, weight = motion.splat(values, tracks, visible, GRID, beta=8.0, top_k=1, impl=impl)
  ref_total, ref_weight, _ = ref_splat(values, tracks, visible, GRID, 8.0, 1)
  np.testing.assert_allclose(np.asarray(total), ref_total, atol=1e-5)
  np.testing.assert_allclose(np.asarray(weight), ref_weight, atol=1e-5)
  other = ref_splat(values[:, [0, 3, 2, 1]], tracks[:, [0, 3, 2, 1]], visible[:, [0, 3, 2, 1]], GRID, 8.0, 1)[0]
  assert np.abs(other - ref_total).max() > 1e-2  # keeping track 3 instead would differ


# --- warp.displacement_field -------------------------------------------------------------------------------

@pytest.mark.parametrize("impl", motion.IMPLS)
@pytest.mark.parametrize("beta", [220.0, 8.0])
def test_displacement_field_matches_reference(impl, beta):
  rng = np.random.default_rng(2)
  tracks, visible = random_tracks(rng)
  d, g = warp.displacement_field(tracks, visible, GRID, beta=beta, top_k=2, impl=impl)
  ref_d, ref_g, ref_weight, kept = ref_displacement(tracks, visible, GRID, beta, 2)
  d, g = np.asarray(d), np.asarray(g)
  assert d.shape == (K, *GRID, 2) and g.shape == (K, *GRID)
  np.testing.assert_allclose(g, ref_g, atol=1e-5)
  assert g.min() >= 0.0 and g.max() <= 1.0
  # The mean is compared where the kept weights that the scatter path may drop (below its floor, 1e-6; float32
  # underflow for the dense path) are a negligible part of the cell's weight: there the mean of both paths is
  # the reference's to ~1e-6 relative.
  small = np.where(kept < 1e-5, kept, 0.0).sum(axis=-1)
  comparable = (ref_weight > 0) & (small <= 1e-6 * ref_weight)
  assert comparable[1:].sum() >= 5
  np.testing.assert_allclose(d[comparable], ref_d[comparable], atol=1e-5)
  # Where no track reaches (the float64 weight underflows float32 by far), the field is exactly 0.
  unreached = ref_weight < 1e-50
  np.testing.assert_array_equal(d[unreached], 0.0)
  np.testing.assert_array_equal(g[unreached], 0.0)
  if beta == 220.0:
    assert unreached.any()
  else:
    assert ref_g.max() == 1.0 and (ref_weight > 1.0).any()  # the gate is clipped somewhere
  # The field is not trivially 0: the tracks move.
  assert np.abs(ref_d[comparable]).max() > 0.1
  # Frame 0: no displacement at all.
  np.testing.assert_array_equal(d[0], 0.0)
  assert g[0].max() > 0.1


@pytest.mark.parametrize("impl", motion.IMPLS)
def test_displacement_field_of_still_tracks_is_zero(impl):
  rng = np.random.default_rng(3)
  tracks, visible = random_tracks(rng)
  still = np.broadcast_to(tracks[:1], tracks.shape).copy()
  d, g = warp.displacement_field(still, visible, GRID, beta=8.0, top_k=2, impl=impl)
  np.testing.assert_array_equal(np.asarray(d), 0.0)
  assert np.asarray(g)[1:].max() > 0.5  # the tracks are there, they just do not move
  # One still track (the others unseen at frame 0) among tracks that move: its displacement is 0 too.
  moving = tracks.copy()
  moving[:, 0] = tracks[0, 0]
  only = np.zeros((K, N), bool)
  only[:, 0] = True
  only[1:, 4] = True  # seen at frames 1, 2 but not 0: does not splat
  d, g = warp.displacement_field(moving, only, GRID, beta=8.0, top_k=2, impl=impl)
  np.testing.assert_array_equal(np.asarray(d), 0.0)
  assert np.asarray(g).max() > 0.5


# --- warp.warp_frames -------------------------------------------------------------------------------------

def _frame(seed=4):
  return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(*FRAME, 3)).astype(np.float32)


def test_jax_resize_linear_is_half_pixel_with_clamped_edges():
  # The premise of the reference upsampling (ref_upsample_axis), checked on the file's own shapes.
  x = np.random.default_rng(5).normal(size=(2, *CELLS)).astype(np.float32)
  got = np.asarray(jax.image.resize(jnp.asarray(x), (2, *FRAME), "linear"))
  np.testing.assert_allclose(got, ref_upsample_axis(ref_upsample_axis(x, 1, FRAME[0]), 2, FRAME[1]), atol=1e-6)


def test_warp_frames_zero_field_or_zero_gate_is_the_first_frame():
  frame = _frame()
  rng = np.random.default_rng(6)
  gate = rng.uniform(0.0, 1.0, size=(2, *CELLS)).astype(np.float32)
  out = np.asarray(warp.warp_frames(frame, np.zeros((2, *CELLS, 2), np.float32), gate))
  assert out.shape == (2, *FRAME, 3)
  np.testing.assert_allclose(out, np.broadcast_to(frame, out.shape), atol=1e-6)
  displacement = rng.uniform(-0.5, 0.5, size=(2, *CELLS, 2)).astype(np.float32)
  out = np.asarray(warp.warp_frames(frame, displacement, np.zeros((2, *CELLS), np.float32)))
  np.testing.assert_array_equal(out, np.broadcast_to(frame, out.shape))
  # ... while the same field with gate 1 does move the frame.
  out = np.asarray(warp.warp_frames(frame, displacement, np.ones((2, *CELLS), np.float32)))
  assert np.abs(out - frame).max() > 0.1


def test_warp_frames_integer_shift():
  frame = _frame()
  height, width = FRAME
  dx, dy = 3, -2  # pixels: content moves right by 3 and up by 2
  displacement = np.zeros((2, *CELLS, 2), np.float32)
  displacement[0, ..., 0] = dx * 2.0 / min(height, width)
  displacement[0, ..., 1] = dy * 2.0 / min(height, width)
  displacement[1] = -displacement[0]
  out = np.asarray(warp.warp_frames(frame, displacement, np.ones((2, *CELLS), np.float32)))
  # out[i, j] = frame[i - dy, j - dx] wherever that pixel exists.
  np.testing.assert_allclose(out[0, :height + dy, dx:], frame[-dy:, :width - dx], atol=1e-5)
  np.testing.assert_allclose(out[1, -dy:, :width - dx], frame[:height + dy, dx:], atol=1e-5)
  # Outside, the edge row / column is repeated (coordinates clamped).
  np.testing.assert_allclose(out[0, :height + dy, :dx], np.repeat(frame[-dy:, :1], dx, axis=1), atol=1e-5)
  np.testing.assert_allclose(out[0, height + dy:, dx:], np.repeat(frame[-1:, :width - dx], -dy, axis=0), atol=1e-5)


def test_warp_frames_matches_reference():
  frame = _frame()
  rng = np.random.default_rng(7)
  # A smooth field of up to ~3 px (normalised: * 2 / 12), reaching past the edges, and a gate in [0, 1].
  displacement = rng.uniform(-0.5, 0.5, size=(2, *CELLS, 2)).astype(np.float32)
  gate = rng.uniform(0.0, 1.0, size=(2, *CELLS)).astype(np.float32)
  out = np.asarray(warp.warp_frames(frame, displacement, gate))
  ref = ref_warp(frame, displacement, gate)
  np.testing.assert_allclose(out, ref, atol=1e-5)
  assert np.abs(ref - frame).max() > 0.1


# --- warp.pixel_warp_prior with the lossless pixel-shuffle codec ---------------------------------------------

B = 2


def _first(seed=8):
  frames = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(B, 1, *FRAME, 3)).astype(np.float32)
  latent = CODEC.encode(jnp.asarray(frames))[:, 0]  # [B, h, w, 48]
  return frames[:, 0], latent


def _decode_prior(prior, first_latent):
  return np.asarray(CODEC.decode(prior + first_latent[:, None]))  # [B, 1 + 4 (K - 1), H, W, 3]


def test_pixel_warp_prior_matches_reference_under_jit():
  frames, latent = _first()
  rng = np.random.default_rng(9)
  tracks = np.stack([random_tracks(rng)[0] for _ in range(B)])  # [B, K, N, 2]
  visible = np.stack([random_tracks(rng)[1] for _ in range(B)])
  beta = 1.0  # every weight of a seen track is above the scatter floor here: both paths keep the same tracks
  fn = jax.jit(lambda z, x, v: warp.pixel_warp_prior(CODEC, z, x, v, beta=beta, top_k=2))
  prior = fn(latent, tracks, visible)
  assert prior.shape == (B, K, *CELLS, CODEC.channels)
  prior = np.asarray(prior)
  np.testing.assert_array_equal(prior[:, 0], 0.0)
  decoded = _decode_prior(prior, latent)
  for b in range(B):
    d, g, weight, _ = ref_displacement(tracks[b], visible[b], CELLS, beta, 2)
    assert weight[1:].min() > 1e-3
    ref = ref_warp(frames[b], d[1:], g[1:])  # [K - 1, H, W, 3]
    expected = np.concatenate([frames[b][None], np.repeat(ref, CODEC.temporal_stride, axis=0)])
    np.testing.assert_allclose(decoded[b], expected, atol=2e-5)
    assert np.abs(ref - frames[b]).max() > 0.1
  # The eager call agrees with the jitted one.
  eager = np.asarray(warp.pixel_warp_prior(CODEC, latent, tracks, visible, beta=beta, top_k=2))
  np.testing.assert_allclose(eager, prior, atol=1e-5)


def test_pixel_warp_prior_of_still_tracks_is_zero():
  frames, latent = _first()
  rng = np.random.default_rng(10)
  tracks, visible = random_tracks(rng)
  still = np.broadcast_to(tracks[:1], (B, K, N, 2))
  prior = np.asarray(warp.pixel_warp_prior(CODEC, latent, still, np.broadcast_to(visible, (B, K, N)), beta=8.0))
  np.testing.assert_allclose(prior, 0.0, atol=1e-5)


def test_pixel_warp_prior_single_track_integer_shift():
  frames, latent = _first()
  height, width = FRAME
  pixels = 0.5 * min(height, width)
  dx, dy = 2, 1  # pixels at frame 1; twice that at frame 2
  start = np.zeros(2)  # the image centre, pixel corner (W / 2, H / 2)
  move = np.array([dx, dy]) / pixels
  tracks = np.zeros((B, K, N, 2), np.float32)
  for k in range(K):
    tracks[:, k, 0] = start + k * move
  visible = np.zeros((B, K, N), bool)
  visible[:, :, 0] = True  # the only visible track
  beta = 1e-3  # a wide splat: the gate is ~1 near the track, the displacement its own everywhere
  prior = np.asarray(warp.pixel_warp_prior(CODEC, latent, tracks, visible, beta=beta, impl="dense"))
  np.testing.assert_array_equal(prior[:, 0], 0.0)
  decoded = _decode_prior(prior, latent)
  centre_i, centre_j = height // 2, width // 2
  for k in (1, 2):
    sx, sy = k * dx, k * dy
    # Pixels around the destination (within 2 px of it), which read the first frame at (i - sy, j - sx).
    rows = slice(centre_i + sy - 2, centre_i + sy + 2)
    cols = slice(centre_j + sx - 2, centre_j + sx + 2)
    src_rows = slice(rows.start - sy, rows.stop - sy)
    src_cols = slice(cols.start - sx, cols.stop - sx)
    for t in range(1 + 4 * (k - 1), 1 + 4 * k):  # the latent frame's 4 video frames
      got = decoded[:, t, rows, cols]
      np.testing.assert_allclose(got, frames[:, src_rows, src_cols], atol=1e-3)
      assert np.abs(got - frames[:, rows, cols]).max() > 0.1  # not the unmoved frame


# --- erase: the vacated field, the background fill and the prior that uses them ---------------------------------

def ref_vacated(tracks, visible, grid, beta, top_k):
  """(V, F) of `warp.vacated_field` from its docstring: each track's displacement since frame 0 in cells
  (1 once unseen), splatted at its frame-0 position wherever it was seen at frame 0."""
  tracks = np.asarray(tracks, np.float64)
  visible = np.asarray(visible, bool)
  cell = 2.0 / min(grid)
  moved = np.where(visible, np.clip(np.linalg.norm(tracks - tracks[:1], axis=-1) / cell, 0.0, 1.0), 1.0)
  at_start = np.broadcast_to(tracks[:1], tracks.shape)
  seen = np.broadcast_to(visible[:1], visible.shape)
  total, weight, _ = ref_splat(moved[..., None], at_start, seen, grid, beta, top_k)
  return np.clip(total[..., 0], 0.0, 1.0), np.clip(weight[0], 0.0, 1.0)


@pytest.mark.parametrize("impl", motion.IMPLS)
def test_vacated_field_matches_reference(impl):
  rng = np.random.default_rng(11)
  tracks, visible = random_tracks(rng, extent=0.8)
  tracks[:, 3] = tracks[:1, 3]  # one track that never moves vacates nothing
  v, footprint = warp.vacated_field(tracks, visible, GRID, beta=8.0, top_k=2, impl=impl)
  ref_v, ref_f = ref_vacated(tracks, visible, GRID, 8.0, 2)
  assert v.shape == (K, *GRID) and footprint.shape == GRID
  np.testing.assert_allclose(np.asarray(v), ref_v, atol=1e-5)
  np.testing.assert_allclose(np.asarray(footprint), ref_f, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(v)[0], 0.0)  # nothing has moved at frame 0
  assert ref_v[1:].max() > 0.5


def test_fill_background_keeps_kept_pixels_and_fills_a_hole_from_its_side():
  height, width = 16, 24
  left, right, robot = np.array([0.8, -0.2, 0.1]), np.array([-0.6, 0.5, -0.9]), np.array([0.0, 0.9, 0.9])
  frame = np.where(np.arange(width)[None, :, None] < width // 2, left, right) * np.ones((height, 1, 1))
  frame[6:10, 4:8] = robot  # something in front of the left half's background
  frame = frame.astype(np.float32)
  fill = jax.jit(warp.fill_background)
  keep = np.ones((height, width), np.float32)
  np.testing.assert_allclose(np.asarray(fill(frame, keep)), frame, atol=1e-6)
  keep[6:10, 4:8] = 0.0
  out = np.asarray(fill(frame, keep))
  np.testing.assert_allclose(out[keep > 0], frame[keep > 0], atol=1e-6)
  hole = out[6:10, 4:8].reshape(-1, 3)
  # The hole is filled from the background around it: nearer the left colour than the right one, and no
  # trace of what was in front of it.
  assert np.linalg.norm(hole - left, axis=-1).max() < 0.25 * np.linalg.norm(left - right)
  assert np.linalg.norm(hole - robot, axis=-1).min() > 0.5 * np.linalg.norm(left - robot)


def _block_scene():
  """A uniform background with a square patch and tracks on the patch that move it 4 px right at frame 1
  and 8 px at frame 2 (normalised units: 2 / 12 per 12 px)."""
  height, width = FRAME
  background, patch = np.array([0.5, -0.5, 0.2]), np.array([-0.8, 0.7, 0.9])
  frame = np.broadcast_to(background, (height, width, 3)).copy()
  frame[4:8, 2:6] = patch
  pixels = 0.5 * min(height, width)
  ys, xs = np.meshgrid(np.arange(4.5, 8.0), np.arange(2.5, 6.0), indexing="ij")
  start = np.stack([(xs.ravel() - width / 2) / pixels, (ys.ravel() - height / 2) / pixels], -1)  # 16 tracks
  tracks = np.stack([start + np.array([4.0 * k / pixels, 0.0]) for k in range(K)]).astype(np.float32)
  return frame.astype(np.float32), background, patch, tracks, np.ones(tracks.shape[:2], bool)


BETA_BLOCK = 20.0  # the patch's tracks 1 px apart cover its cells (weight ~1), and reach ~1 cell beyond it


def test_pixel_warp_prior_erase_takes_the_patch_out_of_where_it_was():
  frame, background, patch, tracks, visible = _block_scene()
  latent = CODEC.encode(jnp.asarray(frame)[None, None])[:, 0]
  x, v = jnp.asarray(tracks)[None], jnp.asarray(visible)[None]
  prior = {erase: jax.jit(lambda z, t, m, erase=erase: warp.pixel_warp_prior(CODEC, z, t, m, beta=BETA_BLOCK,
                                                                            erase=erase)) for erase in (False, True)}
  plain = _decode_prior(np.asarray(prior[False](latent, x, v)), latent)[0]
  erased = _decode_prior(np.asarray(prior[True](latent, x, v)), latent)[0]
  last = 1 + 4 * (K - 1) - 1  # a video frame of the last latent frame: the patch moved 8 px, to columns 10-13
  left_behind = lambda video: np.linalg.norm(video[last, 4:8, 2:6] - background, axis=-1).mean()  # noqa: E731
  # Without erase the vacated place keeps much of the patch; with it, it is nearer the background.
  assert left_behind(plain) > 0.5 * np.linalg.norm(patch - background)
  assert left_behind(erased) < 0.1 * left_behind(plain)
  # Where the patch arrived, erase changes nothing; far from the patch, neither prior changes the frame.
  np.testing.assert_allclose(erased[last, 4:8, 10:14], plain[last, 4:8, 10:14], atol=1e-4)
  np.testing.assert_allclose(erased[:, 11:, :], np.broadcast_to(frame[11:, :], erased[:, 11:].shape), atol=1e-4)
  # Still tracks vacate nothing: the erase prior of a still flow is zero too.
  still = jnp.broadcast_to(x[:, :1], x.shape)
  np.testing.assert_allclose(np.asarray(prior[True](latent, still, v)), 0.0, atol=1e-5)


# --- validation: models/world.py and train/config.py ---------------------------------------------------------

BACKBONE = configs.DiTConfig(in_channels=CODEC.channels, out_channels=CODEC.channels, dim=32, ffn_dim=64,
                             num_heads=4, num_layers=2, text_dim=16, text_len=8, dtype="float32", attention="xla")


def _world(**kw):
  base = dict(latent_channels=CODEC.channels, lora_spec=None, target="change", prediction="sample")
  return world.WorldModel(BACKBONE, **{**base, **kw})


def test_world_model_validates_pixel_warp():
  model = _world(prior="pixel_warp", warp_codec=CODEC)  # valid
  assert model.warp_codec == CODEC
  with pytest.raises(ValueError, match="warp_codec"):
    _world(prior="pixel_warp")  # no codec
  with pytest.raises(ValueError, match="warp_codec"):
    _world(prior="none", warp_codec=CODEC)
  with pytest.raises(ValueError, match="warp_codec"):
    _world(prior="warp", warp_codec=CODEC)
  for target, prediction in (("latents", "sample"), ("change", "velocity"), ("latents", "velocity")):
    with pytest.raises(ValueError, match="target='change' and prediction='sample'"):
      _world(prior="pixel_warp", warp_codec=CODEC, target=target, prediction=prediction)
  assert _world(prior="pixel_warp", warp_codec=CODEC, warp_erase=True).warp_erase
  for prior in ("none", "warp"):
    with pytest.raises(ValueError, match="warp_erase: expected prior 'pixel_warp'"):
      _world(prior=prior, warp_erase=True)


def test_make_world_model_pixel_warp_needs_a_weight_free_codec():
  from hydra0_jax.train import config  # noqa: PLC0415

  demo = importlib.import_module("configs.demo")  # the repository's configs/demo.py, a valid tiny setup
  c = demo.get_config().unlock()
  c.model.prior = "warp"  # the latent warp needs no codec
  with pytest.raises(ValueError, match="set model.warp_erase = False"):
    config.make_world_model(c)  # the demo's erase belongs to the pixel warp
  c.model.warp_erase = False
  assert config.make_world_model(c).warp_codec is None
  c.model.prior = "pixel_warp"
  model = config.make_world_model(c)
  assert model.warp_codec == config.make_codec(c) and model.prior == "pixel_warp"  # the training codec
  assert isinstance(model.warp_codec, codec_lib.DCTCodec)
  c.model.codec = "pixel_shuffle"
  assert isinstance(config.make_world_model(c).warp_codec, codec_lib.PixelShuffleCodec)
  c.model.codec = "wan2.1-vae"
  with pytest.raises(ValueError, match="model.codec"):
    config.make_world_model(c)


def test_world_conditions_pass_warp_erase_to_the_prior():
  # model.warp_erase reaches the prior the step adds the network's output to (world.conditions), config to model.
  from hydra0_jax.train import config  # noqa: PLC0415

  c = importlib.import_module("configs.demo").get_config().unlock()
  for erase in (False, True):
    c.model.warp_erase = erase
    assert config.make_world_model(c).warp_erase is erase
  frame, _, _, tracks, visible = _block_scene()
  x0 = CODEC.encode(jnp.asarray(np.broadcast_to(frame, (4 * (K - 1) + 1, *frame.shape)))[None])  # [1, K, h, w, C]
  batch = dict(latent_tracks=jnp.asarray(tracks)[None], latent_visible=jnp.asarray(visible)[None])
  priors = {}
  for erase in (False, True):
    model = _world(prior="pixel_warp", warp_codec=CODEC, warp_erase=erase, beta=BETA_BLOCK)
    priors[erase] = np.asarray(jax.jit(lambda z, b, model=model: world.conditions(model, z, b)["prior"])(x0, batch))
    expected = jax.jit(lambda z, t, m, erase=erase: warp.pixel_warp_prior(CODEC, z, t, m, beta=BETA_BLOCK, top_k=2,
                                                                         erase=erase))(
        x0[:, 0], batch["latent_tracks"], batch["latent_visible"])
    np.testing.assert_allclose(priors[erase], np.asarray(expected), atol=1e-6)
  assert np.abs(priors[True] - priors[False]).max() > 0.1
