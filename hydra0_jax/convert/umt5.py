"""Import a umT5 encoder (Wan's text encoder) from safetensors into `models/umt5.py` parameters.

Two layouts, told apart by their tensor names:
  transformers  a `UMT5EncoderModel` directory (diffusers' Wan pipelines ship it as `text_encoder/`):
                config.json (`"architectures": ["UMT5EncoderModel"]` or `"model_type": "umt5"`) and
                model.safetensors or shards listed in model.safetensors.index.json; names
                `encoder.block.{i}.layer.0.SelfAttention.q.weight`, ...; the embedding is `shared.weight`
                and / or its tied copy `encoder.embed_tokens.weight` (one is read).
  official      Wan's own `T5Encoder` state dict (`token_embedding.weight`, `blocks.{i}.attn.q.weight`,
                `blocks.{i}.ffn.gate.0.weight`, ...), once saved as safetensors (a file or a directory):
                Wan ships it as a pickle (`models_t5_umt5-xxl-enc-bf16.pth`), which is never opened;
                the architecture is read off the tensor shapes (Wan fixes max_distance at 128).
The engine is convert/diffusers_wan.py's: every parameter must arrive once with its shape, and an error
names the source tensor, the expected and the actual shape, or the missing tensors; unused tensors are
an error unless `strict=False`.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import warnings

import jax
import jax.numpy as jnp
from flax import nnx

from hydra0_jax.convert.diffusers_wan import Rule, SafetensorsDir, fill_buffers, identity, linear, state_from_buffers
from hydra0_jax.models.umt5 import UMT5Config, abstract_params
from hydra0_jax.models.umt5_text import UMT5TextEncoder, UMT5Tokenizer

HF_INDEX = "model.safetensors.index.json"
OFFICIAL_MAX_DISTANCE = 128  # wan/modules/t5.py T5RelativeEmbedding(max_dist=128)
_HF_BLOCK, _OFFICIAL_BLOCK = "encoder.block.{layer}.layer", "blocks.{layer}"

HF_RULES: tuple[Rule, ...] = (
    *(Rule(f"{_HF_BLOCK}.0.SelfAttention.{n}.weight", f"layers.{n}", linear) for n in ("q", "k", "v", "o")),
    Rule(f"{_HF_BLOCK}.0.SelfAttention.relative_attention_bias.weight", "layers.rel_bias"),
    Rule(f"{_HF_BLOCK}.0.layer_norm.weight", "layers.attn_norm"),
    *(Rule(f"{_HF_BLOCK}.1.DenseReluDense.{n}.weight", f"layers.{n}", linear) for n in ("wi_0", "wi_1", "wo")),
    Rule(f"{_HF_BLOCK}.1.layer_norm.weight", "layers.ffn_norm"),
    Rule("encoder.final_layer_norm.weight", "final_norm"),
)
HF_EMBEDDINGS = ("shared.weight", "encoder.embed_tokens.weight")  # tied: the first present is read

OFFICIAL_RULES: tuple[Rule, ...] = (
    Rule("token_embedding.weight", "embedding"),
    *(Rule(f"{_OFFICIAL_BLOCK}.attn.{n}.weight", f"layers.{n}", linear) for n in ("q", "k", "v", "o")),
    Rule(f"{_OFFICIAL_BLOCK}.pos_embedding.embedding.weight", "layers.rel_bias"),
    Rule(f"{_OFFICIAL_BLOCK}.norm1.weight", "layers.attn_norm"),
    Rule(f"{_OFFICIAL_BLOCK}.norm2.weight", "layers.ffn_norm"),
    # Wan's FFN is fc2(fc1(x) * gelu(gate(x))): gate = wi_0, fc1 = wi_1, fc2 = wo.
    Rule(f"{_OFFICIAL_BLOCK}.ffn.gate.0.weight", "layers.wi_0", linear),
    Rule(f"{_OFFICIAL_BLOCK}.ffn.fc1.weight", "layers.wi_1", linear),
    Rule(f"{_OFFICIAL_BLOCK}.ffn.fc2.weight", "layers.wo", linear),
    Rule("norm.weight", "final_norm"),
)
OFFICIAL_MARKERS = ("token_embedding.weight", "blocks.0.attn.q.weight")


def is_hf_config(cfg: dict) -> bool:
  return "UMT5EncoderModel" in (cfg.get("architectures") or ()) or cfg.get("model_type") == "umt5"


def _safetensors_names(file: str) -> set[str]:
  from safetensors import safe_open  # noqa: PLC0415

  with safe_open(file, framework="numpy") as handle:
    return set(handle.keys())


def is_umt5(path: str) -> bool:
  """A umT5 encoder checkpoint: a `UMT5EncoderModel` config.json, or official-layout safetensors (a file,
  or a directory without config.json)."""
  if os.path.isfile(path):
    return path.endswith(".safetensors") and set(OFFICIAL_MARKERS) <= _safetensors_names(path)
  config_path = os.path.join(path, "config.json")
  if os.path.isfile(config_path):
    with open(config_path) as f:
      return is_hf_config(json.load(f))
  files = [os.path.join(path, f) for f in sorted(os.listdir(path)) if f.endswith(".safetensors")]
  return bool(files) and set(OFFICIAL_MARKERS) <= set().union(*map(_safetensors_names, files))


def activation_from_hf(feed_forward_proj: str, where: str) -> str:
  """transformers' rule: "gated-ACT" is a gated FFN with ACT, "gated-gelu" meaning gelu_new."""
  parts = str(feed_forward_proj).split("-")
  if len(parts) != 2 or parts[0] != "gated":
    raise ValueError(f"{where}: feed_forward_proj: expected a gated FFN ('gated-gelu', as umT5 has), got "
                     f"{feed_forward_proj!r}")
  return "gelu_new" if parts[1] == "gelu" else parts[1]


