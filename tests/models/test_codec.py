"""Tests for hydra0_jax.models.codec (architecture.md §3 "Latent time").

The reference layout is built here with explicit numpy loops from the documented channel order: latent 0
holds frame 0 (four copies), latent k >= 1 holds frames 4k-3 .. 4k, channel ((f s + p) s + q) 3 + c.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.models import codec


def ref_encode(video, s, g=4):
  b, t, height, width, _ = video.shape
  k_total = 1 + (t - 1) // g
  out = np.zeros((b, k_total, height // s, width // s, g * 3 * s * s), video.dtype)
  for k in range(k_total):
    frames = [0] * g if k == 0 else list(range(g * k - (g - 1), g * k + 1))
    for f, frame in enumerate(frames):
      for i in range(height // s):
        for j in range(width // s):
          for p in range(s):
            for q in range(s):
              for c in range(3):
                out[:, k, i, j, ((f * s + p) * s + q) * 3 + c] = video[:, frame, i * s + p, j * s + q, c]
  return out


@pytest.mark.parametrize("s,t,size", [(1, 1, (2, 3)), (2, 5, (4, 6)), (2, 9, (4, 2)), (4, 13, (8, 4))])
def test_layout_and_exact_round_trip(s, t, size):
  rng = np.random.default_rng(s * 100 + t)
  video = rng.uniform(-1, 1, size=(2, t) + size + (3,)).astype(np.float32)
  c = codec.PixelShuffleCodec(spatial_stride=s)
  assert isinstance(c, codec.Codec)
  assert c.channels == 4 * 3 * s * s and c.temporal_stride == 4 and c.spatial_stride == s
  latents = jax.jit(c.encode)(video)
  expected_shape = (2, codec.num_latent_frames(t), size[0] // s, size[1] // s, c.channels)
  assert latents.shape == expected_shape == c.latent_shape(video.shape)
  assert latents.dtype == jnp.float32
  np.testing.assert_array_equal(np.asarray(latents), ref_encode(video, s))
  decoded = jax.jit(c.decode)(latents)
  assert decoded.shape == video.shape and decoded.dtype == video.dtype
  np.testing.assert_array_equal(np.asarray(decoded), video)  # lossless, bit for bit


def test_temporal_grouping_follows_design():
  """Latent k >= 1 <- frames 4k-3 .. 4k; latent 0 <- frame 0 alone (tagging each frame by its index)."""
  t = 13
  video = np.broadcast_to(np.arange(t, dtype=np.float32)[None, :, None, None, None], (1, t, 2, 2, 3))
  latents = np.asarray(codec.PixelShuffleCodec(spatial_stride=2).encode(video))
  per_latent = latents.reshape(1, 4, 1, 1, 4, 2, 2, 3)  # (f, p, q, c) split of the channels
  frames_of = per_latent[0, :, 0, 0, :, 0, 0, 0]  # [K, 4]: the frame index each slot holds
  np.testing.assert_array_equal(frames_of[0], [0, 0, 0, 0])
  for k in range(1, 4):
    np.testing.assert_array_equal(frames_of[k], np.arange(4 * k - 3, 4 * k + 1))
  assert codec.num_video_frames(4) == 13 and codec.num_latent_frames(13) == 4


def test_decode_of_disagreeing_frame0_copies_is_their_mean():
  c = codec.PixelShuffleCodec(spatial_stride=1)
  latents = np.random.default_rng(0).normal(size=(1, 2, 2, 2, c.channels)).astype(np.float32)
  video = np.asarray(c.decode(latents))
  copies = latents[0, 0].reshape(2, 2, 4, 3)
  np.testing.assert_allclose(video[0, 0], copies.mean(axis=2), rtol=1e-6)
  np.testing.assert_array_equal(video[0, 1:5], latents[0, 1].reshape(2, 2, 4, 3).transpose(2, 0, 1, 3))


def test_bf16_and_errors():
  c = codec.PixelShuffleCodec(spatial_stride=2)
  video = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (1, 5, 4, 4, 3)), jnp.bfloat16)
  np.testing.assert_array_equal(np.asarray(c.decode(c.encode(video)), np.float32), np.asarray(video, np.float32))
  with pytest.raises(ValueError, match="num_frames"):
    c.encode(jnp.zeros((1, 4, 4, 4, 3)))
  with pytest.raises(ValueError, match="multiples"):
    c.encode(jnp.zeros((1, 5, 5, 4, 3)))
  with pytest.raises(ValueError, match=r"\[B, T, H, W, 3\]"):
    c.encode(jnp.zeros((5, 4, 4, 3)))
  with pytest.raises(ValueError, match="latents"):
    c.decode(jnp.zeros((1, 2, 2, 2, 7)))
  with pytest.raises(ValueError, match="spatial_stride"):
    codec.PixelShuffleCodec(spatial_stride=0)


def test_dct_codec_matches_scipy_and_is_the_least_squares_projection():
  from scipy.fft import dctn  # noqa: PLC0415 (an independent DCT-II)

  rng = np.random.default_rng(7)
  s, c_keep = 4, 24
  video = rng.uniform(-1, 1, size=(1, 9, 8, 12, 3)).astype(np.float32)
  full = codec.DCTCodec(spatial_stride=s, channels=4 * 3 * s * s)
  assert isinstance(full, codec.Codec) and full.channels == 192
  basis, weight = full.basis()
  np.testing.assert_allclose(basis.T @ basis, np.eye(192), atol=2e-6)
  np.testing.assert_allclose(np.asarray(full.decode(full.encode(video))), video, atol=2e-5)  # lossless when full
  # Latent (k=1, cell (1, 2)) from scipy: frames 1..4, rows 4..7, cols 8..11, opponent colours.
  block = video[0, 1:5, 4:8, 8:12].astype(np.float64)  # [4, s, s, 3]
  opponent = block @ (np.array([[1, 1, 1], [1, 0, -1], [1, -2, 1]]) / np.sqrt([3.0, 2.0, 6.0])[:, None]).T
  coefficients = np.stack([dctn(opponent[..., i], norm="ortho") for i in range(3)], -1)  # [ft, fy, fx, cc]
  latent = np.asarray(full.encode(video))[0, 1, 1, 2] / weight
  assert np.isclose(latent[0], coefficients[0, 0, 0, 0], atol=1e-4)  # channel 0: DC of the luminance
  np.testing.assert_allclose(np.sort(np.abs(latent)), np.sort(np.abs(coefficients.ravel())), atol=1e-4)
  # Truncated: decode(encode(x)) is the orthogonal projection onto the kept basis (float64 reference).
  lossy = codec.DCTCodec(spatial_stride=s, channels=c_keep)
  kept, _ = lossy.basis()
  blocks = np.asarray(codec.PixelShuffleCodec(s).encode(video), np.float64)
  projected = blocks @ kept.astype(np.float64) @ kept.T.astype(np.float64)
  expected = np.asarray(codec.PixelShuffleCodec(s).decode(projected.astype(np.float32)))
  np.testing.assert_allclose(np.asarray(lossy.decode(lossy.encode(video))), expected, atol=2e-5)
  assert np.asarray(lossy.encode(video)).shape == (1, 3, 2, 3, c_keep)
  with pytest.raises(ValueError, match="channels"):
    codec.DCTCodec(spatial_stride=2, channels=49)
