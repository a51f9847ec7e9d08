"""Weight import from PyTorch / safetensors checkpoints (DESIGN §2 `convert/`).

`load_pretrained(path) -> (config, params)` reads a diffusers-layout `WanTransformer3DModel` directory
(or a two-expert Wan2.2 pipeline directory); see `diffusers_wan`.
"""

from hydra0_jax.convert.diffusers_wan import load_pretrained

__all__ = ["load_pretrained"]
