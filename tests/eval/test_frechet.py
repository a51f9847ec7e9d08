"""Tests for hydra0_jax.eval.frechet: the Fréchet distance against a scipy float64 reference (the
`scipy.linalg.sqrtm(S1 @ S2)` form of the FID / FVD reference code, imaginary part checked), closed forms,
the PSD square root, streaming statistics against `np.cov`, and the errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg

from hydra0_jax.eval import frechet


def ref_frechet(mu1, s1, mu2, s2) -> float:
  """||mu1 - mu2||^2 + tr(S1 + S2 - 2 sqrtm(S1 S2)), float64, with the imaginary part checked."""
  covmean = scipy.linalg.sqrtm(s1 @ s2)
  assert np.max(np.abs(np.imag(covmean))) < 1e-6 * max(1.0, np.max(np.abs(covmean))), "scipy sqrtm went complex"
  diff = mu1 - mu2
  return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(np.real(covmean)))


def random_cov(rng, dim, *, rank=None, spread=1.0):
  """A PSD matrix of the given rank with eigenvalues spread over `spread` decades."""
  rank = dim if rank is None else rank
  q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
  w = np.zeros(dim)
  w[:rank] = 10.0 ** rng.uniform(-spread, 0.0, size=rank)
  return (q * w) @ q.T


@pytest.mark.parametrize("case", ["well_conditioned", "ill_conditioned", "from_few_samples"])
def test_matches_scipy_reference(case):
  rng = np.random.default_rng({"well_conditioned": 0, "ill_conditioned": 1, "from_few_samples": 2}[case])
  dim = 24
  mu1, mu2 = rng.normal(size=dim), rng.normal(size=dim) * 0.5
  if case == "well_conditioned":
    s1, s2 = random_cov(rng, dim), random_cov(rng, dim)
  elif case == "ill_conditioned":  # eigenvalues over 9 decades: near-singular, still invertible
    s1, s2 = random_cov(rng, dim, spread=9.0), random_cov(rng, dim, spread=9.0)
  else:  # covariances of 40 samples of 24-d features: full rank but near-singular directions
    x = rng.normal(size=(40, dim)) @ rng.normal(size=(dim, dim))
    y = rng.normal(size=(40, dim)) @ rng.normal(size=(dim, dim)) + 1.0
    (mu1, s1), (mu2, s2) = (x.mean(0), np.cov(x, rowvar=False)), (y.mean(0), np.cov(y, rowvar=False))
  got = frechet.frechet_distance(mu1, s1, mu2, s2)
  want = ref_frechet(mu1, s1, mu2, s2)
  np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_rank_deficient_covariances_stay_real_and_match_reference():
  # Fewer samples than dimensions: singular covariances (ranks 9 and 11 of 32), where sqrtm(S1 S2) of the
  # non-symmetric product is the fragile case (its zero eigenvalues come out as +-1e-16 round-off, whose
  # square roots add ~1e-8 each to either trace: hence rtol 1e-6 rather than 1e-9).
  rng = np.random.default_rng(3)
  x, y = rng.normal(size=(10, 32)), rng.normal(size=(12, 32)) + 0.3
  s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
  got = frechet.frechet_distance(x.mean(0), s1, y.mean(0), s2)
  assert np.isfinite(got) and got > 0
  np.testing.assert_allclose(got, ref_frechet(x.mean(0), s1, y.mean(0), s2), rtol=1e-6)
  # The symmetric form's identity: tr((S1 S2)^{1/2}) = sum of sqrt of the eigenvalues of S1 S2.
  eig = np.clip(np.real(np.linalg.eigvals(s1 @ s2)), 0, None)
  np.testing.assert_allclose(frechet.trace_sqrt_product(s1, s2), np.sum(np.sqrt(eig)), rtol=1e-6)


def test_sample_space_form_equals_covariance_form():
  # Fewer samples than dimensions on both sides: accumulators keep their samples and the distance is the
  # nuclear norm of the N1 x N2 cross matrix; it must equal the D x D covariance form and scipy's.
  rng = np.random.default_rng(9)
  x = rng.normal(size=(10, 64)) @ rng.normal(size=(64, 64)) * 0.2 + 3.0
  y = rng.normal(size=(14, 64)) + 2.5
  sx = frechet.FeatureStats("x").update(x[:4]).update(x[4:])
  sy = frechet.FeatureStats("y").update(y[:9]).merge(frechet.FeatureStats("y2").update(y[9:]))
  with pytest.warns(frechet.FewSamplesWarning):
    mean_x, a_x = sx.samples()
    got = frechet.frechet_distance_stats(sx, sy)
    gx, gy = sx.gaussian(), sy.gaussian()
  np.testing.assert_allclose(a_x.T @ a_x, np.cov(x, rowvar=False), atol=1e-12)
  np.testing.assert_allclose(mean_x, x.mean(0), rtol=1e-14)
  # rtol 1e-7: the covariance form's ~50 zero eigenvalues come out as round-off whose square roots add up.
  np.testing.assert_allclose(got, frechet.frechet_distance(gx.mean, gx.cov, gy.mean, gy.cov), rtol=1e-7)
  np.testing.assert_allclose(got, ref_frechet(x.mean(0), np.cov(x, rowvar=False), y.mean(0), np.cov(y, rowvar=False)),
                             rtol=1e-6)
  # Past D samples the rows are dropped (the covariance form takes over), also through merge.
  big = frechet.FeatureStats("big").update(rng.normal(size=(60, 64)))
  with pytest.warns(frechet.FewSamplesWarning, match="big: 60 samples for 64-d features"):
    assert big.samples() is not None
  assert big.merge(frechet.FeatureStats("more").update(rng.normal(size=(5, 64)))).samples() is None
  assert big.update(rng.normal(size=(1, 64))).samples() is None


def test_closed_forms():
  rng = np.random.default_rng(4)
  # Commuting (diagonal) covariances: d^2 = ||mu1 - mu2||^2 + sum (sqrt(a) - sqrt(b))^2.
  a, b = rng.uniform(0.1, 2.0, 8), rng.uniform(0.1, 2.0, 8)
  mu1, mu2 = rng.normal(size=8), rng.normal(size=8)
  want = np.sum((mu1 - mu2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
  np.testing.assert_allclose(frechet.frechet_distance(mu1, np.diag(a), mu2, np.diag(b)), want, rtol=1e-12)
  # Identical statistics give 0 (round-off clipped), and the distance is symmetric.
  s = random_cov(rng, 8, spread=4.0)
  assert frechet.frechet_distance(mu1, s, mu1, s) == pytest.approx(0.0, abs=1e-10)
  t = random_cov(rng, 8)
  np.testing.assert_allclose(frechet.frechet_distance(mu1, s, mu2, t), frechet.frechet_distance(mu2, t, mu1, s),
                             rtol=1e-10)


@pytest.mark.parametrize("rank", [16, 5, 0])
def test_sqrtm_psd_squares_to_input(rank):
  rng = np.random.default_rng(5 + rank)
  m = random_cov(rng, 16, rank=rank, spread=6.0)
  root = frechet.sqrtm_psd(m)
  np.testing.assert_allclose(root, root.T, atol=1e-14)
  np.testing.assert_allclose(root @ root, m, atol=1e-12 * max(1.0, np.abs(m).max()))
  assert np.linalg.eigvalsh(root).min() > -1e-10
  if rank == 16:  # the unique PSD root: scipy's agrees
    np.testing.assert_allclose(root, np.real(scipy.linalg.sqrtm(m)), atol=1e-8)


def test_streaming_equals_batch_and_np_cov():
  rng = np.random.default_rng(6)
  # A large common offset: the naive sum-of-squares formula would lose most digits of the covariance.
  x = rng.normal(size=(257, 12)) @ rng.normal(size=(12, 12)) + 1e6
  stream = frechet.FeatureStats("stream")
  for start, stop in [(0, 1), (1, 40), (40, 41), (41, 200), (200, 257)]:
    stream.update(x[start:stop].astype(np.float64))
  stream.update(np.zeros((0, 12)))  # an empty batch is a no-op
  batch = frechet.gaussian_stats(x)
  g = stream.gaussian()
  assert g.count == batch.count == 257
  np.testing.assert_allclose(g.mean, x.mean(0), rtol=1e-15)
  np.testing.assert_allclose(g.cov, np.cov(x - 1e6, rowvar=False), rtol=1e-9, atol=1e-9)
  np.testing.assert_allclose(g.cov, batch.cov, rtol=1e-9, atol=1e-9)
  # merge: two accumulators with different shifts give the one-pass statistics.
  left, right = frechet.FeatureStats("left").update(x[:100]), frechet.FeatureStats("right").update(x[100:] + 0.0)
  merged = left.merge(right).gaussian()
  np.testing.assert_allclose(merged.mean, g.mean, rtol=1e-15)
  np.testing.assert_allclose(merged.cov, g.cov, rtol=1e-9, atol=1e-9)
  fresh = frechet.FeatureStats("fresh").merge(frechet.FeatureStats("r2").update(x)).gaussian()
  np.testing.assert_allclose(fresh.cov, g.cov, rtol=1e-12, atol=1e-12)
  # Distance from accumulators equals distance from features.
  y = rng.normal(size=(300, 12)) + 1e6
  np.testing.assert_allclose(frechet.frechet_distance_stats(stream, frechet.FeatureStats("y").update(y)),
                             frechet.frechet_distance_features(x, y), rtol=1e-10)


def test_float32_features_accumulate_in_float64():
  rng = np.random.default_rng(7)
  x = rng.normal(size=(500, 6)).astype(np.float32)
  g = frechet.gaussian_stats(x)
  assert g.mean.dtype == g.cov.dtype == np.float64
  np.testing.assert_allclose(g.cov, np.cov(x.astype(np.float64), rowvar=False), rtol=1e-12, atol=1e-14)


def test_errors_name_the_statistic():
  with pytest.raises(ValueError, match=r"FVD real clips: expected at least 2 samples for a covariance, got 1"):
    frechet.FeatureStats("FVD real clips").update(np.ones((1, 4))).gaussian()
  with pytest.raises(ValueError, match=r"empty: expected at least 2 samples.*got 0"):
    frechet.FeatureStats("empty").gaussian()
  stats = frechet.FeatureStats("fake", dim=4)
  with pytest.raises(ValueError, match=r"fake: expected feature dimension 4, got shape \(3, 5\)"):
    stats.update(np.ones((3, 5)))
  with pytest.raises(ValueError, match=r"fake: expected features \[N, D\], got shape \(3,\)"):
    stats.update(np.ones(3))
  with pytest.raises(ValueError, match=r"fake: expected finite features, got 1 non-finite"):
    stats.update(np.array([[0.0, 1.0, np.nan, 2.0]]))
  with pytest.raises(ValueError, match=r"mean2: expected the shape of mean1 \(3,\), got \(4,\)"):
    frechet.frechet_distance(np.zeros(3), np.eye(3), np.zeros(4), np.eye(4))
  with pytest.raises(ValueError, match=r"cov1: expected a positive semi-definite matrix, got eigenvalue -1"):
    frechet.frechet_distance(np.zeros(2), np.diag([1.0, -1.0]), np.zeros(2), np.eye(2))
  with pytest.raises(ValueError, match=r"cov2: expected a positive semi-definite matrix"):
    frechet.frechet_distance(np.zeros(2), np.diag([1.0, 0.0]), np.zeros(2), np.diag([-1.0, 1.0]))
  with pytest.raises(ValueError, match=r"cov1: expected a symmetric matrix"):
    frechet.frechet_distance(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros(2), np.eye(2))
  with pytest.raises(ValueError, match=r"cov1: expected shape \(2, 2\) for 2-d means, got \(3, 3\)"):
    frechet.frechet_distance(np.zeros(2), np.eye(3), np.zeros(2), np.eye(3))


def test_few_samples_warn_rank_deficient():
  rng = np.random.default_rng(8)
  with pytest.warns(frechet.FewSamplesWarning, match=r"small: 5 samples for 8-d features"):
    frechet.FeatureStats("small").update(rng.normal(size=(5, 8))).gaussian()
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    frechet.FeatureStats("enough").update(rng.normal(size=(9, 8))).gaussian()
