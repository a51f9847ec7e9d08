"""Import diffusers-layout `WanTransformer3DModel` checkpoints into `hydra0_jax.models.dit` parameters,
and the layout-independent engine the other layouts share.

Parameter names as diffusers writes them (its `WanTransformer3DModel`). A diffusers directory holds `config.json`
and `diffusion_pytorch_model.safetensors` (or shards listed in
`diffusion_pytorch_model.safetensors.index.json`); pipeline directories (`model_index.json`, the
experts in `transformer/` and `transformer_2/`) are resolved by `convert/pretrained.py`.

Tensors are read one at a time with `safetensors` (numpy backend; bf16 through `ml_dtypes`, which
numpy cannot name), transformed and copied into preallocated buffers of the parameter dtype; per-block
tensors `blocks.{i}.*` go to slice i of the stacked ("layers") parameter. Every expected parameter must
arrive exactly once with its expected shape; the error names the source tensor, the expected and the
actual shape. Unused source tensors are reported (an error unless `strict=False`).

The engine (`fill_buffers`, `convert_tensors`) is layout-independent: a layout is a tuple of `Rule`s,
source-name templates with an optional `{layer}` field mapped to a dotted target path and a transform.
The official Wan layout (`self_attn.q`, `ffn.0`, `head.head`, norm2/norm3 swapped w.r.t. diffusers,
...) is `convert/official_wan.py`, over the same engine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from typing import Callable, Iterable, Mapping

import jax
import ml_dtypes
import numpy as np
from flax import nnx

from hydra0_jax.models.configs import DiTConfig

Transform = Callable[[np.ndarray], np.ndarray]
INDEX_FILE = "diffusion_pytorch_model.safetensors.index.json"


def linear(w: np.ndarray) -> np.ndarray:
  """PyTorch Linear weight (out, in) -> Dense kernel (in, out)."""
  return w.T


def conv3d_patch(w: np.ndarray) -> np.ndarray:
  """Conv3d weight (D, C, pt, ph, pw) -> Dense kernel over flattened (pt, ph, pw, C) patches."""
  return w.transpose(2, 3, 4, 1, 0).reshape(-1, w.shape[0])


def squeeze_table(w: np.ndarray) -> np.ndarray:
  """A modulation table (1, n, D) -> (n, D)."""
  return w.reshape(w.shape[-2:])


def identity(w: np.ndarray) -> np.ndarray:
  return w


@dataclasses.dataclass(frozen=True)
class Rule:
  """Source tensor name template (`{layer}` for per-block tensors) -> dotted target path."""
  source: str
  target: str
  transform: Transform = identity

  @property
  def per_layer(self) -> bool:
    return "{layer}" in self.source

  def pattern(self) -> re.Pattern:
    escaped = re.escape(self.source).replace(re.escape("{layer}"), r"(?P<layer>\d+)")
    return re.compile(escaped + r"\Z")


def linear_rules(source: str, target: str) -> tuple[Rule, ...]:
  return (Rule(f"{source}.weight", f"{target}.kernel", linear), Rule(f"{source}.bias", f"{target}.bias"))


def _attention_rules(source: str, target: str) -> tuple[Rule, ...]:
  rules = ()
  for src, dst in (("to_q", "q"), ("to_k", "k"), ("to_v", "v"), ("to_out.0", "o")):
    rules += linear_rules(f"blocks.{{layer}}.{source}.{src}", f"blocks.{target}.{dst}")
  for norm in ("norm_q", "norm_k"):
    rules += (Rule(f"blocks.{{layer}}.{source}.{norm}.weight", f"blocks.{target}.{norm}.scale"),)
  return rules


DIFFUSERS_RULES: tuple[Rule, ...] = (
    Rule("patch_embedding.weight", "patch_embedding.kernel", conv3d_patch),
    Rule("patch_embedding.bias", "patch_embedding.bias"),
    *linear_rules("condition_embedder.time_embedder.linear_1", "time_embedding.fc1"),
    *linear_rules("condition_embedder.time_embedder.linear_2", "time_embedding.fc2"),
    *linear_rules("condition_embedder.time_proj", "time_projection"),
    *linear_rules("condition_embedder.text_embedder.linear_1", "text_embedding.fc1"),
    *linear_rules("condition_embedder.text_embedder.linear_2", "text_embedding.fc2"),
    *_attention_rules("attn1", "self_attn"),
    *_attention_rules("attn2", "cross_attn"),
    # diffusers' norm2 is the affine cross-attention norm (Wan's norm3); norm1 / norm3 have no params.
    Rule("blocks.{layer}.norm2.weight", "blocks.cross_attn_norm.scale"),
    Rule("blocks.{layer}.norm2.bias", "blocks.cross_attn_norm.bias"),
    *linear_rules("blocks.{layer}.ffn.net.0.proj", "blocks.ffn.fc1"),
    *linear_rules("blocks.{layer}.ffn.net.2", "blocks.ffn.fc2"),
    Rule("blocks.{layer}.scale_shift_table", "blocks.modulation", squeeze_table),
    *linear_rules("proj_out", "head.proj"),
    Rule("scale_shift_table", "head.modulation", squeeze_table),
)


# ---------------------------------------------------------------------------------------------------
# Reading


class SafetensorsDir:
  """The tensors of one model directory: `names()`, `shape(name)`, `load(name) -> np.ndarray`."""

  def __init__(self, path: str, index_file: str = INDEX_FILE):
    from safetensors import safe_open  # noqa: PLC0415 (only the importer needs it)
    self._safe_open = safe_open
    index = os.path.join(path, index_file)
    if os.path.exists(index):
      with open(index) as f:
        weight_map = json.load(f)["weight_map"]
      files = sorted(set(weight_map.values()))
    else:
      files = sorted(f for f in os.listdir(path) if f.endswith(".safetensors"))
      weight_map = None
    if not files:
      raise FileNotFoundError(f"{path}: no *.safetensors files (and no {index_file})")
    self._headers: dict[str, tuple[int, dict]] = {}  # raw-read headers (bf16 tensors), per file
    self._where: dict[str, str] = {}
    self._meta: dict[str, tuple[tuple[int, ...], str]] = {}
    for name in files:
      file = os.path.join(path, name)
      if not os.path.exists(file):
        raise FileNotFoundError(f"{file}: listed in {index_file} but missing")
      with safe_open(file, framework="numpy") as handle:
        for key in handle.keys():
          tensor_slice = handle.get_slice(key)
          self._where[key] = file
          self._meta[key] = (tuple(tensor_slice.get_shape()), tensor_slice.get_dtype())
    if weight_map is not None:
      unlisted = sorted(set(weight_map) - set(self._where))
      if unlisted:
        raise ValueError(f"{index}: tensors listed but not found in their shards: {unlisted[:8]}")

  def names(self) -> list[str]:
    return sorted(self._where)

  def shape(self, name: str) -> tuple[int, ...]:
    return self._meta[name][0]

  def dtype(self, name: str) -> str:
    """The safetensors dtype tag ("F32", "BF16", ...)."""
    return self._meta[name][1]

  def load(self, name: str) -> np.ndarray:
    shape, dtype = self._meta[name]
    if dtype != "BF16":
      with self._safe_open(self._where[name], framework="numpy") as handle:
        return handle.get_tensor(name)
    file = self._where[name]
    if file not in self._headers:
      self._headers[file] = _read_header(file)
    data_start, header = self._headers[file]
    begin, end = header[name]["data_offsets"]
    with open(file, "rb") as f:
      f.seek(data_start + begin)
      return np.frombuffer(f.read(end - begin), dtype=ml_dtypes.bfloat16).reshape(shape)


def _read_header(file: str) -> tuple[int, dict]:
  """(data start, header) of the safetensors layout: 8-byte little-endian size, JSON header, data."""
  with open(file, "rb") as f:
    size = int.from_bytes(f.read(8), "little")
    return 8 + size, json.loads(f.read(size))


# ---------------------------------------------------------------------------------------------------
# Conversion engine


def aligned_empty(shape, dtype, alignment: int = 64) -> np.ndarray:
  """An uninitialised array whose data start on a 64-byte boundary: the CPU client of XLA then wraps it
  without a copy (`jax.device_put(..., may_alias=True)`; measured with jax 0.10.2, a 16-byte-aligned
  numpy buffer is copied), so turning the filled buffers into jax arrays costs no second model copy."""
  dtype = np.dtype(dtype)
  size = math.prod(shape) * dtype.itemsize
  raw = np.empty(size + alignment, np.uint8)
  offset = (-raw.ctypes.data) % alignment
  return raw[offset:offset + size].view(dtype).reshape(shape)


def fill_buffers(source, rules: Iterable[Rule], abstract: nnx.State, num_layers: int, *, dtype=None,
                 progress: Callable[[str], None] | None = None) -> tuple[dict[str, np.ndarray], list[str]]:
  """`({dotted target path: numpy buffer}, unused source names)`: every parameter of `abstract` filled
  from `source` (`names/shape/load`) through `rules`, one source tensor in memory at a time (peak host
  memory: the buffers, i.e. one model in the target dtype, plus about two source tensors).

  Raises ValueError for a shape mismatch (naming the source tensor, the target, the expected and the
  actual shape), a tensor mapped twice, or missing tensors (naming the source tensors expected).
  `progress(name)` is called after each source tensor (a progress bar).
  """
  rules = tuple(rules)
  patterns = [(rule, rule.pattern()) for rule in rules]
  expected = {".".join(map(str, path)): var for path, var in nnx.to_flat_state(abstract)}
  buffers: dict[str, np.ndarray] = {}
  filled: dict[str, set[int]] = {}
  unused = []
  for name in source.names():
    if progress is not None:
      progress(name)
    match = next(((rule, m) for rule, p in patterns if (m := p.match(name))), None)
    if match is None:
      unused.append(name)
      continue
    rule, m = match
    if rule.target not in expected:
      raise ValueError(f"{name}: rule target {rule.target!r} is not a parameter of the model")
    var = expected[rule.target]
    layer = int(m.group("layer")) if rule.per_layer else None
    if layer is not None and layer >= num_layers:
      unused.append(name)
      continue
    want = tuple(var.shape[1:] if rule.per_layer else var.shape)
    if rule.transform is identity and tuple(source.shape(name)) != want:  # before reading it
      raise ValueError(f"{name} -> {rule.target}: expected shape {want}, got {tuple(source.shape(name))}")
    value = rule.transform(source.load(name))
    if tuple(value.shape) != want:
      raise ValueError(f"{name} -> {rule.target}: expected shape {want} (source layout: "
                       f"{_source_shape_hint(rule, want)}), got {tuple(value.shape)} (source tensor "
                       f"{source.shape(name)})")
    slot = layer if rule.per_layer else -1
    if slot in filled.setdefault(rule.target, set()):
      raise ValueError(f"{name}: maps to {rule.target} (layer {layer}) already filled by another tensor")
    if rule.target not in buffers:
      buffers[rule.target] = aligned_empty(var.shape, dtype or var.dtype)
    filled[rule.target].add(slot)
    if rule.per_layer:
      buffers[rule.target][layer] = value
    else:
      buffers[rule.target][...] = value
    del value
  missing = []
  for target in expected:
    rule = next((r for r in rules if r.target == target), None)
    if rule is None:
      missing.append(f"{target} (no rule maps to it)")
      continue
    want = set(range(num_layers)) if rule.per_layer else {-1}
    for slot in sorted(want - filled.get(target, set())):
      missing.append(rule.source.format(layer=slot) + f" -> {target}")
  if missing:
    raise ValueError(f"missing source tensors ({len(missing)}): {missing[:12]}"
                     + (" ..." if len(missing) > 12 else ""))
  return buffers, unused


def state_from_buffers(abstract: nnx.State, buffers: dict[str, np.ndarray]) -> nnx.State:
  """`abstract` with its values taken (and removed) from `buffers`, one leaf at a time, as uncommitted
  arrays on the default device (a later `jax.jit` with shardings may place them anywhere). On a CPU
  device they alias the (64-byte-aligned) buffers; on an accelerator each is copied over."""
  leaves = [(path, var.replace(value=jax.device_put(buffers.pop(".".join(map(str, path))), may_alias=True)))
            for path, var in nnx.to_flat_state(abstract)]
  return nnx.from_flat_state(leaves)


def convert_tensors(source, rules: Iterable[Rule], abstract: nnx.State, num_layers: int, *,
                    dtype=None, progress=None) -> tuple[nnx.State, list[str]]:
  """Fill `abstract` (an abstract `nnx.State`) from `source` through `rules` (`fill_buffers`).

  Returns `(state, unused source names)`; raises as `fill_buffers`.
  """
  buffers, unused = fill_buffers(source, rules, abstract, num_layers, dtype=dtype, progress=progress)
  return state_from_buffers(abstract, buffers), unused


def _source_shape_hint(rule: Rule, want) -> str:
  if rule.transform is linear:
    return f"Linear weight {tuple(want[::-1])}"
  if rule.transform is squeeze_table:
    return f"(1, {want[0]}, {want[1]})"
  return "after the transform"


# ---------------------------------------------------------------------------------------------------
# Configs


def config_from_diffusers(cfg: Mapping, **overrides) -> DiTConfig:
  """A `DiTConfig` from a diffusers `WanTransformer3DModel` config.json dict (plus overrides)."""
  cls = cfg.get("_class_name", "WanTransformer3DModel")
  if cls != "WanTransformer3DModel":
    raise ValueError(f"config.json _class_name: expected 'WanTransformer3DModel', got {cls!r}")
  for key in ("image_dim", "added_kv_proj_dim", "pos_embed_seq_len"):
    if cfg.get(key) is not None:
      raise ValueError(f"config.json {key}: expected null (Wan2.1 I2V / FLF2V CLIP branch is not "
                       f"supported), got {cfg[key]!r}")
  heads, head_dim = cfg.get("num_attention_heads", 40), cfg.get("attention_head_dim", 128)
  in_channels = cfg.get("in_channels", 16)
  fields = dict(
      in_channels=in_channels, out_channels=cfg.get("out_channels") or in_channels,
      dim=heads * head_dim, ffn_dim=cfg.get("ffn_dim", 13824), num_heads=heads,
      num_layers=cfg.get("num_layers", 40), patch=tuple(cfg.get("patch_size", (1, 2, 2))),
      text_dim=cfg.get("text_dim", 4096), freq_dim=cfg.get("freq_dim", 256), eps=cfg.get("eps", 1e-6),
      # diffusers' WanAttention always builds and applies norm_q / norm_k, whatever `qk_norm` says.
      qk_norm=True, cross_attn_norm=bool(cfg.get("cross_attn_norm", True)))
  fields.update(overrides)
  return DiTConfig(**fields)


def num_parameters(params) -> int:
  """Total parameter count of a (possibly abstract) state."""
  return sum(math.prod(np.shape(leaf)) for leaf in jax.tree.leaves(params))
