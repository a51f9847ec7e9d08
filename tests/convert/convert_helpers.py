"""Helpers of the importer tests (imported by name: pytest puts this folder on sys.path): tiny random
diffusers `WanTransformer3DModel`s, and official-Wan-layout directories written from their state dicts
with a diffusers -> official key map of this file's own (the inverse of diffusers'
`TRANSFORMER_KEYS_RENAME_DICT`), independent of the importer's rule
table. `test_official.py` checks this map against diffusers' own official -> diffusers converter."""

from __future__ import annotations

import json
import os

import numpy as np

# Substring replacements, applied in order, diffusers name -> official Wan name.
DIFFUSERS_TO_OFFICIAL = (
    ("condition_embedder.time_embedder.linear_1.", "time_embedding.0."),
    ("condition_embedder.time_embedder.linear_2.", "time_embedding.2."),
    ("condition_embedder.text_embedder.linear_1.", "text_embedding.0."),
    ("condition_embedder.text_embedder.linear_2.", "text_embedding.2."),
    ("condition_embedder.time_proj.", "time_projection.1."),
    (".attn1.", ".self_attn."),
    (".attn2.", ".cross_attn."),
    (".to_q.", ".q."), (".to_k.", ".k."), (".to_v.", ".v."), (".to_out.0.", ".o."),
    (".norm_added_k.", ".norm_k_img."),  # Wan2.1 I2V's CLIP branch (unused here)
    (".ffn.net.0.proj.", ".ffn.0."),
    (".ffn.net.2.", ".ffn.2."),
    (".norm2.", ".norm3."),  # diffusers' norm2 is Wan's affine cross-attention norm3
    ("proj_out.", "head.head."),
)


def official_name(name: str) -> str:
  if name == "scale_shift_table":
    return "head.modulation"
  if name.endswith(".scale_shift_table"):
    return name[: -len("scale_shift_table")] + "modulation"
  for old, new in DIFFUSERS_TO_OFFICIAL:
    name = name.replace(old, new)
  return name


def tiny_model(seed=0, *, in_channels=4, out_channels=4, heads=2, head_dim=12, ffn=32, layers=2, text_dim=16,
               freq_dim=256):
  """A tiny random diffusers Wan DiT with non-trivial biases, norm weights and head (so a mis-mapped
  tensor shows in the outputs)."""
  import diffusers  # noqa: PLC0415
  import torch  # noqa: PLC0415

  torch.manual_seed(seed)
  model = diffusers.WanTransformer3DModel(
      patch_size=(1, 2, 2), num_attention_heads=heads, attention_head_dim=head_dim, in_channels=in_channels,
      out_channels=out_channels, text_dim=text_dim, freq_dim=freq_dim, ffn_dim=ffn, num_layers=layers,
      cross_attn_norm=True, qk_norm="rms_norm_across_heads", eps=1e-6, rope_max_seq_len=32).eval()
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith("bias") or "norm" in name:
        p.add_(0.1 * torch.randn_like(p))
    model.proj_out.weight.normal_(0.0, 0.1)
  return model


def state_dict(model) -> dict[str, np.ndarray]:
  return {k: v.detach().float().numpy().copy() for k, v in model.state_dict().items()}


def official_config(model, model_type="ti2v") -> dict:
  """What Wan-AI's official config.json holds (WanModel keeps patch_size, qk_norm, cross_attn_norm,
  text_dim, window_size out of it)."""
  c = model.config
  return {"_class_name": "WanModel", "_diffusers_version": "0.33.0", "model_type": model_type,
          "dim": c.num_attention_heads * c.attention_head_dim, "ffn_dim": c.ffn_dim, "freq_dim": c.freq_dim,
          "in_dim": c.in_channels, "out_dim": c.out_channels, "num_heads": c.num_attention_heads,
          "num_layers": c.num_layers, "eps": c.eps, "text_len": 512}


def write_official(path, tensors: dict[str, np.ndarray], config: dict, *, shards: int = 2, rename=True,
                   extras=("Wan2.2_VAE.pth",)) -> str:
  """An official-layout directory: config.json, `shards` safetensors shards + index.json, and `extras`
  (junk bytes named like the official pickles: opening one would fail)."""
  from safetensors.numpy import save_file  # noqa: PLC0415

  os.makedirs(path, exist_ok=True)
  named = {official_name(k) if rename else k: np.ascontiguousarray(v) for k, v in tensors.items()}
  names = sorted(named)
  weight_map = {}
  for i in range(shards):
    file = f"diffusion_pytorch_model-{i + 1:05d}-of-{shards:05d}.safetensors"
    part = {n: named[n] for n in names[i::shards]}
    save_file(part, os.path.join(path, file))
    weight_map.update({n: file for n in part})
  total = int(sum(v.nbytes for v in named.values()))
  with open(os.path.join(path, "diffusion_pytorch_model.safetensors.index.json"), "w") as f:
    json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f)
  with open(os.path.join(path, "config.json"), "w") as f:
    json.dump(config, f)
  for extra in extras:
    with open(os.path.join(path, extra), "wb") as f:
      f.write(b"not a pickle")
  return str(path)


def flat(params) -> dict[str, np.ndarray]:
  from flax import nnx  # noqa: PLC0415

  return {".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(params)}


def assert_same_params(a, b):
  fa, fb = flat(a), flat(b)
  assert sorted(fa) == sorted(fb)
  for k in fa:
    assert fa[k].dtype == fb[k].dtype, k
    np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
