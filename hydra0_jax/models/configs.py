"""DiT configurations: the `DiTConfig` dataclass, the named model sizes and the two-expert routing.

Sizes follow Wan2.1 / Wan2.2 (notes motion_conditioning.md §3.1; paper §4.1 and appendix "Wan2.2
Implementation"). A config is frozen and hashable: it keys the cached graph of `dit.apply`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hydra0_jax.files import is_int
from hydra0_jax.models import attention

# Remat policy names -> `jax.checkpoint` policies ("none": no remat; "full": save nothing, recompute all).
REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots_saveable": jax.checkpoint_policies.dots_saveable,
    "dots_with_no_batch_dims_saveable": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
    "everything_saveable": jax.checkpoint_policies.everything_saveable,
}


@dataclasses.dataclass(frozen=True)
class DiTConfig:
  """Static description of a DiT (hashable: it keys the cached graph of `apply`).

  dim = num_heads * head_dim; patch (t, h, w); text_len: the context is zero-padded to it (512 for
  Wan); dtype: compute dtype, param_dtype: storage dtype (norms, modulation and the time path always
  compute in fp32); remat: a `REMAT_POLICIES` name; attention: an `attention.IMPLEMENTATIONS` name;
  scan_layers: `lax.scan` over the stacked blocks (False: an unrolled loop over the same stacked
  parameters, for tests and debugging); experts / boundary: two-expert models ("high" for t >=
  boundary, then "low"), on Wan's 1000-step timestep scale (the shifted t the sampler feeds in).
  """
  in_channels: int
  out_channels: int
  dim: int
  ffn_dim: int
  num_heads: int
  num_layers: int
  patch: tuple[int, int, int] = (1, 2, 2)
  text_dim: int = 4096
  text_len: int = 512
  freq_dim: int = 256
  eps: float = 1e-6
  qk_norm: bool = True
  cross_attn_norm: bool = True
  dtype: str = "bfloat16"
  param_dtype: str = "float32"
  remat: str = "none"
  attention: str = "auto"
  scan_layers: bool = True
  experts: tuple[str, ...] = ()
  boundary: float | None = None

  def __post_init__(self):
    for name in ("in_channels", "out_channels", "dim", "ffn_dim", "num_heads", "num_layers", "text_dim",
                 "text_len", "freq_dim"):
      value = getattr(self, name)
      if not is_int(value) or value < 1:
        raise ValueError(f"DiTConfig.{name}: expected a positive integer, got {value!r}")
    object.__setattr__(self, "patch", tuple(int(p) for p in self.patch))
    object.__setattr__(self, "experts", tuple(self.experts))
    if len(self.patch) != 3 or min(self.patch) < 1:
      raise ValueError(f"DiTConfig.patch: expected 3 positive sizes (t, h, w), got {self.patch}")
    if self.dim % self.num_heads:
      raise ValueError(f"DiTConfig.dim: expected a multiple of num_heads={self.num_heads}, got {self.dim}")
    if self.freq_dim % 2:
      raise ValueError(f"DiTConfig.freq_dim: expected an even number, got {self.freq_dim}")
    for name in ("dtype", "param_dtype"):
      object.__setattr__(self, name, jnp.dtype(getattr(self, name)).name)
    if self.remat not in REMAT_POLICIES:
      raise ValueError(f"DiTConfig.remat: expected one of {tuple(REMAT_POLICIES)}, got {self.remat!r}")
    if self.attention not in attention.IMPLEMENTATIONS:
      raise ValueError(f"DiTConfig.attention: expected one of {attention.IMPLEMENTATIONS}, got "
                       f"{self.attention!r}")
    if self.experts and (len(self.experts) != 2 or self.boundary is None):
      raise ValueError(f"DiTConfig.experts: expected two names (high-noise first) and a boundary, got "
                       f"experts={self.experts}, boundary={self.boundary}")

  @property
  def head_dim(self) -> int:
    return self.dim // self.num_heads

  @property
  def compute_dtype(self):
    return jnp.dtype(self.dtype)

  @property
  def storage_dtype(self):
    return jnp.dtype(self.param_dtype)


CONFIGS: dict[str, DiTConfig] = {
    # Tests: diffusers' own tiny Wan (2 heads x 12, ffn 32, 2 layers, text_dim 16), fp32, XLA attention.
    "tiny": DiTConfig(in_channels=4, out_channels=4, dim=24, ffn_dim=32, num_heads=2, num_layers=2,
                      text_dim=16, text_len=8, dtype="float32", attention="xla"),
    # Wan (notes motion_conditioning.md §3.1): umT5-XXL context (text_dim 4096, 512 tokens), bf16.
    "wan2.1-1.3b": DiTConfig(in_channels=16, out_channels=16, dim=1536, ffn_dim=8960, num_heads=12,
                             num_layers=30),
    "wan2.2-ti2v-5b": DiTConfig(in_channels=48, out_channels=48, dim=3072, ffn_dim=14336, num_heads=24,
                                num_layers=30),
    "wan2.2-i2v-a14b": DiTConfig(in_channels=36, out_channels=16, dim=5120, ffn_dim=13824, num_heads=40,
                                 num_layers=40, experts=("high", "low"), boundary=900.0),
    # "Like" Cosmos-Predict2.5-2B: a Wan-style DiT (this module, Wan's blocks and embeddings) at the
    # Cosmos 2B trunk sizes (2048 wide, 16 heads x 128, 28 blocks, 4x FFN) with 16-channel Wan2.1-VAE
    # latents and a 1024-wide text context (Cosmos' cross-attention width); ~1.9B parameters. No
    # Cosmos weight compatibility is claimed (Cosmos uses AdaLN-LoRA, learnable RoPE scaling, a
    # padding-mask channel and its own text encoder).
    "cosmos2.5-2b": DiTConfig(in_channels=16, out_channels=16, dim=2048, ffn_dim=8192, num_heads=16,
                              num_layers=28, text_dim=1024, text_len=512),
}


def need_experts(config: DiTConfig):
  if not config.experts:
    raise ValueError("config.experts: expected a two-expert config, got a single-expert one")


def expert_for(config: DiTConfig, t) -> str:
  """The expert of a concrete timestep: `experts[0]` ("high") for t >= boundary, else `experts[1]`."""
  need_experts(config)
  return config.experts[0] if float(t) >= config.boundary else config.experts[1]


def expert_index(config: DiTConfig, t) -> jax.Array:
  """Traceable `expert_for`: int32 0 (high) or 1 (low), e.g. for `jax.lax.switch` in a sampler scan."""
  need_experts(config)
  return jnp.where(jnp.asarray(t) >= config.boundary, 0, 1).astype(jnp.int32)