def config_from_hf(cfg: dict, where: str, **overrides) -> UMT5Config:
  """A `UMT5Config` from a transformers `UMT5Config` config.json dict (plus UMT5Config overrides)."""
  if not is_hf_config(cfg):
    raise ValueError(f"{where}: expected a UMT5EncoderModel config (architectures ['UMT5EncoderModel'] or "
                     f"model_type 'umt5'), got architectures {cfg.get('architectures')!r}, model_type "
                     f"{cfg.get('model_type')!r} (a T5 encoder shares one position bias: not supported)")
  fields = dict(vocab_size=cfg["vocab_size"], d_model=cfg["d_model"], d_kv=cfg["d_kv"], num_heads=cfg["num_heads"],
                d_ff=cfg["d_ff"], num_layers=cfg["num_layers"], num_buckets=cfg["relative_attention_num_buckets"],
                max_distance=cfg["relative_attention_max_distance"], eps=float(cfg.get("layer_norm_epsilon", 1e-6)),
                activation=activation_from_hf(cfg.get("feed_forward_proj", "gated-gelu"), where))
  fields.update(overrides)
  return UMT5Config(**fields)


def config_from_official(source, where: str, **overrides) -> UMT5Config:
  """The architecture of official-layout tensors, read off their shapes."""
  names = set(source.names())
  layers = sorted({int(m.group(1)) for n in names if (m := re.match(r"blocks\.(\d+)\.", n))})
  if not layers or layers != list(range(len(layers))):
    raise ValueError(f"{where}: blocks: expected blocks.0 ... blocks.N-1, got block indices {layers[:8]}")
  for name in ("token_embedding.weight", "blocks.0.attn.q.weight", "blocks.0.ffn.fc1.weight",
               "blocks.0.pos_embedding.embedding.weight"):
    if name not in names:
      raise ValueError(f"{where}: missing source tensor {name} (official Wan T5 layout; a T5 with a shared "
                       f"position bias is not supported)")
  vocab, dim = source.shape("token_embedding.weight")
  inner = source.shape("blocks.0.attn.q.weight")[0]
  buckets, heads = source.shape("blocks.0.pos_embedding.embedding.weight")
  if inner % heads:
    raise ValueError(f"{where}: blocks.0.attn.q.weight: expected rows divisible by the {heads} heads, got {inner}")
  fields = dict(vocab_size=vocab, d_model=dim, d_kv=inner // heads, num_heads=heads,
                d_ff=source.shape("blocks.0.ffn.fc1.weight")[0], num_layers=len(layers), num_buckets=buckets,
                max_distance=OFFICIAL_MAX_DISTANCE, activation="gelu_new")
  fields.update(overrides)
  return UMT5Config(**fields)


class _Without:
  """A tensor source with some names hidden (the tied copy of the embedding)."""

  def __init__(self, source, hidden):
    self._source, self._hidden = source, set(hidden)

  def names(self):
    return [n for n in self._source.names() if n not in self._hidden]

  def shape(self, name):
    return self._source.shape(name)

  def load(self, name):
    return self._source.load(name)


def _open(path: str, scratch: str) -> SafetensorsDir:
  if os.path.isfile(path):
    os.symlink(os.path.abspath(path), os.path.join(scratch, os.path.basename(path)))
    return SafetensorsDir(scratch)
  return SafetensorsDir(path, index_file=HF_INDEX)


