"""convert/official_wan.py and convert/pretrained.py: the official Wan2.2 layout (sharded, index.json,
official config.json, .pth pickles beside it) gives the same parameters as the diffusers layout of the
same weights and diffusers' forward pass; two-expert A14B-like directories give two trees and the
official boundary; layout detection errors.

The official directories are written from a tiny random diffusers model's state dict with
convert_helpers' own key map, which is checked here against diffusers' official -> diffusers converter.
"""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import pytest

import convert_helpers as helpers
from hydra0_jax.convert import load_pretrained, official_wan, pretrained
from hydra0_jax.models import configs, dit

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

B, T, H, W, C, TEXT_LEN = 2, 3, 4, 6, 4, 8


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  """(model, diffusers dir, official dir) of one tiny random model."""
  root = tmp_path_factory.mktemp("official")
  model = helpers.tiny_model()
  model.save_pretrained(root / "diffusers")
  official = helpers.write_official(root / "official", helpers.state_dict(model), helpers.official_config(model))
  os.makedirs(root / "official" / "google" / "umt5-xxl")  # the tokenizer folder of an official download
  return model, str(root / "diffusers"), official


def test_the_tests_key_map_inverts_diffusers_converter(dirs):
  from diffusers.loaders.single_file_utils import convert_wan_transformer_to_diffusers  # noqa: PLC0415

  model, _, _ = dirs
  state = {k: v.detach() for k, v in model.state_dict().items()}
  official = {helpers.official_name(k): v for k, v in state.items()}
  assert "head.head.weight" in official and "blocks.1.norm3.weight" in official
  back = convert_wan_transformer_to_diffusers(dict(official))
  assert sorted(back) == sorted(state)


def test_official_equals_diffusers_layout(dirs):
  _, diffusers_dir, official = dirs
  assert official_wan.detect_layout(pretrained.open_dit(official).experts[""].tensors.names(), official) == "official"
  source = pretrained.open_dit(official)
  assert source.layout == "official" and source.skipped == ["Wan2.2_VAE.pth"]
  config, params = load_pretrained(official)
  want_config, want = load_pretrained(diffusers_dir)
  assert config == want_config
  helpers.assert_same_params(params, want)


def test_official_forward_matches_diffusers(dirs):
  model, _, official = dirs
  config, params = load_pretrained(official, text_len=TEXT_LEN, dtype="float32", attention="xla")
  rng = np.random.default_rng(0)
  latents = rng.standard_normal((B, T, H, W, C)).astype(np.float32)
  context = rng.standard_normal((B, TEXT_LEN - 2, 16)).astype(np.float32)
  timesteps = np.array([37.0, 802.0], np.float32)
  padded = np.pad(context, ((0, 0), (0, 2), (0, 0)))
  with torch.no_grad():
    want = model(torch.from_numpy(latents).permute(0, 4, 1, 2, 3), torch.from_numpy(timesteps),
                 torch.from_numpy(padded), return_dict=False)[0].permute(0, 2, 3, 4, 1).numpy()
  got = jax.jit(lambda p, x, t, c: dit.apply(config, p, x, t, c))(params, latents, timesteps, context)
  assert np.linalg.norm(np.asarray(got, np.float64) - want) / np.linalg.norm(want) < 1e-5


def _experts(root, model_type, seeds=(0, 1)):
  for name, seed in zip(official_wan.EXPERT_DIRS.values(), seeds):
    model = helpers.tiny_model(seed)
    helpers.write_official(root / name, helpers.state_dict(model), helpers.official_config(model, model_type),
                           extras=())
  for extra in ("Wan2.1_VAE.pth", "models_t5_umt5-xxl-enc-bf16.pth"):
    (root / extra).write_bytes(b"not a pickle")
  (root / "configuration.json").write_text(json.dumps({"framework": "Pytorch", "task": "image-to-video"}))
  return str(root)


@pytest.mark.parametrize("model_type, boundary", [("i2v", 900.0), ("t2v", 875.0)])
def test_two_expert_official_dir(tmp_path, dirs, model_type, boundary):
  _, diffusers_dir, _ = dirs
  root = _experts(tmp_path, model_type)
  source = pretrained.open_dit(root)
  assert source.kind == "experts" and source.skipped == ["Wan2.1_VAE.pth", "models_t5_umt5-xxl-enc-bf16.pth"]
  config, params = load_pretrained(root)
  assert config.experts == ("high", "low") and config.boundary == boundary
  assert configs.expert_for(config, boundary) == "high" and configs.expert_for(config, boundary - 1) == "low"
  helpers.assert_same_params(params["high"], load_pretrained(diffusers_dir)[1])  # high = seed 0 = fixture
  high, low = helpers.flat(params["high"]), helpers.flat(params["low"])
  assert not np.array_equal(high["head.proj.kernel"], low["head.proj.kernel"])
  one_config, low_only = load_pretrained(root, expert="low")
  assert one_config.experts == () and one_config.boundary is None
  helpers.assert_same_params(low_only, params["low"])
  assert load_pretrained(root, boundary=500.0)[0].boundary == 500.0


def test_layout_errors_name_the_directory(tmp_path, dirs):
  model, diffusers_dir, official = dirs
  state = helpers.state_dict(model)
  config = helpers.official_config(model)
  mixed = {**{helpers.official_name(k): v for k, v in state.items()}, "proj_out.weight": state["proj_out.weight"]}
  bad = helpers.write_official(tmp_path / "mixed", mixed, config, rename=False)
  with pytest.raises(ValueError, match="mixed: tensor layout: expected the official .* got both"):
    load_pretrained(bad)
  neither = helpers.write_official(tmp_path / "neither", {"foo.weight": np.zeros(3, np.float32)}, config)
  with pytest.raises(ValueError, match="got neither"):
    load_pretrained(neither)
  swapped = helpers.write_official(tmp_path / "swapped", state, config, rename=False)  # diffusers names
  with pytest.raises(ValueError, match="swapped: tensor layout: expected official names .* got diffusers"):
    load_pretrained(swapped)
  clip = helpers.write_official(tmp_path / "clip", {**{helpers.official_name(k): v for k, v in state.items()},
                                                    "img_emb.proj.1.weight": np.zeros((24, 8), np.float32)},
                                config, rename=False)
  with pytest.raises(ValueError, match=r"clip: expected no CLIP image branch .* img_emb\.proj\.1\.weight"):
    load_pretrained(clip)
  with pytest.raises(ValueError, match=r"expert: expected none \(a single-expert checkpoint\), got 'high'"):
    load_pretrained(official, expert="high")
  one = tmp_path / "one_expert"
  shutil.copytree(official, one / "high_noise_model")
  with pytest.raises(FileNotFoundError, match="expected both expert folders"):
    load_pretrained(one)
  with open(os.path.join(official, "config.json")) as f:
    cfg = json.load(f)
  with pytest.raises(ValueError, match="model_type: expected one of"):
    official_wan.config_from_official({**cfg, "model_type": "s2v"}, lambda n: None, "x")
  with pytest.raises(ValueError, match="text_dim: the tensors say 16, config.json says 4096"):
    official_wan.config_from_official({**cfg, "text_dim": 4096}, lambda n: (24, 16) if "text" in n else None, "x")
