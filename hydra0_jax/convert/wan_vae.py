"""Import Wan2.1 / Wan2.2 VAE weights into `hydra0_jax.models.vae` parameters.

Two source layouts (notes motion_conditioning.md §4.2), both rule tables over the engine of
`convert.diffusers_wan` (`Rule`, `SafetensorsDir`, `convert_tensors`; nothing is stacked, num_layers 0):

- **diffusers** `AutoencoderKLWan` (a directory with config.json + safetensors, or a pipeline directory
  with `vae/`): `encoder.conv_in`, `encoder.down_blocks.N` (Wan2.1: one flat list of residual blocks and
  resamplers; Wan2.2: `down_blocks.i.resnets.j` + `downsampler`), `mid_block.{resnets, attentions.0}`,
  `norm_out`, `conv_out`, `quant_conv`, `post_quant_conv`, `decoder.up_blocks.i.resnets.j` +
  `upsamplers.0` (Wan2.1) / `upsampler` (Wan2.2).
- **official** Wan (`Wan2.1_VAE.pth` / `Wan2.2_VAE.pth`, republished as safetensors with the same keys):
  `encoder.conv1`, `encoder.downsamples.N` (Wan2.1 flat; Wan2.2 `downsamples.i.downsamples.j`), residual
  blocks as `residual.{0,2,3,6}` (norm1, conv1, norm2, conv2) + `shortcut`, `middle.{0,1,2}`,
  `head.{0,2}`, `conv1` / `conv2` (quant / post-quant), `decoder.upsamples.N` (Wan2.1 flat: stage i's
  blocks at i (num_res_blocks + 2) + j; Wan2.2 `upsamples.i.upsamples.j`). This is the mapping of
  diffusers' `convert_vae()` / `convert_vae_22()` (scripts/convert_wan_to_diffusers.py). Its config
  is inferred from the tensors; z 16 / 48 take the Wan2_1_VAE / Wan2_2_VAE normalisation constants.

Tensors: Conv3d `(O, I, kt, kh, kw)` -> `[kt, kh, kw, I, O]`, Conv2d `(O, I, kh, kw)` -> `[kh, kw, I, O]`,
1x1 convs -> `[I, O]`, RMS gains `(C, 1, 1[, 1])` -> `[C]`.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import warnings
from typing import Mapping

import jax.numpy as jnp
import numpy as np
from flax import nnx

from hydra0_jax.convert.diffusers_wan import Rule, SafetensorsDir, convert_tensors
from hydra0_jax.models import vae

LAYOUTS = ("diffusers", "official")


def conv3d_kernel(w: np.ndarray) -> np.ndarray:
  """Conv3d weight (O, I, kt, kh, kw) -> (kt, kh, kw, I, O)."""
  return w.transpose(2, 3, 4, 1, 0) if w.ndim == 5 else w


def conv2d_kernel(w: np.ndarray) -> np.ndarray:
  """Conv2d weight (O, I, kh, kw) -> (kh, kw, I, O)."""
  return w.transpose(2, 3, 1, 0) if w.ndim == 4 else w


def pointwise_kernel(w: np.ndarray) -> np.ndarray:
  """A 1x1(x1) conv weight (O, I, 1, ...) -> (I, O); other shapes pass through to the shape check."""
  return w.reshape(w.shape[:2]).T if w.ndim >= 2 and math.prod(w.shape[2:]) == 1 else w


def gain(w: np.ndarray) -> np.ndarray:
  """RMS norm gamma (C, 1, 1[, 1]) -> (C,)."""
  return w.reshape(-1)


_TRANSFORMS = {5: conv3d_kernel, 4: conv2d_kernel, 2: pointwise_kernel}


# ---------------------------------------------------------------------------------------------------
# Rule tables: one rule per parameter of the target tree, its source name computed per layout


def _module_source(config: vae.VAEConfig, module: str, layout: str) -> str:
  """Source prefix of a target module path (dotted, without the leaf)."""
  nrb, flat21 = config.num_res_blocks, not config.is_residual
  m = re.fullmatch(r"encoder\.down_blocks\.(\d+)\.(resnets\.(\d+)|downsampler)(.*)", module)
  if m:
    i, j = int(m.group(1)), nrb if m.group(3) is None else int(m.group(3))
    kind = "resnets" if m.group(3) is not None else "downsampler"
    tail = m.group(4)
    if layout == "diffusers":
      head = f"encoder.down_blocks.{i * (nrb + 1) + j}" if flat21 else f"encoder.down_blocks.{i}.{kind}" + (
          f".{j}" if kind == "resnets" else "")
    else:
      head = f"encoder.downsamples.{i * (nrb + 1) + j}" if flat21 else f"encoder.downsamples.{i}.downsamples.{j}"
    return head + _resnet_tail(tail, layout)
  m = re.fullmatch(r"decoder\.up_blocks\.(\d+)\.(resnets\.(\d+)|upsampler)(.*)", module)
  if m:
    i, j = int(m.group(1)), nrb + 1 if m.group(3) is None else int(m.group(3))
    kind, tail = ("resnets" if m.group(3) is not None else "upsampler"), m.group(4)
    if layout == "diffusers":
      head = f"decoder.up_blocks.{i}.resnets.{j}" if kind == "resnets" else (
          f"decoder.up_blocks.{i}.upsamplers.0" if flat21 else f"decoder.up_blocks.{i}.upsampler")
    else:
      head = f"decoder.upsamples.{i * (nrb + 2) + j}" if flat21 else f"decoder.upsamples.{i}.upsamples.{j}"
    return head + _resnet_tail(tail, layout)
  m = re.fullmatch(r"(encoder|decoder)\.mid_block\.(resnets\.(\d+)|attention)(.*)", module)
  if m:
    part, tail = m.group(1), m.group(4)
    if layout == "diffusers":
      head = f"{part}.mid_block." + (f"resnets.{m.group(3)}" if m.group(3) else "attentions.0")
    else:
      head = f"{part}.middle." + (str(2 * int(m.group(3))) if m.group(3) else "1")
    return head + _resnet_tail(tail, layout)
  if layout == "diffusers":
    return module
  renames = {"encoder.conv_in": "encoder.conv1", "decoder.conv_in": "decoder.conv1",
             "encoder.norm_out": "encoder.head.0", "decoder.norm_out": "decoder.head.0",
             "encoder.conv_out": "encoder.head.2", "decoder.conv_out": "decoder.head.2",
             "quant_conv": "conv1", "post_quant_conv": "conv2"}
  if module not in renames:
    raise ValueError(f"no official-layout name for parameter module {module!r}")
  return renames[module]


def _resnet_tail(tail: str, layout: str) -> str:
  """Inside a residual block / resampler / attention: `.conv` (a resampler's 2D conv) is `resample.1`
  in both layouts; the official residual blocks are a Sequential `residual.{0,2,3,6}` + `shortcut`."""
  if tail == ".conv":
    return ".resample.1"
  if layout == "official":
    return {".norm1": ".residual.0", ".conv1": ".residual.2", ".norm2": ".residual.3",
            ".conv2": ".residual.6", ".conv_shortcut": ".shortcut"}.get(tail, tail)
  return tail


def rules(config: vae.VAEConfig, layout: str = "diffusers") -> tuple[Rule, ...]:
  """One `Rule` per parameter of `vae.abstract_params(config)` for `layout` ("diffusers" | "official")."""
  if layout not in LAYOUTS:
    raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
  table = []
  for path, var in nnx.to_flat_state(vae.abstract_params(config)):
    target = ".".join(map(str, path))
    module, leaf = target.rsplit(".", 1)
    prefix = _module_source(config, module, layout)
    if leaf == "gamma":
      table.append(Rule(f"{prefix}.gamma", target, gain))
    elif leaf == "kernel":
      table.append(Rule(f"{prefix}.weight", target, _TRANSFORMS[len(var.shape)]))
    elif leaf == "bias":
      table.append(Rule(f"{prefix}.bias", target))
    else:
      raise ValueError(f"{target}: no rule for parameter {leaf!r}")
  return tuple(table)


# ---------------------------------------------------------------------------------------------------
# Configs


def config_from_diffusers(cfg: Mapping, **overrides) -> vae.VAEConfig:
  """A `VAEConfig` from an `AutoencoderKLWan` config.json dict (plus VAEConfig field overrides)."""
  cls = cfg.get("_class_name", "AutoencoderKLWan")
  if cls != "AutoencoderKLWan":
    raise ValueError(f"config.json _class_name: expected 'AutoencoderKLWan', got {cls!r}")
  if cfg.get("attn_scales"):
    raise ValueError(f"config.json attn_scales: expected [] (no Wan VAE uses attention outside the "
                     f"middle block), got {cfg['attn_scales']!r}")
  patch = cfg.get("patch_size") or 1
  for key in ("in_channels", "out_channels"):
    if cfg.get(key, 3) != 3 * patch ** 2:
      raise ValueError(f"config.json {key}: expected 3 * patch_size^2 = {3 * patch ** 2}, got {cfg[key]!r}")
  fields = dict(base_dim=cfg.get("base_dim", 96), decoder_base_dim=cfg.get("decoder_base_dim") or 0,
                z_dim=cfg.get("z_dim", 16), dim_mult=tuple(cfg.get("dim_mult", (1, 2, 4, 4))),
                num_res_blocks=cfg.get("num_res_blocks", 2),
                temporal_downsample=tuple(cfg.get("temperal_downsample", (False, True, True))),
                is_residual=bool(cfg.get("is_residual", False)), patch_size=patch)
  z = fields["z_dim"]
  fields["latents_mean"] = tuple(cfg.get("latents_mean") or _default_constants(z)[0])
  fields["latents_std"] = tuple(cfg.get("latents_std") or _default_constants(z)[1])
  config = _named(vae.VAEConfig(**fields, **overrides))
  spatial = cfg.get("scale_factor_spatial")
  if spatial is not None and spatial != config.spatial_stride:
    raise ValueError(f"config.json scale_factor_spatial: expected {config.spatial_stride} for dim_mult "
                     f"{config.dim_mult} and patch_size {patch}, got {spatial}")
  return config


def _default_constants(z: int):
  if z == 16:
    return vae.WAN21_MEAN, vae.WAN21_STD
  if z == 48:
    return vae.WAN22_MEAN, vae.WAN22_STD
  warnings.warn(f"z_dim {z}: no published latent constants (Wan2.1 has 16 channels, Wan2.2 48); "
                f"using mean 0, std 1", stacklevel=3)
  return (0.0,) * z, (1.0,) * z


def _named(config: vae.VAEConfig) -> vae.VAEConfig:
  """The named config's name when the architecture is one of `vae.CONFIGS`."""
  for name, named in vae.CONFIGS.items():
    keys = ("base_dim", "decoder_dim", "z_dim", "dim_mult", "num_res_blocks", "temporal_downsample",
            "is_residual", "patch_size")
    if all(getattr(config, k) == getattr(named, k) for k in keys):
      return vae.dataclasses.replace(config, name=name)
  return vae.dataclasses.replace(config, name="custom")


def config_from_official(source, **overrides) -> vae.VAEConfig:
  """Infer the `VAEConfig` of an official-layout checkpoint from its tensor names and shapes."""
  names = set(source.names())
  for required in ("encoder.conv1.weight", "conv2.weight", "decoder.head.2.weight"):
    if required not in names:
      raise ValueError(f"official Wan VAE layout: expected a tensor {required!r}, not found")
  in_channels, base = source.shape("encoder.conv1.weight")[1], source.shape("encoder.conv1.weight")[0]
  patch = {3: 1, 12: 2}.get(in_channels)
  if patch is None:
    raise ValueError(f"encoder.conv1.weight: expected 3 (Wan2.1) or 12 (Wan2.2) input channels, got {in_channels}")
  residual = any(re.match(r"encoder\.downsamples\.\d+\.downsamples\.", n) for n in names)
  z = source.shape("conv2.weight")[0]
  if residual:
    stage_keys = r"encoder\.downsamples\.(\d+)\.downsamples\.(\d+)\.(residual|resample|time_conv)"
    entries = sorted({(int(m[1]), int(m[2]), m[3]) for n in names if (m := re.match(stage_keys, n))})
    num_stages = 1 + max(i for i, _, _ in entries)
    nrb = len({j for i, j, kind in entries if i == 0 and kind == "residual"})
    stage_out = [source.shape(f"encoder.downsamples.{i}.downsamples.{nrb - 1}.residual.6.weight")[0]
                 for i in range(num_stages)]
    temporal = [f"encoder.downsamples.{i}.downsamples.{nrb}.time_conv.weight" in names
                for i in range(num_stages - 1)]
  else:
    flat = sorted({(int(m[1]), m[2]) for n in names
                   if (m := re.match(r"encoder\.downsamples\.(\d+)\.(residual|resample)", n))})
    resamples = [i for i, kind in flat if kind == "resample"]
    nrb = resamples[0] if resamples else len(flat)
    num_stages = len(resamples) + 1
    stage_out = [source.shape(f"encoder.downsamples.{s * (nrb + 1) + nrb - 1}.residual.6.weight")[0]
                 for s in range(num_stages)]
    temporal = [f"encoder.downsamples.{i}.time_conv.weight" in names for i in resamples]
  mult = tuple(c // base for c in stage_out)
  decoder_dim = source.shape("decoder.head.2.weight")[1] // mult[0]
  mean, std = _default_constants(z)
  fields = dict(base_dim=base, decoder_base_dim=0 if decoder_dim == base else decoder_dim, z_dim=z,
                dim_mult=mult, num_res_blocks=nrb, temporal_downsample=tuple(temporal), is_residual=residual,
                patch_size=patch, latents_mean=mean, latents_std=std)
  return _named(vae.VAEConfig(**{**fields, **overrides}))


# ---------------------------------------------------------------------------------------------------
# Entry point


def detect_layout(names) -> str:
  """"diffusers" or "official" from the tensor names (a ValueError when neither fits)."""
  names = set(names)
  if "encoder.conv_in.weight" in names:
    return "diffusers"
  if "encoder.conv1.weight" in names:
    return "official"
  raise ValueError(f"not a Wan VAE checkpoint: expected 'encoder.conv_in.weight' (diffusers) or "
                   f"'encoder.conv1.weight' (official Wan layout), got names like {sorted(names)[:6]}")


def load_pretrained_vae(path, *, strict: bool = True, layout: str | None = None, dtype="float32",
                        compute_dtype: str | None = None) -> tuple[vae.VAEConfig, nnx.State]:
  """`(VAEConfig, params)` from a Wan VAE checkpoint.

  path: a diffusers `AutoencoderKLWan` directory (config.json + safetensors), a diffusers pipeline
    directory holding `vae/`, or an official-layout safetensors file or directory (config inferred).
  layout: "diffusers" | "official" (default: detected from the tensor names).
  dtype: storage dtype of the parameters (VAEConfig.param_dtype); compute_dtype: VAEConfig.dtype
    (default float32; "bfloat16" for speed).
  strict: unused source tensors are an error (else a warning).
  """
  path = os.fspath(path)
  if os.path.isdir(path) and not os.path.exists(os.path.join(path, "config.json")) \
      and os.path.exists(os.path.join(path, "vae", "config.json")):
    path = os.path.join(path, "vae")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no such VAE checkpoint (a diffusers AutoencoderKLWan directory or "
                            f"an official Wan VAE .safetensors file)")
  overrides = dict(param_dtype=jnp.dtype(dtype).name)
  if compute_dtype is not None:
    overrides["dtype"] = jnp.dtype(compute_dtype).name
  with tempfile.TemporaryDirectory() as scratch:
    if os.path.isfile(path):
      if not path.endswith(".safetensors"):
        raise ValueError(f"{path}: expected a .safetensors file (convert a .pth with safetensors first)")
      os.symlink(os.path.abspath(path), os.path.join(scratch, os.path.basename(path)))
      source = SafetensorsDir(scratch)
    else:
      source = SafetensorsDir(path)
    found = detect_layout(source.names())
    if layout is not None and layout != found:
      raise ValueError(f"{path}: layout {layout!r} requested, but the tensor names are of the {found!r} layout")
    if found == "diffusers":
      config_path = os.path.join(path if os.path.isdir(path) else os.path.dirname(path), "config.json")
      if not os.path.exists(config_path):
        raise FileNotFoundError(f"{config_path}: not found (a diffusers-layout VAE needs its config.json)")
      with open(config_path) as f:
        config = config_from_diffusers(json.load(f), **overrides)
    else:
      config = config_from_official(source, **overrides)
    params, unused = convert_tensors(source, rules(config, found), vae.abstract_params(config), 0)
  if unused:
    message = f"{path}: {len(unused)} source tensors unused: {unused[:12]}"
    if strict:
      raise ValueError(message + " (pass strict=False to ignore them)")
    warnings.warn(message, stacklevel=2)
  return config, params
