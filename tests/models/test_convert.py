"""convert/diffusers_wan.py: key map, shape checks, missing / unused tensors, shards, bf16, experts.

Checkpoints are written by diffusers' `save_pretrained` (tiny random `WanTransformer3DModel`) or, for
the broken ones, by `safetensors.numpy.save_file` from its state dict.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from flax import nnx

from hydra0_jax.convert import diffusers_wan, load_pretrained
from hydra0_jax.models import configs, dit

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
st_numpy = pytest.importorskip("safetensors.numpy")

NUM_LAYERS = 2


def _model(seed=0):
  torch.manual_seed(seed)
  return diffusers.WanTransformer3DModel(
      patch_size=(1, 2, 2), num_attention_heads=2, attention_head_dim=12, in_channels=4,
      out_channels=8, text_dim=16, freq_dim=32, ffn_dim=32, num_layers=NUM_LAYERS, rope_max_seq_len=32)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  model = _model()
  path = tmp_path_factory.mktemp("wan")
  model.save_pretrained(path)
  return model, str(path)


def _flat(params):
  return {".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(params)}


def test_key_map_and_transforms(saved):
  model, path = saved
  config, params = load_pretrained(path)
  assert (config.dim, config.num_heads, config.in_channels, config.out_channels, config.freq_dim) == \
      (24, 2, 4, 8, 32)
  assert config.text_len == 512 and config.dtype == "bfloat16" and config.param_dtype == "float32"
  ours, sd = _flat(params), {k: v.detach().numpy() for k, v in model.state_dict().items()}
  # Linear (out, in) -> (in, out), stacked over layers.
  np.testing.assert_array_equal(ours["blocks.cross_attn.o.kernel"][1], sd["blocks.1.attn2.to_out.0.weight"].T)
  np.testing.assert_array_equal(ours["blocks.ffn.fc1.bias"][0], sd["blocks.0.ffn.net.0.proj.bias"])
  np.testing.assert_array_equal(ours["blocks.cross_attn_norm.scale"][1], sd["blocks.1.norm2.weight"])
  np.testing.assert_array_equal(ours["blocks.modulation"][0], sd["blocks.0.scale_shift_table"][0])
  np.testing.assert_array_equal(ours["head.modulation"], sd["scale_shift_table"][0])
  # Conv3d (D, C, 1, 2, 2): patch embedding of the flattened (pt, ph, pw, C) patch at (p, q).
  w = sd["patch_embedding.weight"]
  kernel = ours["patch_embedding.kernel"].reshape(1, 2, 2, 4, 24)
  for p in range(2):
    for q in range(2):
      np.testing.assert_array_equal(kernel[0, p, q], w[:, :, 0, p, q].T)
  assert set(ours) == set(_flat(dit.abstract_params(config)))


def _write(tmp_path, tensors, config_path):
  os.makedirs(tmp_path, exist_ok=True)
  shutil.copy(config_path, os.path.join(tmp_path, "config.json"))
  st_numpy.save_file(tensors, os.path.join(tmp_path, "diffusion_pytorch_model.safetensors"))
  return str(tmp_path)


def _state_dict(model):
  return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def test_missing_tensor_is_named(saved, tmp_path):
  model, path = saved
  tensors = _state_dict(model)
  del tensors["blocks.1.attn1.norm_k.weight"]
  bad = _write(tmp_path, tensors, os.path.join(path, "config.json"))
  with pytest.raises(ValueError, match=r"missing source tensors \(1\).*blocks\.1\.attn1\.norm_k\.weight"):
    load_pretrained(bad)


def test_wrong_shape_names_tensor_and_shapes(saved, tmp_path):
  model, path = saved
  tensors = _state_dict(model)
  tensors["blocks.0.ffn.net.2.weight"] = np.zeros((24, 31), np.float32)
  bad = _write(tmp_path, tensors, os.path.join(path, "config.json"))
  with pytest.raises(ValueError, match=r"blocks\.0\.ffn\.net\.2\.weight -> blocks\.ffn\.fc2\.kernel: "
                                       r"expected shape \(32, 24\).*got \(31, 24\)"):
    load_pretrained(bad)


def test_unused_tensors_are_reported(saved, tmp_path):
  model, path = saved
  tensors = _state_dict(model)
  tensors["blocks.0.attn2.norm_added_q.weight"] = np.ones((24,), np.float32)
  tensors["blocks.2.attn1.to_q.weight"] = np.ones((24, 24), np.float32)  # beyond num_layers
  bad = _write(tmp_path, tensors, os.path.join(path, "config.json"))
  with pytest.raises(ValueError, match=r"2 source tensors unused.*norm_added_q.*blocks\.2\.attn1"):
    load_pretrained(bad)
  with pytest.warns(UserWarning, match="unused"):
    _, params = load_pretrained(bad, strict=False)
  _, want = load_pretrained(path)
  for k, v in _flat(want).items():
    np.testing.assert_array_equal(_flat(params)[k], v)


def test_sharded_and_bf16_checkpoints_load(saved, tmp_path):
  model, path = saved
  _, want = load_pretrained(path)
  sharded = tmp_path / "sharded"
  model.save_pretrained(sharded, max_shard_size="8KB")
  shards = [f for f in os.listdir(sharded) if f.endswith(".safetensors")]
  assert os.path.exists(sharded / diffusers_wan.INDEX_FILE) and len(shards) > 2
  _, got = load_pretrained(sharded)
  for k, v in _flat(want).items():
    np.testing.assert_array_equal(_flat(got)[k], v)

  half = tmp_path / "bf16"
  _model().to(torch.bfloat16).save_pretrained(half)
  source = diffusers_wan.SafetensorsDir(str(half))
  assert {source.dtype(n) for n in source.names()} == {"BF16"}  # numpy cannot name it: the raw path
  _, got = load_pretrained(half)
  for k, v in _flat(want).items():  # bf16 on disk, fp32 params: equal to within bf16 rounding
    np.testing.assert_allclose(_flat(got)[k], v, rtol=2 ** -8, atol=1e-30)

  os.remove(sharded / shards[0])
  with pytest.raises(FileNotFoundError, match="missing"):
    load_pretrained(sharded)


def test_two_expert_pipeline_dir(saved, tmp_path):
  _, path = saved
  shutil.copytree(path, tmp_path / "transformer")
  _model(seed=1).save_pretrained(tmp_path / "transformer_2")
  (tmp_path / "model_index.json").write_text(json.dumps({"_class_name": "WanImageToVideoPipeline",
                                                         "boundary_ratio": 0.9}))
  config, params = load_pretrained(tmp_path, dtype="float32")
  assert config.experts == ("high", "low") and config.boundary == pytest.approx(900.0)
  high, low = _flat(params["high"]), _flat(params["low"])
  assert not np.array_equal(high["head.proj.kernel"], low["head.proj.kernel"])
  np.testing.assert_array_equal(high["head.proj.kernel"], _flat(load_pretrained(path)[1])["head.proj.kernel"])
  assert configs.expert_for(config, 950) == "high"
  with pytest.raises(ValueError, match="two-expert"):
    dit.apply(config, params, np.zeros((1, 1, 2, 2, 4)), np.zeros((1,)), np.zeros((1, 1, 16)))


def test_unsupported_config_is_rejected(saved, tmp_path):
  _, path = saved
  with open(os.path.join(path, "config.json")) as f:
    cfg = json.load(f)
  with pytest.raises(ValueError, match="image_dim"):
    diffusers_wan.config_from_diffusers({**cfg, "image_dim": 1280})
  with pytest.raises(FileNotFoundError, match="config.json"):
    load_pretrained(tmp_path)
