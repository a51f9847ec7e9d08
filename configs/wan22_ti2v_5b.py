"""Paper scale: Wan2.2-TI2V-5B with the side-concat adapter and rank-64 LoRA (paper §4.1, appendix
"Wan2.2 TI2V-5B Lightweight Variant"; architecture.md §1.4-1.5).

[noise 48 | M 48 | g 1] = 97 input channels (zero rows added to the pretrained patch embedding), LoRA
rank 64 on q, k, v, o and both FFN projections, the patch embedding trained; bf16 compute, fp32 LoRA
and optimizer, the frozen base stored in bf16. 81-frame windows at 480 x 832 through the Wan2.2 VAE
(21 x 30 x 52 latents, 48 channels). Needs `model.pretrained` (Wan2.2-TI2V-5B: the official or diffusers
download, or its `python -m hydra0_jax.convert` output), `model.codec_path` (the Wan2.2 VAE) and
`model.text_embeddings` to train: README "Pretrained Wan weights" lists the commands, which
tests/test_paper_path.py runs at tiny shapes; builds abstractly anywhere:
python -m hydra0_jax.train --config configs/wan22_ti2v_5b.py --abstract 8
"""

from hydra0_jax.train.config import base_config


def get_config():
  c = base_config()
  c.workdir = "runs/wan22_ti2v_5b"
  c.mesh.data, c.mesh.fsdp = 1, -1
  c.mesh.preset = "fsdp"
  c.data.roots = ("data/corpus",)
  c.data.generate_preset = ""
  c.data.window = 81
  c.data.resolution = (832, 480)
  c.data.batch_size = 32
  c.model.backbone = "wan2.2-ti2v-5b"
  c.model.dtype = "bfloat16"
  c.model.param_dtype = "float32"
  c.model.frozen_dtype = "bfloat16"
  c.model.remat = "dots_with_no_batch_dims_saveable"
  c.model.condition = "side_concat"
  c.model.codec = "wan2.2-vae"
  c.model.lora_rank = 64
  c.model.text_encoder = "stored"  # umT5-XXL embeddings: python -m hydra0_jax.convert.text_embeddings
  c.model.text_embeddings = "data/corpus/umt5.npz"
  c.optim.learning_rate = 1e-4
  c.optim.warmup_steps = 500
  c.train.steps = 40000
  c.train.checkpoint_every = 1000
  return c.lock()
