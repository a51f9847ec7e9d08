"""GPU experiment: action flow (additive side input) on the built-in `small` corpus (issue 5 item 9).

The same backbone, data and budget as configs/small_native.py, which swaps the condition for the
native-action baseline (Cosmos-Predict 2.5's relative end-effector actions), so the two runs isolate
the condition (paper §4, Table "Checkpoint evaluation"). The backbone is trained from scratch (no
pretrained Wan weights on the device), fully: LoRA needs a pretrained backbone (configs/demo.py).
81-frame windows at 224 x 128 through the DCT codec (stride 8, 48 channels: 21 x 16 x 28 x 48 latents,
16x compression; 8 x 14 tokens per latent frame after the (1, 2, 2) patch, 2352 tokens per window).
"""

from hydra0_jax.train.config import base_config


def get_config():
  c = base_config()
  c.workdir = "runs/small_flow"
  c.data.roots = ("runs/data/small",)
  c.data.generate_preset = "small"
  c.data.generate_episodes = 400
  c.data.generate_workers = 8
  c.data.window = 81
  # The static filter over *all* tracks (the paper's) rejects nearly every fixed-camera window of the
  # built-in corpus (a static scene; the robot covers < 10% of the image); the frozen-gripper filter keeps
  # the intent (drop windows in which the robot does not move). data.static_tracks = "foreground" is the
  # static filter for such scenes (embodiment + object tracks; data/windows.py).
  c.data.filters = ("frozen_gripper", "caption")
  c.data.batch_size = 8
  c.data.num_threads = 8
  c.data.prefetch = 8
  c.data.cache_gb = 8.0  # the whole small corpus' decoded windows (~5 GB for 160 episodes) stay in memory
  c.model.backbone = "custom"
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 512, 2048, 8, 8
  c.model.text_dim, c.model.text_len = 128, 32
  c.model.dtype = "bfloat16"
  c.model.attention = "auto"
  c.model.codec, c.model.codec_stride, c.model.codec_channels = "dct", 8, 48
  c.model.condition = "side_input"
  c.model.trainable = (".*",)
  c.optim.learning_rate = 2e-4
  c.optim.warmup_steps = 200
  c.optim.decay = "cosine"
  c.optim.total_steps = 6000
  c.optim.ema_decay = 0.999
  c.train.steps = 6000
  c.train.log_every = 50
  c.train.checkpoint_every = 1000
  c.train.sample_every = 2000
  c.eval.num_windows = 8
  c.eval.num_steps = 30
  return c.lock()
