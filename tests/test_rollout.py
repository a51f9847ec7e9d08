"""The jitted bidirectional rollout (hydra0_jax/rollout.py) on the trained tiny run of tests/test_generate.py:
frame 0 reproduces the first frame exactly (lossless codec), a fresh model (Wan's zero-initialised head:
zero velocity) leaves the start noise untouched (checked against an independent numpy decode), the key
alone decides the noise, a second call does not retrace, and bad inputs are errors."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_generate import trained_run  # noqa: F401 (the shared fixture: one trained run per session)

from hydra0_jax import rollout as rollout_lib
from hydra0_jax.data import windows
from hydra0_jax.flow import warp as warp_lib
from hydra0_jax.flow.motion import pool_to_latent
from hydra0_jax.flow.tracks import to_normalized
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import configs, world
from hydra0_jax.train import inference

SETTINGS = rollout_lib.SampleSettings(num_steps=3)
_MODEL = world.WorldModel(configs.DiTConfig(in_channels=8, out_channels=8, dim=32, ffn_dim=64, num_heads=4,
                                            num_layers=1, text_dim=16, text_len=8), latent_channels=8, lora_spec=None)


@pytest.fixture(scope="module")
def setup(trained_run):  # noqa: F811
  """(loaded run on one device, one window's rollout inputs, the jitted rollout, its trace counter)."""
  loaded = inference.load_run(trained_run["workdir"], devices=1)
  record = windows.read_index(trained_run["root"])[0]
  spec = inference.EpisodeSpec(trained_run["root"], record["episode_id"], record["camera"], record["window_index"])
  batch, _ = inference.episode_batch(loaded, spec)
  inputs = dict(first_frame=batch["video"][:, 0], tracks_px=batch["tracks"], visible=batch["visible"],
                context=loaded.job.text_encoder.encode([str(c) for c in batch["caption"]]))
  traces = []
  with pytest.MonkeyPatch.context() as patch:
    original = rollout_lib.sample_latents

    def counted(*args, **kwargs):
      traces.append(1)  # sample_latents runs in Python only while the rollout is traced
      return original(*args, **kwargs)

    patch.setattr(rollout_lib, "sample_latents", counted)
    fn = rollout_lib.make_rollout(loaded.job.model, loaded.job.codec, SETTINGS)
    fn(loaded.params, key=jax.random.key(0), **inputs).block_until_ready()  # traced here, under the patch
  return loaded, inputs, fn, traces


def _decode_numpy(latents: np.ndarray, s: int) -> np.ndarray:
  """PixelShuffleCodec.decode from its documented channel order, in float64 loops:
  latent[b, k, i, j, ((f s + p) s + q) 3 + c] = video[b, 4k - 3 + f, i s + p, j s + q, c] for k >= 1."""
  b, k, h, w, _ = latents.shape
  video = np.zeros((b, 1 + 4 * (k - 1), h * s, w * s, 3))
  for kk in range(1, k):
    for f in range(4):
      for p in range(s):
        for q in range(s):
          channels = ((f * s + p) * s + q) * 3 + np.arange(3)
          video[:, 4 * kk - 3 + f, p::s, q::s] = latents[:, kk][..., channels]
  return video


def test_frame_zero_is_the_first_frame_exactly(setup):
  _, inputs, fn, _ = setup
  loaded = setup[0]
  video = np.asarray(fn(loaded.params, key=jax.random.key(1), **inputs))
  assert video.shape == (1, 17, 64, 64, 3) and video.dtype == np.float32
  np.testing.assert_array_equal(np.asarray(rollout_lib.to_uint8(video[:, 0])), inputs["first_frame"])
  assert not np.allclose(video[:, 1:], video[:, :1], atol=0.05)  # the later frames are generated


def test_a_zero_velocity_model_returns_the_start_noise(setup):
  loaded, inputs, fn, _ = setup
  fresh = world.init_params(loaded.job.model, jax.random.key(5))  # Wan's zero head and adapter: v = 0
  key = jax.random.key(7)
  video = np.asarray(fn(fresh, key=key, **inputs), np.float64)
  first = np.asarray(loaded.job.codec.encode(inputs["first_frame"][:, None].astype(np.float32) / 127.5 - 1.0))
  # The rollout draws its start noise as jax.random.normal(key, [B, K, h, w, C]); the sampler must keep it.
  noise = np.asarray(jax.random.normal(key, (1, 5) + first.shape[2:]), np.float64)
  expected = np.clip(_decode_numpy(noise, loaded.job.codec.spatial_stride), -1.0, 1.0)
  np.testing.assert_allclose(video[:, 1:], expected[:, 1:], atol=2e-5)
  np.testing.assert_array_equal(np.asarray(rollout_lib.to_uint8(video[:, 0])), inputs["first_frame"])


def test_a_fresh_change_predicting_model_holds_the_first_frame_still(setup):
  # ("sample", "change"): the zero head predicts zero change, so every step moves the latents towards the
  # first latent frame and the decoded video is the first frame held still, for any start noise.
  loaded, inputs, _, _ = setup
  model = dataclasses.replace(loaded.job.model, target="change", prediction="sample")
  fresh = world.init_params(model, jax.random.key(5))
  fn = rollout_lib.make_rollout(model, loaded.job.codec, dataclasses.replace(SETTINGS, grid="wan_exact"))
  video = np.asarray(fn(fresh, key=jax.random.key(8), **inputs), np.float64)
  first = inputs["first_frame"].astype(np.float64) / 127.5 - 1.0
  np.testing.assert_allclose(video, np.broadcast_to(first[:, None], video.shape), atol=1e-5)


def test_a_fresh_warp_prior_model_samples_the_flow_warped_first_frame(setup):
  # prior "warp": the zero head predicts no change beyond the flow's own, so the sampled latents are
  # Z_0 + (M_k - g_k Z_0) - (M_0 - g_0 Z_0) (the first latent frame's features carried along the tracks,
  # relative to their frame-0 splat), computed here from the splat directly; frame 0 stays the first frame.
  loaded, inputs, _, _ = setup
  model = dataclasses.replace(loaded.job.model, target="change", prediction="sample", prior="warp")
  fresh = world.init_params(model, jax.random.key(5))
  settings = dataclasses.replace(SETTINGS, grid="wan_exact")
  first = np.asarray(loaded.job.codec.encode(inputs["first_frame"][:, None].astype(np.float32) / 127.5 - 1.0))[:, 0]
  cond = rollout_lib.latent_condition(model, first, inputs["tracks_px"], inputs["visible"], width=64, height=64,
                                      num_frames=5)
  latents = np.asarray(rollout_lib.sample_latents(model, settings, fresh, first, cond, inputs["context"],
                                                  jax.random.key(8), num_frames=5), np.float64)
  m, g = (np.asarray(x, np.float64) for x in cond["motion"])
  z0 = first.astype(np.float64)[:, None]
  replaced = m - g[..., None] * z0
  warped = z0 + replaced - replaced[:, :1]
  np.testing.assert_allclose(latents[:, 1:], warped[:, 1:], atol=1e-4)
  np.testing.assert_allclose(latents[:, 0], first, atol=1e-6)
  assert np.abs(warped[:, 1:] - first[:, None]).max() > 0.1  # the flow moves something in this window


def test_a_fresh_pixel_warp_model_samples_the_encoded_pixel_warp(setup):
  # prior "pixel_warp": the sampled latents of a fresh model are Z_0 + encode(warped frames) - Z_0, the warp
  # taken from flow.warp's own pieces on the rollout's pooled tracks (tests/flow/test_warp.py checks those
  # against numpy); it runs end to end through rollout.latent_condition and the sampler.
  loaded, inputs, _, _ = setup
  codec = loaded.job.codec
  model = dataclasses.replace(loaded.job.model, target="change", prediction="sample", prior="pixel_warp",
                              warp_codec=codec)
  fresh = world.init_params(model, jax.random.key(5))
  settings = dataclasses.replace(SETTINGS, grid="wan_exact")
  first = np.asarray(codec.encode(inputs["first_frame"][:, None].astype(np.float32) / 127.5 - 1.0))[:, 0]
  cond = rollout_lib.latent_condition(model, first, inputs["tracks_px"], inputs["visible"], width=64, height=64,
                                      num_frames=5)
  latents = np.asarray(rollout_lib.sample_latents(model, settings, fresh, first, cond, inputs["context"],
                                                  jax.random.key(8), num_frames=5), np.float64)
  tracks = to_normalized(jnp.asarray(inputs["tracks_px"], jnp.float32), 64, 64)
  pooled = jax.vmap(lambda x, v: pool_to_latent(x, v, model.temporal_stride))(tracks, jnp.asarray(inputs["visible"]))
  prior = warp_lib.pixel_warp_prior(codec, first, *pooled, beta=model.beta, top_k=model.top_k)
  np.testing.assert_allclose(latents, first[:, None] + np.asarray(prior, np.float64), atol=1e-4)
  assert np.abs(np.asarray(prior)[:, 1:]).max() > 0.1  # the flow moves something in this window


def test_change_decode_adds_the_decoded_change_to_the_observed_first_frame():
  # A lossy linear codec (DCT): decode(change) + first frame = decode(latents) + first - decode(encode(first)),
  # and latents that do not change decode to the observed first frame exactly (not its truncation).
  codec = codec_lib.DCTCodec(spatial_stride=4, channels=8)
  rng = np.random.default_rng(0)
  video = rng.uniform(-1, 1, (2, 9, 8, 12, 3)).astype(np.float32)
  latents = np.asarray(codec.encode(video), np.float64)
  model = dataclasses.replace(_MODEL, target="change")
  first_latent = latents[:, 0]
  out = np.asarray(rollout_lib.decode(model, codec, latents, video[:, 0], first_latent), np.float64)
  f0 = np.asarray(codec.decode(np.broadcast_to(first_latent[:, None], latents.shape)), np.float64)
  expected = np.asarray(codec.decode(latents), np.float64) + video[:, :1].astype(np.float64) - f0
  np.testing.assert_allclose(out, expected, atol=1e-5)
  still = np.asarray(rollout_lib.decode(model, codec, np.broadcast_to(first_latent[:, None], latents.shape),
                                        video[:, 0], first_latent))
  np.testing.assert_allclose(still, np.broadcast_to(video[:, :1], still.shape), atol=1e-6)
  # The Wan-style default decodes the latents themselves.
  np.testing.assert_allclose(np.asarray(rollout_lib.decode(_MODEL, codec, latents, video[:, 0], first_latent)),
                             np.asarray(codec.decode(latents)), atol=1e-6)


def _upsample_linear(x, axis, size):
  """numpy float64 linear upsampling along one axis, half-pixel centres, edge samples clamped."""
  x = np.moveaxis(np.asarray(x, np.float64), axis, 0)
  n = x.shape[0]
  out = np.zeros((size,) + x.shape[1:])
  for p in range(size):
    c = min(max((p + 0.5) * n / size - 0.5, 0.0), n - 1.0)
    i0 = int(np.floor(c))
    f = c - i0
    out[p] = (1.0 - f) * x[i0] + f * x[min(i0 + 1, n - 1)]
  return np.moveaxis(out, 0, axis)


def test_change_decode_keeps_the_first_frames_detail_only_where_nothing_changed():
  # model.still_detail_tau: the observed first frame's detail (what the lossy codec drops of it) is kept with
  # weight 1 - min(RMS change / tau, 1) per latent cell; reference in numpy float64 from the docstring.
  codec = codec_lib.DCTCodec(spatial_stride=4, channels=8)
  rng = np.random.default_rng(1)
  video = rng.uniform(-1, 1, (2, 9, 8, 12, 3)).astype(np.float32)
  first_latent = np.asarray(codec.encode(video[:, :1]), np.float64)[:, 0]  # [2, 2, 3, 8]
  latents = np.repeat(first_latent[:, None], 3, axis=1)
  latents[:, 2, 0, 1] += 3.0  # a cell that changes a lot at latent frame 2 (RMS 3 > tau)
  latents[:, 1, 1, 2] += 0.1  # one that changes a little at latent frame 1 (RMS 0.1 < tau)
  tau = 0.5
  model = dataclasses.replace(_MODEL, target="change", still_detail_tau=tau)
  out = np.asarray(rollout_lib.decode(model, codec, latents, video[:, 0], first_latent), np.float64)
  base = np.asarray(codec.decode(latents), np.float64)
  detail = video[:, 0].astype(np.float64) - np.asarray(codec.decode(first_latent[:, None]), np.float64)[:, 0]
  weight = np.clip(np.sqrt(np.mean((latents - first_latent[:, None]) ** 2, axis=-1)) / tau, 0.0, 1.0)
  per_frame = weight[:, [0] + [1 + (t - 1) // codec.temporal_stride for t in range(1, 9)]]  # [2, 9, 2, 3]
  moving = _upsample_linear(_upsample_linear(per_frame, 2, 8), 3, 12)
  expected = base + (1.0 - moving[..., None]) * detail[:, None]
  np.testing.assert_allclose(out, expected, atol=1e-5)
  # tau 0 (the default) keeps the detail everywhere; the changed cell is where the two differ.
  everywhere = np.asarray(rollout_lib.decode(dataclasses.replace(model, still_detail_tau=0.0), codec, latents,
                                             video[:, 0], first_latent), np.float64)
  assert np.abs(everywhere - out)[:, 5:, :4, 4:8].max() > 0.05
  np.testing.assert_allclose(everywhere[:, :5], out[:, :5], atol=0.1 / tau * np.abs(detail).max() + 1e-6)
  still = np.asarray(rollout_lib.decode(model, codec, np.repeat(first_latent[:, None], 3, axis=1), video[:, 0],
                                        first_latent))
  np.testing.assert_allclose(still, np.broadcast_to(video[:, :1], still.shape), atol=1e-5)
  with pytest.raises(ValueError, match="still_detail_tau: expected a value >= 0"):
    dataclasses.replace(model, still_detail_tau=-0.5)


def test_the_key_decides_the_video_and_a_second_call_does_not_retrace(setup):
  loaded, inputs, fn, traces = setup
  assert len(traces) == 1
  a = np.asarray(fn(loaded.params, key=jax.random.key(3), **inputs))
  b = np.asarray(fn(loaded.params, key=jax.random.key(3), **inputs))
  c = np.asarray(fn(loaded.params, key=jax.random.key(4), **inputs))
  np.testing.assert_array_equal(a, b)
  assert np.abs(a[:, 1:] - c[:, 1:]).mean() > 0.05
  np.testing.assert_array_equal(a[:, 0], c[:, 0])
  # New values of every input (same shapes) reuse the compiled rollout.
  other = dict(inputs, first_frame=inputs["first_frame"][:, ::-1].copy(), tracks_px=inputs["tracks_px"] + 1.0)
  fn(loaded.params, key=jax.random.key(5), **other).block_until_ready()
  assert len(traces) == 1


def test_native_action_needs_actions_and_bad_shapes_are_errors(setup):
  loaded, inputs, _, _ = setup
  codec = loaded.job.codec
  backbone = loaded.job.model.backbone
  native = world.WorldModel(backbone, condition="native_action", latent_channels=codec.channels, lora_spec=None)
  with pytest.raises(ValueError, match=r"actions: the native_action condition needs per-frame actions"):
    rollout_lib.rollout(native, codec, SETTINGS, None, key=jax.random.key(0), **inputs)
  model = loaded.job.model
  call = lambda **changes: rollout_lib.rollout(model, codec, SETTINGS, loaded.params,  # noqa: E731
                                                key=jax.random.key(0), **{**inputs, **changes})
  with pytest.raises(ValueError, match=r"first_frame: expected \[B, H, W, 3\], got \(64, 64, 3\)"):
    call(first_frame=inputs["first_frame"][0])
  with pytest.raises(ValueError, match=r"tracks_px: expected \[B, T, N, 2\] with T = 1 \+ 4 \(K - 1\), got \(1, 16,"):
    call(tracks_px=inputs["tracks_px"][:, :16], visible=inputs["visible"][:, :16])
  with pytest.raises(ValueError, match=r"SampleSettings.sampler: expected one of \('unipc', 'euler', 'renoise'\), got 'ddim'"):
    dataclasses.replace(SETTINGS, sampler="ddim")
  with pytest.raises(ValueError, match=r"SampleSettings.num_steps: expected an integer >= 1, got 0"):
    dataclasses.replace(SETTINGS, num_steps=0)
