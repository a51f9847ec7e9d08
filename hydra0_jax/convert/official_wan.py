"""The official Wan2.1 / Wan2.2 checkpoint layout (`wan/modules/model.py`, class `WanModel`): its rule
table over the engine of `convert/diffusers_wan.py`, its config.json, its expert folders, and which
layout a set of tensor names is in.

Names checked against Wan-Video/Wan2.2
`wan/modules/model.py` (commit 4ef5a99: `patch_embedding` Conv3d, `text_embedding` = Sequential(Linear,
GELU, Linear), `time_embedding` = Sequential(Linear, SiLU, Linear), `time_projection` = Sequential(SiLU,
Linear), blocks `norm1` / `norm2` without affine and `norm3` the affine cross-attention norm, `self_attn`
/ `cross_attn` with `q, k, v, o, norm_q, norm_k`, `ffn` = Sequential(Linear, GELU, Linear), `modulation`
(1, 6, dim); head `head.head` Linear and `head.modulation` (1, 2, dim)) and against the inverse map,
diffusers' `TRANSFORMER_KEYS_RENAME_DICT` (`scripts/convert_wan_to_diffusers.py`, also
`diffusers/loaders/single_file_utils.py::convert_wan_transformer_to_diffusers` in diffusers 0.42.1:
`time_embedding.0 -> condition_embedder.time_embedder.linear_1`, `self_attn -> attn1`, `.o. ->
.to_out.0.`, `head.head -> proj_out`, `modulation -> scale_shift_table`, `ffn.0 -> ffn.net.0.proj`,
norm2 <-> norm3 swapped).

A released official directory (Wan-AI/Wan2.2-TI2V-5B, the experts of Wan2.2-I2V-A14B / T2V-A14B) holds a
diffusers-`ModelMixin`-style `config.json` (`_class_name: "WanModel"`, fields `model_type, dim, ffn_dim,
in_dim, out_dim, num_heads, num_layers, freq_dim, eps, text_len`) and sharded safetensors with
`diffusion_pytorch_model.safetensors.index.json`; next to it the T5 and VAE weights as `.pth` pickles,
which are never loaded (listed as skipped). `WanModel` keeps `patch_size, cross_attn_norm, qk_norm,
text_dim, window_size` out of its config (`ignore_for_config`), so they are read off the tensors.
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping

from hydra0_jax.convert.diffusers_wan import (DIFFUSERS_RULES, Rule, conv3d_patch, linear_rules,
                                              squeeze_table)
from hydra0_jax.models.configs import DiTConfig

# Two-expert folders (Wan2.2 `wan/configs/wan_{i2v,t2v}_A14B.py`: high_noise_checkpoint /
# low_noise_checkpoint), in the order of `DiTConfig.experts` ("high" for t >= boundary, then "low").
EXPERT_DIRS = {"high": "high_noise_model", "low": "low_noise_model"}

# The expert switch on Wan's 1000-step timestep scale, by `model_type` of the experts' config.json:
# Wan-Video/Wan2.2 wan/configs/wan_i2v_A14B.py:36 `i2v_A14B.boundary = 0.900` and
# wan/configs/wan_t2v_A14B.py:36 `t2v_A14B.boundary = 0.875` (commit fa96d09), used as
# `boundary * num_train_timesteps` with `t >= boundary` -> high-noise expert (wan/image2video.py).
BOUNDARIES = {"i2v": 900.0, "t2v": 875.0}

# `WanModel.__init__` defaults (wan/modules/model.py) for fields a config.json may leave out.
_DEFAULTS = dict(model_type="t2v", in_dim=16, dim=2048, ffn_dim=8192, freq_dim=256, out_dim=16,
                 num_heads=16, num_layers=32, eps=1e-6, text_len=512)
MODEL_TYPES = ("t2v", "i2v", "ti2v")  # "s2v" / animate / VACE carry extra modules: not supported


def _attention_rules(source: str, target: str) -> tuple[Rule, ...]:
  rules = ()
  for name in ("q", "k", "v", "o"):
    rules += linear_rules(f"blocks.{{layer}}.{source}.{name}", f"blocks.{target}.{name}")
  for norm in ("norm_q", "norm_k"):
    rules += (Rule(f"blocks.{{layer}}.{source}.{norm}.weight", f"blocks.{target}.{norm}.scale"),)
  return rules


OFFICIAL_RULES: tuple[Rule, ...] = (
    Rule("patch_embedding.weight", "patch_embedding.kernel", conv3d_patch),
    Rule("patch_embedding.bias", "patch_embedding.bias"),
    *linear_rules("time_embedding.0", "time_embedding.fc1"),
    *linear_rules("time_embedding.2", "time_embedding.fc2"),
    *linear_rules("time_projection.1", "time_projection"),
    *linear_rules("text_embedding.0", "text_embedding.fc1"),
    *linear_rules("text_embedding.2", "text_embedding.fc2"),
    *_attention_rules("self_attn", "self_attn"),
    *_attention_rules("cross_attn", "cross_attn"),
    # Wan's norm3 is the affine cross-attention norm (diffusers renamed it norm2); norm1 / norm2 have
    # no parameters.
    Rule("blocks.{layer}.norm3.weight", "blocks.cross_attn_norm.scale"),
    Rule("blocks.{layer}.norm3.bias", "blocks.cross_attn_norm.bias"),
    *linear_rules("blocks.{layer}.ffn.0", "blocks.ffn.fc1"),
    *linear_rules("blocks.{layer}.ffn.2", "blocks.ffn.fc2"),
    Rule("blocks.{layer}.modulation", "blocks.modulation", squeeze_table),
    *linear_rules("head.head", "head.proj"),
    Rule("head.modulation", "head.modulation", squeeze_table),
)

RULES = {"official": OFFICIAL_RULES, "diffusers": DIFFUSERS_RULES}

# Tensors only one layout has (the head and the time embedding: every Wan DiT carries them).
_MARKERS = {"official": ("head.head.weight", "time_embedding.0.weight"),
            "diffusers": ("proj_out.weight", "condition_embedder.time_embedder.linear_1.weight")}


def detect_layout(names: Iterable[str], where: str) -> str:
  """"official" or "diffusers" from the tensor names; an error when both or neither layout's marker
  tensors are present (naming them and a few of the names found)."""
  names = set(names)
  found = [layout for layout, markers in _MARKERS.items() if any(m in names for m in markers)]
  if len(found) == 1:
    return found[0]
  state = "both" if found else "neither"
  raise ValueError(f"{where}: tensor layout: expected the official Wan ({' / '.join(_MARKERS['official'])}) "
                   f"or the diffusers ({' / '.join(_MARKERS['diffusers'])}) names, got {state} (e.g. "
                   f"{sorted(names)[:6]})")


def is_official_config(cfg: Mapping) -> bool:
  """A `WanModel` config.json: its class name, or (older exports without one) its own field names."""
  if "_class_name" in cfg:
    return cfg["_class_name"] == "WanModel"
  return {"dim", "in_dim", "out_dim", "num_heads"} <= set(cfg)


def config_from_official(cfg: Mapping, shape: Callable[[str], tuple | None], where: str,
                         **overrides) -> DiTConfig:
  """A `DiTConfig` from an official config.json dict; `shape(name)` gives a source tensor's shape (None
  when absent) for the fields `WanModel` leaves out of its config."""
  if cfg.get("_class_name", "WanModel") != "WanModel":
    raise ValueError(f"{where}: _class_name: expected 'WanModel', got {cfg['_class_name']!r}")
  get = lambda key: cfg.get(key, _DEFAULTS.get(key))  # noqa: E731
  if get("model_type") not in MODEL_TYPES:
    raise ValueError(f"{where}: model_type: expected one of {MODEL_TYPES}, got {get('model_type')!r}")
  if tuple(cfg.get("window_size", (-1, -1))) != (-1, -1):
    raise ValueError(f"{where}: window_size: expected (-1, -1) (global attention), got {cfg['window_size']}")
  patch_weight, text_weight = shape("patch_embedding.weight"), shape("text_embedding.0.weight")
  from_tensors = dict(patch=tuple(patch_weight[2:]) if patch_weight else (1, 2, 2),
                      text_dim=text_weight[1] if text_weight else 4096,
                      qk_norm=shape("blocks.0.self_attn.norm_q.weight") is not None,
                      cross_attn_norm=shape("blocks.0.norm3.weight") is not None)
  for field, key in (("patch", "patch_size"), ("text_dim", "text_dim"), ("qk_norm", "qk_norm"),
                     ("cross_attn_norm", "cross_attn_norm")):
    stated = cfg.get(key)
    if stated is not None and (tuple(stated) if field == "patch" else stated) != from_tensors[field]:
      raise ValueError(f"{where}: {key}: the tensors say {from_tensors[field]}, config.json says {stated}")
  fields = dict(in_channels=get("in_dim"), out_channels=get("out_dim"), dim=get("dim"),
                ffn_dim=get("ffn_dim"), num_heads=get("num_heads"), num_layers=get("num_layers"),
                freq_dim=get("freq_dim"), eps=get("eps"), text_len=get("text_len"), **from_tensors)
  fields.update(overrides)
  return DiTConfig(**fields)
