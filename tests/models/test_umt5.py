"""models/umt5.py and convert/umt5.py against transformers' `UMT5EncoderModel` (issue 16 item 1).

A tiny random umT5 (vocab 64, d_model 32, d_kv 8, 4 heads, d_ff 48, 2 layers, 8 buckets, max distance 16;
every norm scale and position bias randomised, so a swapped tensor shows) is saved with
`save_pretrained(safe_serialization=True)` and read back through `convert.load_pretrained`; its last hidden
state is the reference. The official Wan layout is written from the same tensors under the names of Wan's
`T5Encoder` (wan/modules/t5.py: token_embedding, blocks.N.attn.q, blocks.N.ffn.gate.0, ...).
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydra0_jax.models import umt5

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
st_numpy = pytest.importorskip("safetensors.numpy")

from hydra0_jax.convert import load_pretrained  # noqa: E402

TINY = dict(vocab_size=64, d_model=32, d_kv=8, num_heads=4, d_ff=48, num_layers=2, relative_attention_num_buckets=8,
            relative_attention_max_distance=16, feed_forward_proj="gated-gelu", dropout_rate=0.0)
ENCODE = jax.jit(umt5.umt5_encode, static_argnums=0)


def tiny_model(seed: int = 0):
  torch.manual_seed(seed)
  model = transformers.UMT5EncoderModel(transformers.UMT5Config(**TINY)).eval()
  with torch.no_grad():
    for name, p in model.named_parameters():
      if "layer_norm" in name:
        p.copy_(1.0 + 0.3 * torch.randn_like(p))
      elif "relative_attention_bias" in name:
        p.copy_(torch.randn_like(p))
  return model


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  model = tiny_model()
  path = tmp_path_factory.mktemp("umt5")
  model.save_pretrained(path, safe_serialization=True)
  return model, str(path)


def inputs(batch: int = 3, length: int = 20, seed: int = 0):
  rng = np.random.default_rng(seed)
  ids = rng.integers(2, TINY["vocab_size"], (batch, length))
  mask = np.ones((batch, length), np.int64)
  mask[1, 12:] = 0
  mask[2, 3:] = 0
  return ids, mask


def reference(model, ids, mask) -> np.ndarray:
  with torch.no_grad():
    return model(torch.tensor(ids), attention_mask=torch.tensor(mask)).last_hidden_state.double().numpy()


def relative_error(got, want) -> float:
  return float(np.max(np.abs(np.asarray(got, np.float64) - want)) / np.max(np.abs(want)))


@pytest.mark.parametrize("buckets,distance", [(8, 16), (32, 128)])  # the tiny config and umt5-xxl's
def test_relative_buckets_match_transformers(buckets, distance):
  config = transformers.UMT5Config(**{**TINY, "relative_attention_num_buckets": buckets,
                                      "relative_attention_max_distance": distance})
  attention = transformers.models.umt5.modeling_umt5.UMT5Attention(config, has_relative_attention_bias=True)
  length = 600
  relative = torch.arange(length)[None, :] - torch.arange(length)[:, None]
  want = attention._relative_position_bucket(relative).numpy()
  np.testing.assert_array_equal(umt5.relative_buckets(length, length, buckets, distance), want)


def test_float32_parity_with_transformers(saved):
  model, path = saved
  config, params = load_pretrained(path)
  assert config == umt5.UMT5Config(vocab_size=64, d_model=32, d_kv=8, num_heads=4, d_ff=48, num_layers=2,
                                   num_buckets=8, max_distance=16, activation="gelu_new")
  assert jax.tree.map(lambda x: x.shape, params) == umt5.param_shapes(config)
  assert jax.tree.map(lambda x: (x.shape, x.dtype), params) == \
      jax.tree.map(lambda x: (x.shape, x.dtype), umt5.abstract_params(config))
  ids, mask = inputs()
  want = reference(model, ids, mask)
  got = ENCODE(config, params, jnp.asarray(ids), jnp.asarray(mask))
  assert got.dtype == jnp.float32 and got.shape == (3, 20, 32)
  assert relative_error(got, want) < 1e-5
  # Wan's context: the real rows as they are, the padded ones zero (diffusers trims and pads with zeros).
  padded = np.asarray(umt5.zero_padded(got, jnp.asarray(mask)))
  lengths = mask.sum(1)
  for row, n in enumerate(lengths):
    np.testing.assert_array_equal(padded[row, :n], np.asarray(got)[row, :n])
    assert not padded[row, n:].any()


def test_bfloat16_compute_and_storage(saved):
  model, path = saved
  config, params = load_pretrained(path, dtype="bfloat16", param_dtype="bfloat16")
  assert config.dtype == config.param_dtype == "bfloat16"
  assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype(jnp.bfloat16)}
  ids, mask = inputs()
  got = ENCODE(config, params, jnp.asarray(ids), jnp.asarray(mask))
  assert got.dtype == jnp.float32
  assert relative_error(got, reference(model, ids, mask)) < 3e-2


def test_sharded_checkpoint_loads_the_same(saved, tmp_path):
  model, path = saved
  model.save_pretrained(tmp_path, safe_serialization=True, max_shard_size="20KB")
  assert os.path.isfile(tmp_path / "model.safetensors.index.json")
  _, want = load_pretrained(path)
  _, got = load_pretrained(str(tmp_path))
  jax.tree.map(np.testing.assert_array_equal, got, want)


def official_name(name: str) -> str | None:
  """transformers' UMT5EncoderModel name -> Wan's T5Encoder name (None: the tied embedding copy)."""
  table = {"shared.weight": "token_embedding.weight", "encoder.final_layer_norm.weight": "norm.weight",
           "encoder.embed_tokens.weight": None}
  if name in table:
    return table[name]
  layer, rest = name.removeprefix("encoder.block.").split(".", 1)
  rest = {"layer.0.layer_norm.weight": "norm1.weight", "layer.1.layer_norm.weight": "norm2.weight",
          "layer.0.SelfAttention.relative_attention_bias.weight": "pos_embedding.embedding.weight",
          "layer.1.DenseReluDense.wi_0.weight": "ffn.gate.0.weight",
          "layer.1.DenseReluDense.wi_1.weight": "ffn.fc1.weight",
          "layer.1.DenseReluDense.wo.weight": "ffn.fc2.weight"}.get(rest) \
      or rest.replace("layer.0.SelfAttention.", "attn.")
  return f"blocks.{layer}.{rest}"


def official_tensors(model) -> dict[str, np.ndarray]:
  tensors = {official_name(k): v.numpy() for k, v in model.state_dict().items()}
  tensors.pop(None, None)
  return tensors


def test_official_wan_layout_loads_the_same(saved, tmp_path):
  model, path = saved
  want_config, want = load_pretrained(path)
  file = str(tmp_path / "models_t5_umt5-enc.safetensors")
  st_numpy.save_file(official_tensors(model), file)
  config, got = load_pretrained(file, max_distance=16)  # Wan's files do not say it: 128 unless told
  assert config == want_config  # the rest read off the shapes
  jax.tree.map(np.testing.assert_array_equal, got, want)


def test_official_layout_infers_the_architecture(saved, tmp_path):
  model, _ = saved
  st_numpy.save_file(official_tensors(model), str(tmp_path / "t5.safetensors"))
  config, _ = load_pretrained(str(tmp_path))  # a directory without config.json
  assert (config.vocab_size, config.d_model, config.num_heads, config.d_kv, config.d_ff, config.num_layers,
          config.num_buckets, config.max_distance) == (64, 32, 4, 8, 48, 2, 8, 128)


def _copy_with(path, folder, change) -> str:
  tensors = st_numpy.load_file(os.path.join(path, "model.safetensors"))
  change(tensors)
  os.makedirs(folder, exist_ok=True)
  st_numpy.save_file(tensors, os.path.join(folder, "model.safetensors"))
  with open(os.path.join(path, "config.json")) as f:
    config = json.load(f)
  with open(os.path.join(folder, "config.json"), "w") as f:
    json.dump(config, f)
  return str(folder)


def test_errors_name_the_tensor(saved, tmp_path):
  _, path = saved
  missing = _copy_with(path, tmp_path / "missing", lambda t: t.pop("encoder.block.1.layer.1.DenseReluDense.wo.weight"))
  with pytest.raises(ValueError, match=r"missing source tensors.*encoder\.block\.1\.layer\.1\.DenseReluDense\.wo"):
    load_pretrained(missing)
  extra = _copy_with(path, tmp_path / "extra", lambda t: t.update(lm_head=np.zeros((2, 2), np.float32)))
  with pytest.raises(ValueError, match=r"1 source tensors unused: \['lm_head'\]"):
    load_pretrained(extra)
  with pytest.warns(UserWarning, match="lm_head"):
    load_pretrained(extra, strict=False)

  def reshape(t):
    t["encoder.block.0.layer.0.SelfAttention.q.weight"] = np.zeros((16, 32), np.float32)

  wrong = _copy_with(path, tmp_path / "wrong", reshape)
  with pytest.raises(ValueError, match=r"SelfAttention\.q\.weight -> layers\.q: expected shape \(32, 32\)"):
    load_pretrained(wrong)
  t5 = _copy_with(path, tmp_path / "t5", lambda t: None)
  with open(os.path.join(t5, "config.json")) as f:
    config = {**json.load(f), "architectures": ["T5EncoderModel"], "model_type": "t5"}
  with open(os.path.join(t5, "config.json"), "w") as f:
    json.dump(config, f)
  with pytest.raises(ValueError, match="expected a UMT5EncoderModel config"):
    load_pretrained(t5, model="umt5")
  pickle = tmp_path / "models_t5.pth"
  pickle.write_bytes(b"not opened")
  with pytest.raises(ValueError, match="a pickle is never loaded"):
    load_pretrained(str(pickle), model="umt5")
  official = tmp_path / "Wan2.2-TI2V-5B"  # WanModel config.json, the T5 only as a pickle
  official.mkdir()
  (official / "config.json").write_text(json.dumps({"_class_name": "WanModel", "model_type": "ti2v"}))
  (official / "models_t5_umt5-xxl-enc-bf16.pth").write_bytes(b"not opened")
  with pytest.raises(FileNotFoundError, match=r"got only \['models_t5_umt5-xxl-enc-bf16\.pth'\] \(a pickle"):
    load_pretrained(str(official), model="umt5")
