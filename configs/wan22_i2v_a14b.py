"""Paper scale: Wan2.2-I2V-A14B, the high-noise expert with the motion I2V condition (paper §4.1,
appendix "Wan2.2 Implementation"; architecture.md §1.4).

The motion condition replaces latent frames >= 1 of the I2V condition by M + (1 - g) * pristine and the
mask by g; it goes to the high-noise expert only (`model.expert = "high"`: t >= 900), whose timesteps are
sampled in [900, 1000] (the expert's range); the low-noise expert keeps its pristine condition and is not
trained (models/world.py: the two-expert world model samples with both, rollout.py). Rank-64 LoRA + patch
embedding, bf16 base. The paper trains this backbone 40,000 steps on 32 H100s. Builds abstractly anywhere:
  python -m hydra0_jax.train --config configs/wan22_i2v_a14b.py --abstract 32
"""

from hydra0_jax.train.config import base_config


def get_config():
  c = base_config()
  c.workdir = "runs/wan22_i2v_a14b_high"
  c.mesh.data, c.mesh.fsdp = 1, -1
  c.mesh.preset = "fsdp"
  c.data.roots = ("data/corpus",)
  c.data.generate_preset = ""
  c.data.window = 81
  c.data.resolution = (832, 480)
  c.data.batch_size = 32
  c.model.backbone = "wan2.2-i2v-a14b"
  c.model.expert = "high"  # t in [900, 1000] for the objective (train/config.py expert_t_range)
  c.model.dtype = "bfloat16"
  c.model.param_dtype = "float32"
  c.model.frozen_dtype = "bfloat16"
  c.model.remat = "dots_with_no_batch_dims_saveable"
  c.model.condition = "i2v"
  c.model.codec = "wan2.1-vae"
  c.model.lora_rank = 64
  c.model.text_encoder = "stored"  # umT5-XXL embeddings: python -m hydra0_jax.convert.text_embeddings
  c.model.text_embeddings = "data/corpus/umt5.npz"
  c.optim.learning_rate = 1e-4
  c.optim.warmup_steps = 500
  c.train.steps = 40000
  c.train.checkpoint_every = 1000
  return c.lock()
