"""Fréchet distance between Gaussian fits of two feature sets: the distance behind FID (Heusel et al. 2017,
"GANs Trained by a Two Time-Scale Update Rule Converge to a Local Nash Equilibrium") and FVD (Unterthiner
et al. 2018, "Towards Accurate Generative Models of Video: A New Metric & Challenges"); paper §4 "Metrics",
architecture.md §1.9. The feature extractors live in `fid.py` (Inception-v3 pool3) and `fvd.py` (I3D logits).

    d^2 = ||mu1 - mu2||^2 + tr(S1 + S2 - 2 (S1 S2)^{1/2})

Numerics (everything on the host, in float64, whatever the features' dtype):
- Statistics stream: `FeatureStats` keeps the count, the sum and the sum of outer products of the features
  minus a fixed shift (the first batch's mean), so an evaluation never holds all of its features and the
  covariance does not lose digits to cancellation when the mean is large against the spread. The covariance
  is the unbiased one (divisor n - 1), as `np.cov` and the reference FID / FVD code use.
- tr((S1 S2)^{1/2}) is computed in the symmetric form tr((R S2 R)^{1/2}) with R = S1^{1/2}: S1 S2 and
  R S2 R = R (R S2) have the same eigenvalues, and R S2 R is symmetric positive semi-definite, so both square
  roots come from `eigh` (real eigenvalues, orthogonal eigenvectors; round-off negatives clipped to 0).
  This stays exact for singular covariances (fewer samples than dimensions), where `scipy.linalg.sqrtm` of
  the non-symmetric S1 S2 returns complex round-off and needs an offset (pytorch-fid adds 1e-6 I).
- With fewer samples than dimensions on both sides (tests, small validation sets), accumulators keep their
  samples and the distance uses the same quantity in sample space: with S = A^T A, tr((S1 S2)^{1/2}) is the
  nuclear norm of A1 A2^T, an N1 x N2 matrix (2048-d eigendecompositions take ~10 s on 2 CPU cores).
- At least 2 samples are needed for a covariance (an error names the statistic); fewer samples than
  dimensions + 1 give a rank-deficient covariance and a biased distance, so `FewSamplesWarning` says so.
  Published numbers use thousands (FID: 50,000 generated images; FVD: 2,048 clips, see fvd.py).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np

# Tolerance for "positive semi-definite": eigenvalues below -PSD_RTOL * largest |eigenvalue| are an error,
# those between are float64 round-off and clipped to 0.
PSD_RTOL = 1e-8


class FewSamplesWarning(UserWarning):
  """Fewer samples than feature dimensions + 1: the covariance is rank-deficient and the distance biased."""


class Gaussian(NamedTuple):
  """A Gaussian fit of a feature set (float64)."""

  mean: np.ndarray  # [D]
  cov: np.ndarray  # [D, D] unbiased (divisor count - 1)
  count: int


class FeatureStats:
  """Streaming Gaussian statistics of [N, D] feature batches: count, shifted sum and sum of outer products.

  `name` names the statistic in errors ("FVD real clips", ...). Add batches with `update`, combine
  accumulators of the same features with `merge`, read the fit with `gaussian()`. While count <= D (a
  rank-deficient covariance, at most D x D numbers, the size of the outer-product sum) the shifted samples
  are kept too, so that `frechet_distance_stats` can use the exact sample-space form of the distance.
  """

  def __init__(self, name: str = "features", dim: int | None = None):
    self.name = name
    self.dim = dim
    self.count = 0
    self._shift: np.ndarray | None = None  # [D] float64, the first batch's mean
    self._sum: np.ndarray | None = None  # [D] sum of (x - shift)
    self._outer: np.ndarray | None = None  # [D, D] sum of (x - shift)(x - shift)^T
    self._rows: list[np.ndarray] | None = []  # batches of x - shift while count <= D, else None

  def update(self, features) -> FeatureStats:
    """Adds a batch `features[N, D]` (any float or int dtype; accumulated in float64). Returns self."""
    x = np.asarray(features)
    if x.ndim != 2:
      raise ValueError(f"{self.name}: expected features [N, D], got shape {x.shape}")
    if self.dim is not None and x.shape[1] != self.dim:
      raise ValueError(f"{self.name}: expected feature dimension {self.dim}, got shape {x.shape}")
    x = x.astype(np.float64)
    if not np.all(np.isfinite(x)):
      raise ValueError(f"{self.name}: expected finite features, got {int(np.sum(~np.isfinite(x)))} "
                       f"non-finite values in a batch of shape {x.shape}")
    if x.shape[0] == 0:
      return self
    if self._shift is None:
      self.dim = x.shape[1]
      self._shift = x.mean(axis=0)
      self._sum = np.zeros(self.dim)
      self._outer = np.zeros((self.dim, self.dim))
    centred = x - self._shift
    self._sum += centred.sum(axis=0)
    self._outer += centred.T @ centred
    self.count += x.shape[0]
    self._keep_rows([centred])
    return self

  def _keep_rows(self, batches: list[np.ndarray] | None) -> None:
    if self._rows is not None and batches is not None and self.count <= self.dim:
      self._rows.extend(batches)
    else:
      self._rows = None

  def merge(self, other: FeatureStats) -> FeatureStats:
    """Adds the samples counted by `other` (same feature dimension). Returns self."""
    if other.count == 0:
      return self
    if self.dim is not None and other.dim != self.dim:
      raise ValueError(f"{other.name}: expected feature dimension {self.dim} (of {self.name}), got {other.dim}")
    if self._shift is None:
      self.dim, self.count = other.dim, other.count
      self._shift, self._sum, self._outer = other._shift.copy(), other._sum.copy(), other._outer.copy()
      self._rows = None if other._rows is None else [r.copy() for r in other._rows]
      return self
    # Re-express other's sums around our shift: x - a = (x - b) + (b - a).
    delta = other._shift - self._shift
    self._sum += other._sum + other.count * delta
    self._outer += (other._outer + np.outer(other._sum, delta) + np.outer(delta, other._sum)
                    + other.count * np.outer(delta, delta))
    self.count += other.count
    self._keep_rows(None if other._rows is None else [r + delta for r in other._rows])
    return self

  def _check_count(self) -> None:
    if self.count < 2:
      raise ValueError(f"{self.name}: expected at least 2 samples for a covariance, got {self.count}")
    if self.count <= self.dim:
      warnings.warn(f"{self.name}: {self.count} samples for {self.dim}-d features give a rank-deficient "
                    f"covariance (needs more than {self.dim}); the Fréchet distance is biased, published "
                    f"numbers use thousands of samples", FewSamplesWarning, stacklevel=3)

  def gaussian(self) -> Gaussian:
    """Mean and unbiased covariance in float64; needs count >= 2 (warns when count <= dim)."""
    self._check_count()
    mean_centred = self._sum / self.count
    cov = (self._outer - self.count * np.outer(mean_centred, mean_centred)) / (self.count - 1)
    cov = 0.5 * (cov + cov.T)
    return Gaussian(mean=self._shift + mean_centred, cov=cov, count=self.count)

  def samples(self) -> tuple[np.ndarray, np.ndarray] | None:
    """(mean [D], A [N, D]) with S = A^T A the covariance (A = (x - mean) / sqrt(N - 1)), while the samples
    are kept (count <= D); None after."""
    if self._rows is None:
      return None
    self._check_count()
    mean_centred = self._sum / self.count
    a = (np.concatenate(self._rows) - mean_centred) / np.sqrt(self.count - 1)
    return self._shift + mean_centred, a


def gaussian_stats(features, name: str = "features") -> Gaussian:
  """Mean and unbiased covariance (float64) of `features[N, D]` in one batch."""
  return FeatureStats(name).update(features).gaussian()


def _check_symmetric(name: str, matrix) -> np.ndarray:
  m = np.asarray(matrix, dtype=np.float64)
  if m.ndim != 2 or m.shape[0] != m.shape[1]:
    raise ValueError(f"{name}: expected a square matrix [D, D], got shape {m.shape}")
  if not np.all(np.isfinite(m)):
    raise ValueError(f"{name}: expected finite values, got {int(np.sum(~np.isfinite(m)))} non-finite")
  scale = max(float(np.max(np.abs(m), initial=0.0)), np.finfo(np.float64).tiny)
  asym = float(np.max(np.abs(m - m.T), initial=0.0))
  if asym > 1e-6 * scale:  # float32 round-off passes, a non-symmetric matrix does not
    raise ValueError(f"{name}: expected a symmetric matrix, got max |M - M^T| = {asym:.3g} "
                     f"(max |M| = {scale:.3g})")
  return 0.5 * (m + m.T)


def _psd_eigh(name: str, m: np.ndarray, *, vectors: bool = True):
  """Eigenvalues (and eigenvectors if `vectors`) of a symmetric PSD matrix, round-off negatives clipped to 0."""
  w, v = np.linalg.eigh(m) if vectors else (np.linalg.eigvalsh(m), None)
  top = max(float(np.max(np.abs(w), initial=0.0)), np.finfo(np.float64).tiny)
  if w.size and w[0] < -PSD_RTOL * top:
    raise ValueError(f"{name}: expected a positive semi-definite matrix, got eigenvalue {w[0]:.6g} "
                     f"(largest |eigenvalue| {top:.6g}, tolerance -{PSD_RTOL:g} of it)")
  return np.clip(w, 0.0, None), v


def sqrtm_psd(matrix, name: str = "matrix") -> np.ndarray:
  """The symmetric PSD square root R of a symmetric PSD matrix M (R @ R = M), float64, via `eigh`."""
  w, v = _psd_eigh(name, _check_symmetric(name, matrix))
  return (v * np.sqrt(w)) @ v.T


def trace_sqrt_product(cov1, cov2) -> float:
  """tr((S1 S2)^{1/2}) of two PSD covariances, through the symmetric form tr((R S2 R)^{1/2}), R = S1^{1/2}."""
  s1 = _check_symmetric("cov1", cov1)
  s2 = _check_symmetric("cov2", cov2)
  if s1.shape != s2.shape:
    raise ValueError(f"cov2: expected the shape of cov1 {s1.shape}, got {s2.shape}")
  _psd_eigh("cov2", s2, vectors=False)  # R S2 R alone would hide a non-PSD S2 in S1's null space
  w1, v1 = _psd_eigh("cov1", s1)
  root1 = (v1 * np.sqrt(w1)) @ v1.T
  inner = root1 @ s2 @ root1
  w, _ = _psd_eigh("S1^{1/2} S2 S1^{1/2}", 0.5 * (inner + inner.T), vectors=False)
  return float(np.sum(np.sqrt(w)))


def frechet_distance(mean1, cov1, mean2, cov2) -> float:
  """||mu1 - mu2||^2 + tr(S1) + tr(S2) - 2 tr((S1 S2)^{1/2}) in float64 (>= 0; round-off below 0 is 0)."""
  mu1 = np.asarray(mean1, dtype=np.float64)
  mu2 = np.asarray(mean2, dtype=np.float64)
  if mu1.ndim != 1:
    raise ValueError(f"mean1: expected a vector [D], got shape {mu1.shape}")
  if mu2.shape != mu1.shape:
    raise ValueError(f"mean2: expected the shape of mean1 {mu1.shape}, got {mu2.shape}")
  s1, s2 = np.asarray(cov1), np.asarray(cov2)
  if s1.shape != (mu1.size, mu1.size):
    raise ValueError(f"cov1: expected shape {(mu1.size, mu1.size)} for {mu1.size}-d means, got {s1.shape}")
  diff = mu1 - mu2
  covmean_trace = trace_sqrt_product(s1, s2)
  value = float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * covmean_trace)
  return max(value, 0.0)


def frechet_distance_samples(mean1, a1, mean2, a2) -> float:
  """The Fréchet distance of covariances S1 = A1^T A1, S2 = A2^T A2 given as factors a1[N1, D], a2[N2, D].

  tr((S1 S2)^{1/2}) is the nuclear norm of A1 A2^T (the non-zero eigenvalues of A1^T A1 A2^T A2 are those of
  (A1 A2^T)(A1 A2^T)^T), so the distance costs O(N1 N2 D) instead of D x D eigendecompositions, exactly.
  """
  diff = np.asarray(mean1, np.float64) - np.asarray(mean2, np.float64)
  nuclear = float(np.sum(np.linalg.svd(a1 @ a2.T, compute_uv=False)))
  value = float(diff @ diff + np.sum(a1 * a1) + np.sum(a2 * a2) - 2.0 * nuclear)
  return max(value, 0.0)


def frechet_distance_stats(stats1: Gaussian | FeatureStats, stats2: Gaussian | FeatureStats) -> float:
  """The Fréchet distance of two Gaussian fits, or of two accumulators: from their kept samples when both
  still have them (fewer samples than dimensions: the exact sample-space form), else from their fits."""
  if isinstance(stats1, FeatureStats) and isinstance(stats2, FeatureStats):
    if stats1.dim != stats2.dim and stats1.count and stats2.count:
      raise ValueError(f"{stats2.name}: expected feature dimension {stats1.dim} (of {stats1.name}), got {stats2.dim}")
    samples1, samples2 = stats1.samples(), stats2.samples()
    if samples1 is not None and samples2 is not None:
      return frechet_distance_samples(*samples1, *samples2)
  g1 = stats1.gaussian() if isinstance(stats1, FeatureStats) else stats1
  g2 = stats2.gaussian() if isinstance(stats2, FeatureStats) else stats2
  return frechet_distance(g1.mean, g1.cov, g2.mean, g2.cov)


def frechet_distance_features(features1, features2, names: tuple[str, str] = ("features1", "features2")) -> float:
  """The Fréchet distance between Gaussian fits of `features1[N1, D]` and `features2[N2, D]`."""
  return frechet_distance_stats(FeatureStats(names[0]).update(features1), FeatureStats(names[1]).update(features2))
