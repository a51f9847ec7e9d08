"""The I2V pristine condition through the codec (models/codec.py `pristine`) against diffusers'
`WanImageToVideoPipeline.prepare_latents` (PyTorch, float32, CPU): the tiny random Wan2.1 VAE of test_vae.py
encodes [image, zero frames], normalised by its latents_mean / std, and the 4-channel mask of the first frame
repeated 4 times; the linear codecs' cheap path equals encoding the zero frames; the train step and the
rollout put the codec's pristine latent into the condition.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax import rollout as rollout_lib
from hydra0_jax.models import codec as codec_lib
from hydra0_jax.models import conditioning, configs, vae, world
from hydra0_jax.train import step as step_lib

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
from test_vae import tiny_diffusers_vae  # noqa: E402
from hydra0_jax.convert.wan_vae import load_pretrained_vae  # noqa: E402

FAST_COMPILE = {"xla_backend_optimization_level": 0}
B, K, SIZE = 2, 3, 32  # 9 frames of 32 x 32: 3 latent frames of 4 x 4 cells


@pytest.fixture(scope="module")
def wan(tmp_path_factory):
  """(diffusers VAE, our codec of its save_pretrained directory, images [B, H, W, 3] in [-1, 1])."""
  model = tiny_diffusers_vae("wan2.1", seed=5)
  path = tmp_path_factory.mktemp("wan21")
  model.save_pretrained(path)
  codec = vae.WanVAECodec(*load_pretrained_vae(path))
  images = np.random.default_rng(0).uniform(-1, 1, (B, SIZE, SIZE, 3)).astype(np.float32)
  return model, codec, images


def diffusers_condition(model, image) -> np.ndarray:
  """diffusers' I2V condition `[mask 4 | latent 16]` of one image `[H, W, 3]`, channels-last `[K, h, w, 20]`."""
  pipe = diffusers.WanImageToVideoPipeline(tokenizer=None, text_encoder=None, vae=model, transformer=None,
                                           scheduler=diffusers.FlowMatchEulerDiscreteScheduler())
  frames = 1 + pipe.vae_scale_factor_temporal * (K - 1)
  tensor = torch.from_numpy(np.ascontiguousarray(np.moveaxis(image, -1, 0)))[None]
  with torch.no_grad():
    _, condition = pipe.prepare_latents(tensor, 1, 16, SIZE, SIZE, frames, torch.float32, torch.device("cpu"),
                                        torch.Generator().manual_seed(0))
  return np.moveaxis(condition[0].numpy(), 0, -1)


def rel_err(ours, ref) -> float:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  return float(np.abs(ours - ref).max() / np.abs(ref).max())


def test_vae_pristine_condition_matches_diffusers_i2v_pipeline(wan):
  model, codec, images = wan
  pristine = jax.jit(lambda c, x: codec_lib.pristine(c, x, K), compiler_options=FAST_COMPILE)(codec, images)
  ours = np.asarray(conditioning.i2v_pristine_condition(pristine))
  ref = np.stack([diffusers_condition(model, image) for image in images])
  assert ours.shape == ref.shape == (B, K, 4, 4, 20)
  np.testing.assert_array_equal(ours[..., :4], ref[..., :4])  # the mask: 1 on latent frame 0, 0 after it
  err = rel_err(ours[..., 4:], ref[..., 4:])
  print(f"pristine latent vs diffusers prepare_latents: max rel err {err:.2e}")
  assert err < 1e-4
  # Not the linear codecs' "first latent, then zeros": the later latents of the zero frames are far from zero.
  later = np.abs(ref[:, 1:, ..., 4:]).mean()
  assert later > 0.3 * np.abs(ref[:, :1, ..., 4:]).mean()
  # Latent 0 is the image's own encoding (the causal VAE): what the motion splat reads.
  np.testing.assert_allclose(np.asarray(pristine[:, 0]), np.asarray(codec.encode(images[:, None])[:, 0]),
                             rtol=1e-4, atol=1e-4 * np.abs(ref).max())


@pytest.mark.parametrize("codec", [codec_lib.PixelShuffleCodec(spatial_stride=4), codec_lib.DCTCodec(spatial_stride=4)])
def test_linear_codec_pristine_equals_encoding_the_zero_frames(codec):
  images = np.random.default_rng(1).uniform(-1, 1, (B, 16, 16, 3)).astype(np.float32)
  fast = codec_lib.pristine(codec, images, K)
  encoded = codec.encode(codec_lib.pristine_video(images, K, codec.temporal_stride))
  np.testing.assert_allclose(np.asarray(fast), np.asarray(encoded), rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(fast[:, 1:]), 0.0)
  first = codec.encode(images[:, None])[:, 0]
  np.testing.assert_array_equal(np.asarray(fast), np.asarray(world.pristine_condition(first, K)))
  with pytest.raises(ValueError, match=r"first_frame: expected \[B, H, W, 3\]"):
    codec_lib.pristine(codec, images[0], K)


def _i2v_model(channels: int) -> world.WorldModel:
  cfg = configs.DiTConfig(in_channels=2 * channels + 4, out_channels=channels, dim=16, ffn_dim=32, num_heads=2,
                          num_layers=1, text_dim=8, text_len=4, dtype="float32", attention="xla")
  return world.WorldModel(cfg, condition="i2v", latent_channels=channels, lora_spec=None)


def test_train_step_and_rollout_condition_on_the_codec_pristine(wan):
  _, codec, images = wan
  model = _i2v_model(codec.channels)
  video = np.zeros((B, 1 + 4 * (K - 1), SIZE, SIZE, 3), np.uint8)
  video[:, 0] = np.round((images + 1) * 127.5).astype(np.uint8)
  want = codec_lib.pristine(codec, video[:, 0].astype(np.float32) / 127.5 - 1.0, K)
  got = step_lib.batch_pristine(model, codec, {"video": video}, K)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="needs 'video'"):
    step_lib.batch_pristine(model, codec, {"latents": np.zeros((B, K, 4, 4, 16), np.float32)}, K)
  assert step_lib.batch_pristine(dataclasses.replace(model, condition="none",
                                                     backbone=dataclasses.replace(model.backbone, in_channels=16)),
                                 codec, {"video": video}, K) is None
  # The rollout's condition carries it (frame 0 of the motion condition is the pristine latent's).
  first = codec.encode(images[:, None])[:, 0]
  tracks = np.zeros((B, 1 + 4 * (K - 1), 3, 2), np.float32) + SIZE / 2
  cond = rollout_lib.latent_condition(model, first, tracks, np.ones(tracks.shape[:3], bool), width=SIZE,
                                      height=SIZE, num_frames=K, pristine=want)
  np.testing.assert_array_equal(np.asarray(cond["pristine"]), np.asarray(want))
  window = world.window_condition(model, cond)["i2v_condition"]
  np.testing.assert_array_equal(np.asarray(window[:, 0, ..., 4:]), np.asarray(want[:, 0]))
  with pytest.raises(ValueError, match="batch.pristine: expected the latents' shape"):
    world.conditions(model, jnp.zeros((B, K, 4, 4, 16)), {"pristine": want[:, :2], "latent_tracks":
                                                          jnp.zeros((B, K, 3, 2)), "latent_visible":
                                                          jnp.zeros((B, K, 3), bool)})
