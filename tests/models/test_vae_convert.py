"""convert/wan_vae.py: the diffusers and official rule tables at full size, official-layout files (Wan2.1,
Wan2.2) loading to the same parameters as the diffusers layout, the inferred configs, the error
messages, and `train.config.make_codec` for the Wan VAE codecs.

The official names are written here by a mapping of this test's own (the inverse of diffusers'
`convert_vae()` / `convert_vae_22()` in scripts/convert_wan_to_diffusers.py), checked for Wan2.1 against
diffusers' installed `convert_wan_vae_to_diffusers` (the `from_single_file` converter).
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil

import numpy as np
import pytest
from flax import nnx

from hydra0_jax.models import vae

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
st_numpy = pytest.importorskip("safetensors.numpy")
from diffusers.loaders.single_file_utils import convert_wan_vae_to_diffusers  # noqa: E402
from test_vae import tiny_diffusers_vae  # noqa: E402

from hydra0_jax.convert import wan_vae  # noqa: E402
from hydra0_jax.convert.wan_vae import load_pretrained_vae  # noqa: E402

RESNET_OFFICIAL = {"norm1": "residual.0", "conv1": "residual.2", "norm2": "residual.3", "conv2": "residual.6",
                   "conv_shortcut": "shortcut"}


def official_name(name: str, num_res_blocks: int, residual: bool) -> str:
  """The official Wan key of a diffusers `AutoencoderKLWan` key."""
  fixed = {"quant_conv": "conv1", "post_quant_conv": "conv2", "encoder.conv_in": "encoder.conv1",
           "decoder.conv_in": "decoder.conv1", "encoder.norm_out": "encoder.head.0",
           "decoder.norm_out": "decoder.head.0", "encoder.conv_out": "encoder.head.2",
           "decoder.conv_out": "decoder.head.2"}
  module, leaf = name.rsplit(".", 1)
  if module in fixed:
    return f"{fixed[module]}.{leaf}"
  m = re.fullmatch(r"(encoder|decoder)\.mid_block\.(resnets|attentions)\.(\d)(.*)", module)
  if m:
    index = 2 * int(m[3]) if m[2] == "resnets" else 1
    return _resnet(f"{m[1]}.middle.{index}", m[4], leaf)
  n = num_res_blocks
  if residual:
    m = re.fullmatch(r"encoder\.down_blocks\.(\d+)\.(?:resnets\.(\d+)|downsampler)(.*)", module)
    if m:
      return _resnet(f"encoder.downsamples.{m[1]}.downsamples.{m[2] if m[2] else n}", m[3], leaf)
    m = re.fullmatch(r"decoder\.up_blocks\.(\d+)\.(?:resnets\.(\d+)|upsampler)(.*)", module)
    return _resnet(f"decoder.upsamples.{m[1]}.upsamples.{m[2] if m[2] else n + 1}", m[3], leaf)
  m = re.fullmatch(r"encoder\.down_blocks\.(\d+)(.*)", module)
  if m:
    return _resnet(f"encoder.downsamples.{m[1]}", m[2], leaf)
  m = re.fullmatch(r"decoder\.up_blocks\.(\d+)\.(?:resnets\.(\d+)|upsamplers\.0)(.*)", module)
  flat = int(m[1]) * (n + 2) + (int(m[2]) if m[2] else n + 1)
  return _resnet(f"decoder.upsamples.{flat}", m[3], leaf)


def _resnet(prefix: str, rest: str, leaf: str) -> str:
  rest = rest.lstrip(".")
  return ".".join(p for p in (prefix, RESNET_OFFICIAL.get(rest, rest), leaf) if p)


def _state_dict(model) -> dict[str, np.ndarray]:
  return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _flat(params) -> dict[str, np.ndarray]:
  return {".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(params)}


def _meta_model(**config):
  with torch.device("meta"):
    return diffusers.AutoencoderKLWan(**config)


WAN22_DIFFUSERS = dict(base_dim=160, decoder_base_dim=256, z_dim=48, is_residual=True, in_channels=12,
                       out_channels=12, patch_size=2, scale_factor_spatial=16)


@pytest.mark.parametrize("name, diffusers_config", [("wan2.1-vae", {}), ("wan2.2-vae", WAN22_DIFFUSERS)])
def test_full_size_rule_tables(name, diffusers_config):
  """Every tensor of the real-size diffusers model maps once, onto a parameter of the right shape."""
  config = vae.CONFIGS[name]
  sd = _meta_model(**diffusers_config).state_dict()
  shapes = {".".join(map(str, p)): v.shape for p, v in nnx.to_flat_state(vae.abstract_params(config))}
  table = wan_vae.rules(config, "diffusers")
  assert sorted(r.source for r in table) == sorted(sd) and sorted(r.target for r in table) == sorted(shapes)
  for rule in table:
    source = np.broadcast_to(np.float32(0), tuple(sd[rule.source].shape))
    assert rule.transform(source).shape == shapes[rule.target], rule
  official = {r.target: r.source for r in wan_vae.rules(config, "official")}
  by_target = {r.target: r.source for r in table}
  assert all(official[t] == official_name(by_target[t], config.num_res_blocks, config.is_residual) for t in shapes)
  if name == "wan2.1-vae":  # diffusers' own official -> diffusers converter (Wan2.1 only) agrees
    converted = convert_wan_vae_to_diffusers({official[t]: t for t in shapes})
    assert converted == {by_target[t]: t for t in shapes}


@pytest.mark.parametrize("kind", ["wan2.1", "wan2.2"])
def test_official_layout_loads_the_same_parameters(kind, tmp_path):
  # Two residual blocks per stage for Wan2.1: the index layout diffusers' converter hard-codes.
  model = tiny_diffusers_vae(kind, seed=3, num_res_blocks=2 if kind == "wan2.1" else 1)
  model.save_pretrained(tmp_path / "diffusers")
  want_config, want = load_pretrained_vae(tmp_path / "diffusers")
  sd = _state_dict(model)
  residual = kind == "wan2.2"
  official = {official_name(k, model.config.num_res_blocks, residual): v for k, v in sd.items()}
  assert len(official) == len(sd)
  if kind == "wan2.1":
    back = convert_wan_vae_to_diffusers(official)
    assert back.keys() == sd.keys() and all(np.array_equal(back[k], sd[k]) for k in sd)
  file = tmp_path / "official" / f"{kind}_vae.safetensors"
  os.makedirs(file.parent)
  st_numpy.save_file(official, str(file))
  constants = (vae.WAN21_MEAN, vae.WAN21_STD) if kind == "wan2.1" else (vae.WAN22_MEAN, vae.WAN22_STD)
  for path in (file, file.parent):  # the file, or a directory holding it
    config, params = load_pretrained_vae(path, layout="official")
    assert config == dataclasses.replace(want_config, latents_mean=constants[0], latents_std=constants[1])
    got, ref = _flat(params), _flat(want)
    assert got.keys() == ref.keys() and all(np.array_equal(got[k], ref[k]) for k in ref)
  assert config.name == f"tiny-{kind}-vae" or kind == "wan2.1"  # 2 blocks per stage: a custom config
  with pytest.raises(ValueError, match="layout 'diffusers' requested, but the tensor names are of the 'official'"):
    load_pretrained_vae(file, layout="diffusers")


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  model = tiny_diffusers_vae("wan2.1", seed=4)
  path = tmp_path_factory.mktemp("wan21")
  model.save_pretrained(path)
  return model, path


def _write_official(folder, tensors):
  os.makedirs(folder)
  file = folder / "vae.safetensors"
  st_numpy.save_file(tensors, str(file))
  return file


def test_checkpoint_errors_name_the_tensor(saved, tmp_path):
  model, path = saved
  official = {official_name(k, 1, False): v for k, v in _state_dict(model).items()}
  broken = dict(official)
  del broken["decoder.middle.1.proj.bias"]
  with pytest.raises(ValueError, match=r"missing source tensors \(1\).*decoder\.middle\.1\.proj\.bias"):
    load_pretrained_vae(_write_official(tmp_path / "a", broken))
  broken = {**official, "extra.weight": np.zeros(2, np.float32)}
  file = _write_official(tmp_path / "b", broken)
  with pytest.raises(ValueError, match=r"1 source tensors unused: \['extra.weight'\]"):
    load_pretrained_vae(file)
  with pytest.warns(UserWarning, match="source tensors unused"):
    load_pretrained_vae(file, strict=False)
  broken = {**official, "decoder.head.2.bias": np.zeros(5, np.float32)}
  with pytest.raises(ValueError, match=r"decoder\.head\.2\.bias -> decoder\.conv_out\.bias: expected shape \(3,\)"):
    load_pretrained_vae(_write_official(tmp_path / "c", broken))
  with pytest.raises(FileNotFoundError, match="no such VAE checkpoint"):
    load_pretrained_vae(tmp_path / "missing")
  with pytest.raises(ValueError, match="config.json _class_name: expected 'AutoencoderKLWan', got 'AutoencoderKL'"):
    wan_vae.config_from_diffusers({"_class_name": "AutoencoderKL"})
  with pytest.raises(ValueError, match=r"config.json attn_scales: expected \[\]"):
    wan_vae.config_from_diffusers({"attn_scales": [0.5]})
  with pytest.raises(ValueError, match="not a Wan VAE checkpoint"):
    wan_vae.detect_layout(["blocks.0.attn1.to_q.weight"])
  pipeline = tmp_path / "pipeline"
  shutil.copytree(path, pipeline / "vae")
  config, _ = load_pretrained_vae(pipeline)  # a pipeline directory: its vae/
  assert config.latents_mean == tuple(model.config.latents_mean)


def test_make_codec_builds_the_wan_codecs(saved):
  from hydra0_jax.train import config as config_lib  # noqa: PLC0415

  model, path = saved
  c = config_lib.base_config()
  c.model.codec = "wan2.1-vae"
  with pytest.raises(ValueError, match=r"model.codec_path: expected the checkpoint of model.codec 'wan2.1-vae'"):
    config_lib.make_codec(c)
  c.model.codec_path = str(path) + "_missing"
  with pytest.raises(ValueError, match="model.codec_path: could not load a Wan VAE from"):
    config_lib.make_codec(c)
  c.model.codec_path = str(path)
  codec = config_lib.make_codec(c)
  assert isinstance(codec, vae.WanVAECodec)
  assert (codec.channels, codec.spatial_stride) == config_lib.VAE_CODECS["wan2.1-vae"]
  np.testing.assert_allclose(np.asarray(codec.mean), model.config.latents_mean, rtol=1e-6)
  c.model.codec = "wan2.2-vae"
  with pytest.raises(ValueError, match=r"expected a wan2.2-vae checkpoint \(48 latent channels, spatial stride 16\), "
                                       r"got 16 channels, stride 8"):
    config_lib.make_codec(c)
