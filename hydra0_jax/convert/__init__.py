"""Weight import from PyTorch / safetensors checkpoints (architecture.md §2 `convert/`).

`load_pretrained(path) -> (config, params)` reads a diffusers `WanTransformer3DModel` or pipeline
directory, an official Wan2.1 / Wan2.2 `WanModel` directory (two-expert A14B included), a Wan VAE
directory, a umT5 text encoder (`UMT5EncoderModel` or Wan's T5 in safetensors, convert/umt5.py), or the
output of `python -m hydra0_jax.convert --from DIR --to DIR --model NAME` (an Orbax checkpoint,
convert/export.py); see `pretrained`. No pickle (`.pth`) is ever loaded.
"""

from hydra0_jax.convert.pretrained import MODELS, load_pretrained

__all__ = ["MODELS", "load_pretrained"]
