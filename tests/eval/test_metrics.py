"""Tests for hydra0_jax.eval.metrics: PSNR and SSIM against float64 numpy / scipy references written
here from the formulas (Wang et al. 2004 with scikit-image's Gaussian window and valid-region crop),
and track EPE against an explicit loop over point-frames; jit / vmap, properties and bad inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from hydra0_jax.eval import metrics

# --- float64 references -----------------------------------------------------------------------------


def ref_psnr(a, b, data_range):
  """Per-frame 10 log10(R^2 / MSE) over [..., T, H, W, C], float64."""
  diff = np.asarray(a, np.float64) - np.asarray(b, np.float64)
  mse = np.mean(diff * diff, axis=(-3, -2, -1))
  with np.errstate(divide="ignore"):
    return 10.0 * np.log10(data_range ** 2 / mse)


def ref_ssim_image(x, y, data_range):
  """One [H, W, C] image pair: per-channel Gaussian SSIM (sigma 1.5, 11x11 via truncate 3.5, population
  covariances), the map cropped by the 5-pixel filter radius, averaged, then averaged over channels."""
  c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
  blur = lambda z: gaussian_filter(z, sigma=1.5, truncate=3.5)  # noqa: E731
  values = []
  for ch in range(x.shape[-1]):
    u, v = np.asarray(x[..., ch], np.float64), np.asarray(y[..., ch], np.float64)
    mu_u, mu_v = blur(u), blur(v)
    var_u = blur(u * u) - mu_u ** 2
    var_v = blur(v * v) - mu_v ** 2
    cov = blur(u * v) - mu_u * mu_v
    s = ((2 * mu_u * mu_v + c1) * (2 * cov + c2)) / ((mu_u ** 2 + mu_v ** 2 + c1) * (var_u + var_v + c2))
    values.append(s[5:-5, 5:-5].mean())
  return float(np.mean(values))


def ref_ssim(a, b, data_range):
  """[..., T, H, W, C] -> per-frame SSIM [..., T]."""
  a, b = np.asarray(a), np.asarray(b)
  lead = a.shape[:-3]
  flat_a, flat_b = a.reshape((-1,) + a.shape[-3:]), b.reshape((-1,) + b.shape[-3:])
  return np.array([ref_ssim_image(x, y, data_range) for x, y in zip(flat_a, flat_b)]).reshape(lead)


def _noisy_pair(rng, shape, noise, lo=-1.0, hi=1.0):
  a = rng.uniform(lo, hi, shape)
  # Smooth structure plus noise, so SSIM is neither ~0 nor ~1.
  a = np.clip(gaussian_filter(a, sigma=(0,) * (len(shape) - 3) + (1.0, 1.0, 0)) * 2.5, lo, hi)
  b = np.clip(a + rng.normal(0, noise * (hi - lo), shape), lo, hi)
  return a, b


# --- PSNR -------------------------------------------------------------------------------------------


def test_psnr_matches_reference_float_and_uint8():
  rng = np.random.default_rng(0)
  a, b = _noisy_pair(rng, (2, 3, 20, 24, 3), 0.05)
  got = metrics.psnr(a.astype(np.float32), b.astype(np.float32))  # data_range 2 for [-1, 1]
  want = ref_psnr(a.astype(np.float32), b.astype(np.float32), 2.0)
  assert got.per_frame.shape == (2, 3) and got.mean.shape == (2,)
  np.testing.assert_allclose(np.asarray(got.per_frame), want, rtol=1e-5)
  np.testing.assert_allclose(np.asarray(got.mean), want.mean(-1), rtol=1e-5)
  u, v = (np.rint((x + 1) * 127.5).astype(np.uint8) for x in (a, b))
  got8 = metrics.psnr(u, v, data_range=255)
  np.testing.assert_allclose(np.asarray(got8.per_frame), ref_psnr(u, v, 255.0), rtol=1e-5)


def test_psnr_identical_frames_capped_or_inf():
  rng = np.random.default_rng(1)
  a = rng.uniform(-1, 1, (3, 16, 16, 3)).astype(np.float32)
  b = a.copy()
  b[1] += 0.1  # only frame 1 differs
  capped = metrics.psnr(a, b)
  per = np.asarray(capped.per_frame)
  assert per[0] == per[2] == metrics.DEFAULT_MAX_DB
  np.testing.assert_allclose(per[1], 20 * np.log10(2.0 / 0.1), rtol=1e-4)
  assert np.isfinite(np.asarray(capped.mean))
  raw = np.asarray(metrics.psnr(a, b, max_db=None).per_frame)
  assert np.isinf(raw[0]) and raw[0] > 0 and np.isfinite(raw[1])
  assert float(metrics.psnr(a, a, max_db=40.0).mean) == 40.0


# --- SSIM -------------------------------------------------------------------------------------------


def test_gaussian_taps_are_scipys_11x11_window():
  taps = metrics.gaussian_taps()
  assert taps.shape == (11,)
  delta = np.zeros((31, 31))
  delta[15, 15] = 1.0
  kernel = gaussian_filter(delta, sigma=1.5, truncate=3.5)  # the impulse response is the window
  np.testing.assert_allclose(np.outer(taps, taps), kernel[10:21, 10:21], atol=1e-15)
  assert kernel.sum() == pytest.approx(1.0) and kernel[9].max() == 0.0  # nothing outside 11x11


@pytest.mark.parametrize("noise", [0.02, 0.15])
def test_ssim_matches_reference_raw_values(noise):
  rng = np.random.default_rng(2)
  a, b = _noisy_pair(rng, (2, 2, 23, 30, 3), noise, lo=0.0, hi=1.0)
  got = metrics.ssim(a.astype(np.float32), b.astype(np.float32), data_range=1.0, low=0.0)
  want = ref_ssim(a.astype(np.float32), b.astype(np.float32), 1.0)
  assert got.per_frame.shape == (2, 2)
  np.testing.assert_allclose(np.asarray(got.per_frame), want, atol=2e-6)
  np.testing.assert_allclose(np.asarray(got.mean), want.mean(-1), atol=2e-6)
  assert 0.05 < want.min() and want.max() < 0.99  # a non-trivial regime


def test_ssim_uint8_and_minus_one_one_conventions_agree():
  rng = np.random.default_rng(3)
  a, b = _noisy_pair(rng, (3, 19, 27, 3), 0.08)
  u, v = (np.rint((x + 1) * 127.5).astype(np.uint8) for x in (a, b))
  got8 = metrics.ssim(u, v, data_range=255)
  np.testing.assert_allclose(np.asarray(got8.per_frame), ref_ssim(u, v, 255.0), atol=2e-6)
  # The [-1, 1] video of exactly these frames: black is -1, so it scores like the uint8 frames.
  fu, fv = (x.astype(np.float32) / 127.5 - 1.0 for x in (u, v))
  got = metrics.ssim(fu, fv)
  np.testing.assert_allclose(np.asarray(got.per_frame), np.asarray(got8.per_frame), atol=2e-6)
  # ... which differs from SSIM on the raw [-1, 1] values (the luminance term is not shift-invariant).
  raw = ref_ssim(fu, fv, 2.0)
  assert np.abs(raw - np.asarray(got.per_frame)).max() > 1e-3


def test_ssim_identity_bounds_jit_vmap():
  rng = np.random.default_rng(4)
  a, b = _noisy_pair(rng, (2, 3, 16, 18, 3), 0.1)
  a, b = a.astype(np.float32), b.astype(np.float32)
  same = metrics.ssim(a, a)
  np.testing.assert_allclose(np.asarray(same.per_frame), 1.0, atol=1e-6)
  eager = metrics.ssim(a, b)
  jitted = jax.jit(lambda x, y: metrics.ssim(x, y))(a, b)
  mapped = jax.vmap(lambda x, y: metrics.ssim(x, y))(jnp.asarray(a), jnp.asarray(b))
  for other in (jitted, mapped):
    np.testing.assert_allclose(np.asarray(other.per_frame), np.asarray(eager.per_frame), atol=1e-6)
  assert np.all(np.asarray(eager.per_frame) < 1.0) and np.all(np.asarray(eager.per_frame) > -1.0)
  # More noise, lower SSIM and PSNR (same structure, one draw scaled).
  noise = rng.normal(0, 0.05, a.shape).astype(np.float32)
  scores = [float(metrics.ssim(a, np.clip(a + k * noise, -1, 1)).mean.mean()) for k in (1, 2, 4)]
  assert scores[0] > scores[1] > scores[2]
  psnr_jit = jax.jit(lambda x, y: metrics.psnr(x, y))(a, b)
  np.testing.assert_allclose(np.asarray(psnr_jit.mean), np.asarray(metrics.psnr(a, b).mean), rtol=1e-6)


def test_psnr_ssim_bad_inputs():
  a = np.zeros((2, 16, 16, 3), np.float32)
  u = np.zeros((2, 16, 16, 3), np.uint8)
  with pytest.raises(ValueError, match=r"b: expected the shape of a \(2, 16, 16, 3\), got \(2, 16, 15, 3\)"):
    metrics.psnr(a, a[:, :, :15])
  with pytest.raises(ValueError, match="b: expected the dtype of a float32, got uint8"):
    metrics.ssim(a, u)
  with pytest.raises(ValueError, match=r"a: expected videos \[\.\.\., T, H, W, C\], got shape \(16, 16, 3\)"):
    metrics.psnr(a[0], a[0])
  with pytest.raises(ValueError, match="data_range: expected 255 for uint8 videos, got 2.0"):
    metrics.psnr(u, u)
  with pytest.raises(ValueError, match="data_range: expected a positive finite Python number, got -1"):
    metrics.psnr(a, a, data_range=-1)
  with pytest.raises(ValueError, match="max_db: expected a positive finite"):
    metrics.psnr(a, a, max_db=0.0)
  with pytest.raises(ValueError, match="expected frames of at least 11x11 pixels .* got 10x16"):
    metrics.ssim(a[:, :10], a[:, :10])
  with pytest.raises(ValueError, match="low: expected the value of black for float videos of data_range 1.0"):
    metrics.ssim(a, a, data_range=1.0)
  with pytest.raises(ValueError, match="a: expected dtype uint8 or floating, got int32"):
    metrics.psnr(a.astype(np.int32), a.astype(np.int32))


# --- EPE --------------------------------------------------------------------------------------------


def ref_epe(pred, gt, visible, category, ids, from_frame, width, height, end_effector=None):
  """Explicit loop: mean distance over reference-visible point-frames t >= from_frame in the pool (ids are
  categories, or 3: an embodiment track flagged in end_effector)."""
  distances, points = [], set()
  for t in range(from_frame, gt.shape[0]):
    for n in range(gt.shape[1]):
      gripper = end_effector is not None and bool(end_effector[n]) and int(category[n]) == 1
      if visible[t, n] and (int(category[n]) in ids or (3 in ids and gripper)):
        distances.append(float(np.hypot(*(np.float64(pred[t, n]) - np.float64(gt[t, n])))))
        points.add(n)
  mean = np.mean(distances) if distances else np.nan
  return mean, mean * 480.0 / min(width, height), len(distances), len(points)


def _random_tracks(rng, t=7, n=40, width=96, height=64):
  gt = rng.uniform(0, [width, height], (t, n, 2)).astype(np.float32)
  pred = (gt + rng.normal(0, 3.0, gt.shape)).astype(np.float32)
  visible = rng.random((t, n)) > 0.3
  category = rng.integers(-1, 3, n).astype(np.int8)
  return pred, gt, visible, category


@pytest.mark.parametrize("from_frame", [0, 1, 3])
def test_track_epe_matches_loop(from_frame):
  rng = np.random.default_rng(5)
  pred, gt, visible, category = _random_tracks(rng)
  # Flags also on some non-embodiment tracks: the gripper pool must still hold embodiment tracks only.
  end_effector = rng.random(category.shape) > 0.5
  pools = {"robot": 1, "object": (2,), "all": (0, 1, 2), "gripper": (3,), "gripper_or_object": (3, 2)}
  got = metrics.track_epe(pred, gt, visible, category, width=96, height=64, categories=pools,
                          end_effector=end_effector, from_frame=from_frame)
  assert set(got) == set(pools)
  for name, ids in (("robot", (1,)), ("object", (2,)), ("all", (0, 1, 2)), ("gripper", (3,)),
                    ("gripper_or_object", (3, 2))):
    mean, mean480, count, points = ref_epe(pred, gt, visible, category, ids, from_frame, 96, 64, end_effector)
    assert count > 0
    np.testing.assert_allclose(float(got[name].epe), mean, rtol=1e-5)
    np.testing.assert_allclose(float(got[name].epe_480p), mean480, rtol=1e-5)
    assert int(got[name].count) == count and int(got[name].points) == points
  assert 0 < int(got["gripper"].points) < int(got["robot"].points)  # a strict subset of the robot's tracks


def test_track_epe_batched_default_pools_empty_and_jit():
  rng = np.random.default_rng(6)
  samples = [_random_tracks(rng) for _ in range(3)]
  pred, gt, visible, category = (np.stack(x) for x in zip(*samples))
  category[1] = np.where(category[1] == 2, 0, category[1])  # sample 1 has no object tracks
  end_effector = rng.random(category.shape) > 0.4
  end_effector[2] = False  # sample 2 has no gripper track
  # Without flags (data written before them): robot and object only.
  assert set(metrics.track_epe(pred, gt, visible, category, width=96, height=64)) == {"robot", "object"}
  got = metrics.track_epe(pred, gt, visible, category, width=96, height=64, end_effector=end_effector)
  assert list(got) == ["gripper", "robot", "object"]
  assert got["object"].epe.shape == (3,)
  fn = lambda *x: metrics.track_epe(*x[:4], width=96, height=64, end_effector=x[4])  # noqa: E731
  mapped = jax.vmap(fn)(pred, gt, visible, category, end_effector)
  jitted = jax.jit(fn)(pred, gt, visible, category, end_effector)
  for b in range(3):
    for name, ids in (("gripper", (3,)), ("robot", (1,)), ("object", (2,))):
      mean, _, count, points = ref_epe(pred[b], gt[b], visible[b], category[b], ids, 1, 96, 64, end_effector[b])
      for result in (got, mapped, jitted):
        assert int(result[name].count[b]) == count and int(result[name].points[b]) == points
        np.testing.assert_allclose(float(result[name].epe[b]), mean, rtol=1e-5)  # NaN == NaN here
  assert int(got["object"].count[1]) == 0 and np.isnan(float(got["object"].epe[1]))
  assert int(got["gripper"].count[2]) == 0 and np.isnan(float(got["gripper"].epe[2]))
  # Perfect predictions: zero error wherever something is counted.
  perfect = metrics.track_epe(gt, gt, visible, category, width=96, height=64)
  assert float(perfect["robot"].epe.max()) == 0.0


def test_track_epe_bad_inputs():
  rng = np.random.default_rng(7)
  pred, gt, visible, category = _random_tracks(rng)
  kw = dict(width=96, height=64)
  with pytest.raises(ValueError, match=r"pred: expected the shape of gt \(7, 40, 2\), got \(7, 39, 2\)"):
    metrics.track_epe(pred[:, :39], gt, visible, category, **kw)
  with pytest.raises(ValueError, match=r"visible: expected bool of shape \(7, 40\), got float32"):
    metrics.track_epe(pred, gt, visible.astype(np.float32), category, **kw)
  with pytest.raises(ValueError, match=r"category: expected integers of shape \(40,\)"):
    metrics.track_epe(pred, gt, visible, category[:5], **kw)
  with pytest.raises(ValueError, match=r"from_frame: expected an int in \[0, 6\] \(T = 7\), got 7"):
    metrics.track_epe(pred, gt, visible, category, from_frame=7, **kw)
  with pytest.raises(ValueError, match="height: expected a positive int"):
    metrics.track_epe(pred, gt, visible, category, width=96, height=0)
  with pytest.raises(ValueError, match=r"categories\['gripper'\]: expected category ids in .* got \(4,\)"):
    metrics.track_epe(pred, gt, visible, category, categories={"gripper": 4}, end_effector=visible[0], **kw)
  with pytest.raises(ValueError, match=r"end_effector: expected per-track end-effector flags .* pools \['hand'\] "
                     r"\(id 3, end effector\), got None"):
    metrics.track_epe(pred, gt, visible, category, categories={"hand": 3, "object": 2}, **kw)
  with pytest.raises(ValueError, match=r"end_effector: expected bool of shape \(40,\) \(one flag per track\), "
                     r"got int8 \(40,\)"):
    metrics.track_epe(pred, gt, visible, category, end_effector=category, **kw)
  with pytest.raises(ValueError, match="categories: expected a non-empty mapping"):
    metrics.track_epe(pred, gt, visible, category, categories={}, **kw)
  with pytest.raises(ValueError, match="track_epe: gt: expected a floating dtype, got int32"):
    metrics.track_epe(pred, gt.astype(np.int32), visible, category, **kw)
