"""`load_pretrained(path)`: one entry point for every pretrained directory, and the
source discovery `python -m hydra0_jax.convert` shares.

A directory is recognised by what it holds, in this order:
  converted  `hydra0_converted.json` (what `python -m hydra0_jax.convert` writes, convert/export.py);
  pipeline   `model_index.json` (diffusers): the DiT in `transformer/`, and with `boundary_ratio` a
             second expert in `transformer_2/` (Wan2.2-A14B: transformer = high noise, notes §4.1);
             its VAE in `vae/` when asked for a VAE (`model="vae2.1"` / `"vae2.2"`);
  experts    `high_noise_model/` and `low_noise_model/` (official Wan2.2-A14B), boundary by model_type;
  vae        `config.json` with `_class_name: "AutoencoderKLWan"`, a `.safetensors` file, or safetensors
             with a VAE's tensor names and no config.json (official layout; convert/wan_vae.py);
  umt5       `config.json` of a transformers `UMT5EncoderModel` (a pipeline's `text_encoder/` when asked
             for with `model="umt5"`), or safetensors of Wan's official T5 encoder (convert/umt5.py);
  dit        `config.json` of a diffusers `WanTransformer3DModel` or an official `WanModel`.
The tensor layout (official or diffusers names) is read off the tensor names, and must agree with the
config.json's kind. `.pth` files (pickles: the official T5 / VAE weights) are never opened; they are
listed as skipped.

Architectures for `model=` (and the CLI's `--model`), with the shapes of the released configs as
models/configs.py names them: ti2v-5b (dim 3072, 30 layers, 48 -> 48), i2v-a14b (dim 5120, 40 layers, 36 -> 16,
two experts), t2v-a14b (as i2v-a14b with 16 -> 16), t2v-1.3b (Wan2.1: dim 1536, 30 layers, 16 -> 16),
vae2.1 / vae2.2 (models/vae.py); "auto" takes whatever the source describes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings

from hydra0_jax.convert import diffusers_wan, official_wan, umt5
from hydra0_jax.models import configs as dit_configs
from hydra0_jax.models.dit import abstract_params

PIPELINE_EXPERT_DIRS = {"high": "transformer", "low": "transformer_2"}
_A14B = dit_configs.CONFIGS["wan2.2-i2v-a14b"]
DIT_MODELS = {
    "ti2v-5b": dit_configs.CONFIGS["wan2.2-ti2v-5b"],
    "i2v-a14b": _A14B,
    "t2v-a14b": dataclasses.replace(_A14B, in_channels=16, boundary=official_wan.BOUNDARIES["t2v"]),
    "t2v-1.3b": dit_configs.CONFIGS["wan2.1-1.3b"],
}
VAE_MODELS = {"vae2.1": "wan2.1-vae", "vae2.2": "wan2.2-vae"}  # models/vae.py CONFIGS names
MODELS = (*DIT_MODELS, *VAE_MODELS, "auto")
_DIT_FIELDS = ("in_channels", "out_channels", "dim", "ffn_dim", "num_heads", "num_layers", "patch", "text_dim")
_VAE_FIELDS = ("base_dim", "decoder_dim", "z_dim", "dim_mult", "num_res_blocks", "temporal_downsample",
               "is_residual", "patch_size")


@dataclasses.dataclass
class ExpertSource:
  """One DiT checkpoint directory, opened: its config and tensor index (no tensor read yet)."""
  path: str
  config: dit_configs.DiTConfig
  layout: str  # "official" | "diffusers"
  tensors: diffusers_wan.SafetensorsDir

  @property
  def rules(self):
    return official_wan.RULES[self.layout]


@dataclasses.dataclass
class DiTSource:
  """A DiT source: {expert name: ExpertSource} ({"": ...} for one expert), the boundary of two."""
  path: str
  kind: str  # "dit" | "pipeline" | "experts"
  experts: dict[str, ExpertSource]
  boundary: float | None
  skipped: list[str]  # .pth files found (never loaded)

  @property
  def config(self) -> dit_configs.DiTConfig:
    """The architecture (the first expert's), with experts / boundary for two."""
    first = next(iter(self.experts.values())).config
    if self.boundary is None:
      return first
    return dataclasses.replace(first, experts=tuple(self.experts), boundary=self.boundary)

  @property
  def layout(self) -> str:
    return next(iter(self.experts.values())).layout


def _read_config(path: str) -> dict:
  config_path = os.path.join(path, "config.json")
  if not os.path.isfile(config_path):
    raise FileNotFoundError(f"{config_path}: not found (expected a diffusers WanTransformer3DModel or an "
                            f"official WanModel directory)")
  with open(config_path) as f:
    return json.load(f)


def pth_files(path: str) -> list[str]:
  """`.pth` / `.pt` / `.bin` pickles in `path` (one level), relative names: listed, never opened."""
  return sorted(f for f in os.listdir(path) if f.endswith((".pth", ".pt", ".bin")))


def open_expert(path: str, overrides: dict) -> ExpertSource:
  cfg = _read_config(path)
  tensors = diffusers_wan.SafetensorsDir(path)
  layout = official_wan.detect_layout(tensors.names(), path)
  config_kind = "official" if official_wan.is_official_config(cfg) else "diffusers"
  if config_kind != layout:
    raise ValueError(f"{path}: tensor layout: expected {config_kind} names (config.json is a "
                     f"{'WanModel' if config_kind == 'official' else 'WanTransformer3DModel'} config), "
                     f"got {layout} names")
  where = os.path.join(path, "config.json")
  if layout == "official":
    names = set(tensors.names())
    clip = sorted(n for n in names if n.startswith("img_emb."))
    if clip:  # as config_from_diffusers refuses image_dim
      raise ValueError(f"{path}: expected no CLIP image branch (Wan2.1 I2V / FLF2V is not supported), got "
                       f"{len(clip)} img_emb.* tensors, e.g. {clip[0]}")
    config = official_wan.config_from_official(cfg, lambda n: tensors.shape(n) if n in names else None,
                                               where, **overrides)
  else:
    config = diffusers_wan.config_from_diffusers(cfg, **overrides)
  return ExpertSource(path, config, layout, tensors)


def is_vae(path: str) -> bool:
  """A Wan VAE checkpoint: an `AutoencoderKLWan` config.json, a `.safetensors` file, or a directory
  without config.json whose tensors carry a VAE's first conv (official or diffusers name)."""
  if os.path.isfile(path):
    return path.endswith(".safetensors")
  config_path = os.path.join(path, "config.json")
  if os.path.isfile(config_path):
    with open(config_path) as f:
      return json.load(f).get("_class_name") == "AutoencoderKLWan"
  if not any(f.endswith(".safetensors") for f in os.listdir(path)):
    return False
  names = set(diffusers_wan.SafetensorsDir(path).names())
  return bool(names & {"encoder.conv1.weight", "encoder.conv_in.weight"})


def vae_path(path: str) -> str:
  """The VAE checkpoint a path names: itself, or a pipeline's `vae/`; an official download whose VAE is
  only a pickle (`Wan2.2_VAE.pth`) is an error naming it (pickles are never loaded)."""
  vae_dir = os.path.join(path, "vae")
  if os.path.isdir(path) and os.path.isfile(os.path.join(path, "model_index.json")) and os.path.isdir(vae_dir):
    return vae_dir
  if is_vae(path):
    return path
  pickles = [f for f in pth_files(path) if "vae" in f.lower()] if os.path.isdir(path) else []
  if pickles:
    raise FileNotFoundError(f"{path}: expected a Wan VAE in safetensors (diffusers vae/ or official names), "
                            f"got only {pickles} (a pickle: never loaded; export its state dict with "
                            f"safetensors.torch.save_file, or use the -Diffusers repository's vae/)")
  raise FileNotFoundError(f"{path}: expected a Wan VAE checkpoint (an AutoencoderKLWan directory, a "
                          f"pipeline directory with vae/, or official-layout safetensors), got none")


def open_dit(path: str, **overrides) -> DiTSource:
  """The DiT source in `path` (module docstring); overrides: `DiTConfig` fields (a `boundary` too)."""
  path = os.fspath(path)
  boundary = overrides.pop("boundary", None)
  index = os.path.join(path, "model_index.json")
  if os.path.isfile(index):
    with open(index) as f:
      ratio = json.load(f).get("boundary_ratio")
    dirs = {e: os.path.join(path, d) for e, d in PIPELINE_EXPERT_DIRS.items()}
    if ratio is None:
      if not os.path.isdir(dirs["high"]):
        raise FileNotFoundError(f"{index}: expected the DiT in {dirs['high']}, got no such directory")
      return DiTSource(path, "pipeline", {"": open_expert(dirs["high"], overrides)}, None, pth_files(path))
    if not all(os.path.isdir(d) for d in dirs.values()):
      raise ValueError(f"{index}: boundary_ratio {ratio}: expected the experts in transformer/ and "
                       f"transformer_2/, got {sorted(os.listdir(path))}")
    experts = {e: open_expert(d, overrides) for e, d in dirs.items()}
    return _two(path, "pipeline", experts, boundary if boundary is not None else 1000.0 * float(ratio))
  dirs = {e: os.path.join(path, d) for e, d in official_wan.EXPERT_DIRS.items()}
  present = [d for d in dirs.values() if os.path.isdir(d)]
  if present and not os.path.isfile(os.path.join(path, "config.json")):
    if len(present) != 2:
      raise FileNotFoundError(f"{path}: expected both expert folders {sorted(official_wan.EXPERT_DIRS.values())}, "
                              f"got only {[os.path.basename(d) for d in present]}")
    experts = {e: open_expert(d, overrides) for e, d in dirs.items()}
    if boundary is None:
      model_type = _read_config(dirs["high"]).get("model_type")
      if model_type not in official_wan.BOUNDARIES:
        raise ValueError(f"{dirs['high']}/config.json: model_type: expected one of "
                         f"{sorted(official_wan.BOUNDARIES)} (two experts: the boundary comes from it), got "
                         f"{model_type!r}; pass boundary=")
      boundary = official_wan.BOUNDARIES[model_type]
    return _two(path, "experts", experts, boundary)
  source = DiTSource(path, "dit", {"": open_expert(path, overrides)}, None, pth_files(path))
  if boundary is not None:
    raise ValueError(f"{path}: boundary: expected none for a single-expert checkpoint, got {boundary}")
  return source


def _two(path, kind, experts, boundary) -> DiTSource:
  high, low = experts.values()
  if low.config != high.config:
    raise ValueError(f"{low.path}/config.json: expected the same architecture as {high.path}, got "
                     f"{low.config} vs {high.config}")
  skipped = pth_files(path) + [f"{os.path.basename(e.path)}/{f}" for e in experts.values() for f in pth_files(e.path)]
  return DiTSource(path, kind, experts, float(boundary), skipped)


def check_model(model: str | None, config, where: str) -> None:
  """Raises naming the first field where `config` (a DiTConfig or VAEConfig) differs from `model`."""
  if model in (None, "auto"):
    return
  if model not in MODELS:
    raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
  if model in VAE_MODELS:
    from hydra0_jax.models import vae  # noqa: PLC0415

    want, fields = vae.CONFIGS[VAE_MODELS[model]], _VAE_FIELDS
    if not isinstance(config, vae.VAEConfig):
      raise ValueError(f"{where}: --model {model}: expected a Wan VAE checkpoint, got a {type(config).__name__}")
  else:
    want, fields = DIT_MODELS[model], _DIT_FIELDS
    if not isinstance(config, dit_configs.DiTConfig):
      raise ValueError(f"{where}: --model {model}: expected a Wan DiT checkpoint, got a {type(config).__name__}")
    experts = lambda c: len(c.experts) or 1  # noqa: E731
    if experts(config) != experts(want):
      raise ValueError(f"{where}: --model {model}: experts: expected {experts(want)} ("
                       + ("high_noise_model/ + low_noise_model/, or transformer/ + transformer_2/"
                          if want.experts else "one DiT") + f"), got {experts(config)}")
    if want.experts and config.boundary != want.boundary:
      raise ValueError(f"{where}: --model {model}: boundary: expected {want.boundary}, got {config.boundary}")
  for field in fields:
    if getattr(config, field) != getattr(want, field):
      raise ValueError(f"{where}: --model {model}: {field}: expected {getattr(want, field)}, got "
                       f"{getattr(config, field)}")


def report_unused(path: str, unused: list[str], strict: bool) -> None:
  """Unused source tensors: an error when `strict`, else a warning naming them."""
  if not unused:
    return
  message = f"{path}: {len(unused)} source tensors unused: {unused[:12]}" + (" ..." if len(unused) > 12 else "")
  if strict:
    raise ValueError(message + " (pass strict=False to ignore them)")
  warnings.warn(message, stacklevel=3)


def load_expert(source: ExpertSource, *, strict: bool = True, progress=None):
  """One expert's parameters (jax arrays in the config's param_dtype, one host copy at a time)."""
  params, unused = diffusers_wan.convert_tensors(source.tensors, source.rules, abstract_params(source.config),
                                                 source.config.num_layers, progress=progress)
  report_unused(source.path, unused, strict)
  return params


def load_vae(path: str, *, strict: bool = True, model: str | None = None, param_dtype: str = "float32",
             dtype: str | None = None):
  """(VAEConfig, params) through convert/wan_vae.py, checked against `model`."""
  from hydra0_jax.convert.wan_vae import load_pretrained_vae  # noqa: PLC0415

  path = vae_path(path)
  config, params = load_pretrained_vae(path, strict=strict, dtype=param_dtype, compute_dtype=dtype)
  check_model(model, config, path)
  return config, params


def umt5_path(path: str) -> str:
  """The umT5 checkpoint a path names: a pipeline's `text_encoder/`, or the path itself."""
  text_dir = os.path.join(path, "text_encoder")
  if os.path.isdir(path) and os.path.isfile(os.path.join(path, "model_index.json")):
    if not os.path.isdir(text_dir):
      raise FileNotFoundError(f"{path}: expected the umT5 text encoder in {text_dir}, got no such directory")
    return text_dir
  return path


def expert_names(path) -> tuple[str, ...]:
  """The experts a DiT checkpoint directory holds, without reading its tensors: ("high", "low") for
  Wan2.2-A14B's two (official, diffusers or converted layout), () for a single model."""
  from hydra0_jax.convert import export  # noqa: PLC0415 (export imports this module)

  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: expected a checkpoint directory, got no such path")
  if export.is_converted(path):
    return tuple(export.read_manifest(path).get("experts") or ())
  source = open_dit(path)
  return tuple(source.experts) if source.boundary is not None else ()


def load_pretrained(path, *, strict: bool = True, model: str | None = None, expert: str | None = None,
                    **overrides):
  """`(config, params)` from any pretrained directory of the module docstring.

  DiT: `config` a `DiTConfig`, `params` one expert's `nnx.State`, or `{"high": ..., "low": ...}` with
  `config.experts == ("high", "low")` and `config.boundary` for two (`expert="high"` / `"low"` loads
  one, with a single-expert config). overrides: `DiTConfig` fields not stored in checkpoints or chosen
  per run (dtype, param_dtype, text_len, remat, attention, scan_layers; boundary); parameters come in
  param_dtype (default float32). VAE: `(VAEConfig, params)` (convert/wan_vae.py). umT5 text encoder
  (`model="umt5"`, or found by its config / tensor names): `(UMT5Config, params dict)` with overrides
  dtype / param_dtype (convert/umt5.py).
  strict: unused source tensors are an error (else a warning). model: check the architecture
  (`MODELS`; an error names the field, the expected and the actual value).
  """
  from hydra0_jax.convert import export  # noqa: PLC0415 (export imports this module)

  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: expected a checkpoint directory, got no such path")
  if export.is_converted(path):
    return export.load_converted(path, model=model, expert=expert, **overrides)
  if model == "umt5" or umt5.is_umt5(path):
    return umt5.load_umt5(umt5_path(path), strict=strict, **overrides)
  if model in VAE_MODELS or is_vae(path):
    return load_vae(path, strict=strict, model=model, **overrides)
  source = open_dit(path, **overrides)
  check_model(model, source.config, path)
  if expert is not None:
    if source.boundary is None or expert not in source.experts:
      wanted = list(source.experts) if source.boundary is not None else "none (a single-expert checkpoint)"
      raise ValueError(f"{path}: expert: expected {wanted}, got {expert!r}")
    return source.experts[expert].config, load_expert(source.experts[expert], strict=strict)
  if source.boundary is None:
    return source.config, load_expert(source.experts[""], strict=strict)
  return source.config, {name: load_expert(e, strict=strict) for name, e in source.experts.items()}