def load_umt5(path, *, strict: bool = True, **overrides) -> tuple[UMT5Config, dict]:
  """`(UMT5Config, params)` from a umT5 checkpoint (module docstring); params: the nested dict of
  models/umt5.py as jax arrays in `param_dtype` (overrides: UMT5Config fields, e.g. dtype="bfloat16",
  param_dtype="bfloat16"). strict: unused source tensors are an error (else a warning)."""
  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: expected a umT5 encoder checkpoint, got no such path")
  if os.path.isfile(path) and not path.endswith(".safetensors"):
    raise ValueError(f"{path}: expected a .safetensors file (a pickle is never loaded: export its state dict "
                     f"with safetensors.torch.save_file)")
  for key in ("dtype", "param_dtype"):
    if key in overrides:
      overrides[key] = jnp.dtype(overrides[key]).name
  config_path = os.path.join(path, "config.json")
  if os.path.isdir(path) and os.path.isfile(config_path):
    with open(config_path) as f:
      cfg = json.load(f)
    pickles = sorted(f for f in os.listdir(path) if "t5" in f.lower() and f.endswith((".pth", ".pt", ".bin")))
    if not is_hf_config(cfg) and pickles:  # an official Wan download: its T5 is only a pickle
      raise FileNotFoundError(f"{path}: expected the umT5 encoder in safetensors, got only {pickles} (a pickle: "
                              f"never loaded; export its state dict with safetensors.torch.save_file and pass "
                              f"that file, or use the -Diffusers repository's text_encoder/)")
  with tempfile.TemporaryDirectory() as scratch:
    source = _open(path, scratch)
    names = set(source.names())
    if os.path.isdir(path) and os.path.isfile(config_path):
      config = config_from_hf(cfg, config_path, **overrides)
      embedding = next((n for n in HF_EMBEDDINGS if n in names), None)
      if embedding is None:
        raise ValueError(f"{path}: missing source tensor: expected one of {list(HF_EMBEDDINGS)} (the token "
                         f"embedding), got names like {sorted(names)[:6]}")
      if not any(n.startswith("encoder.block.") for n in names):
        raise ValueError(f"{path}: tensor layout: expected transformers UMT5EncoderModel names "
                         f"(encoder.block.N...), got names like {sorted(names)[:6]}")
      rules = (Rule(embedding, "embedding", identity), *HF_RULES)
      source = _Without(source, set(HF_EMBEDDINGS) - {embedding})
    elif OFFICIAL_MARKERS[0] in names:
      config, rules = config_from_official(source, path, **overrides), OFFICIAL_RULES
    else:
      raise ValueError(f"{path}: expected a UMT5EncoderModel directory (config.json) or official Wan T5 "
                       f"tensors ({OFFICIAL_MARKERS[0]}), got names like {sorted(names)[:6]}")
    abstract = nnx.State(jax.tree.map(nnx.Param, abstract_params(config)))
    try:
      buffers, unused = fill_buffers(source, rules, abstract, config.num_layers)
    except ValueError as error:
      raise ValueError(f"{path}: {error}") from error
  if unused:
    message = f"{path}: {len(unused)} source tensors unused: {unused[:12]}" + (" ..." if len(unused) > 12 else "")
    if strict:
      raise ValueError(message + " (pass strict=False to ignore them)")
    warnings.warn(message, stacklevel=2)
  return config, nnx.to_pure_dict(state_from_buffers(abstract, buffers))


def load_text_encoder(encoder: str, tokenizer: str | None = None, *, length: int = 512, batch_size: int = 8,
                      dtype: str = "float32", param_dtype: str = "float32") -> UMT5TextEncoder:
  """The online text encoder (models/umt5_text.py) from any umT5 checkpoint `convert.load_pretrained` reads (a
  UMT5EncoderModel directory, a diffusers Wan pipeline with text_encoder/, official-layout safetensors) and a
  tokenizer.json (or a folder holding one; default: `default_tokenizer(encoder)`). dtype: the matmul dtype
  (bfloat16 on accelerators), param_dtype: storage. The parameters stay on the default device."""
  from hydra0_jax.convert.pretrained import load_pretrained  # noqa: PLC0415 (pretrained imports this module)

  config, params = load_pretrained(encoder, model="umt5", dtype=dtype, param_dtype=param_dtype)
  return UMT5TextEncoder(config, params, UMT5Tokenizer(tokenizer or default_tokenizer(encoder), max_length=length),
                         batch_size=batch_size)


def default_tokenizer(encoder: str) -> str:
  """The tokenizer.json beside an encoder: `PIPELINE/tokenizer/`, `ENCODER/tokenizer.json`,
  `ENCODER/../tokenizer/` (a pipeline's text_encoder/) or `DIR/google/umt5-xxl/` (an official Wan download, or
  the folder of its T5 exported to safetensors); an error naming the places looked at when none is."""
  encoder = os.fspath(encoder)
  base = encoder if os.path.isdir(encoder) else os.path.dirname(encoder)
  places = [os.path.join(base, "tokenizer", "tokenizer.json"), os.path.join(base, "tokenizer.json"),
            os.path.join(os.path.dirname(os.path.abspath(base)), "tokenizer", "tokenizer.json"),
            os.path.join(base, "google", "umt5-xxl", "tokenizer.json")]  # the last: official Wan downloads
  for place in places:
    if os.path.isfile(place):
      return place
  raise FileNotFoundError(f"tokenizer: expected a tokenizer.json at one of {places} (or pass the tokenizer "
                          f"path), got none")
