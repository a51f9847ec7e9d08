"""The main job on CPU (README's first command): the built-in `tiny` corpus, a small DiT trained from
scratch with the additive side-input adapter, under 10 minutes on 2 cores.

Full training (no pretrained backbone on CPU, so no LoRA: Wan's zero-initialised head would make LoRA
gradients zero; paper §2.2 LoRA-tunes pretrained backbones, see configs/small_flow.py).
"""

from hydra0_jax.train.config import base_config


def get_config():
  c = base_config()
  c.workdir = "runs/demo"
  c.data.roots = ("runs/data/tiny",)
  c.data.generate_preset = "tiny"
  c.data.generate_episodes = 32
  c.data.window = 17
  c.data.floor_px = 10.0  # the paper's 50 px floor is for 81-frame windows; these are 17 frames (16/80)
  # The static filter (p90 over *all* tracks) rejects nearly every fixed-camera window of the built-in
  # corpus: its scene is static and the robot covers < 10% of the image. The frozen-gripper filter
  # (embodiment tracks only) keeps the intent: drop windows in which the robot does not move.
  c.data.filters = ("frozen_gripper", "caption")
  # The external camera only (the paper's main setting): a wrist view moves with the robot in a way its
  # action flow does not carry (docs/architecture.md).
  c.data.cameras = ("ext0",)
  c.data.batch_size = 8
  c.model.backbone = "custom"
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 96, 256, 4, 3
  c.model.text_dim, c.model.text_len = 32, 16
  # 64 x 64 frames -> 16 x 16 x 16 DCT latents (12x compression, ~30 dB round trip), 8 x 8 tokens a frame
  c.model.codec, c.model.codec_stride, c.model.codec_channels = "dct", 4, 16
  c.model.condition = "side_input"
  # The from-scratch recipe (docs/architecture.md, docs/results.md): the network predicts each frame's change
  # from the first frame, added to the change the action flow implies (the first frame's pixels moved along
  # the tracks, then encoded: "pixel_warp"); a fresh model samples that warped first frame. The x-loss (every
  # noise level weighted alike) measured best of the 600-step variants. With "pixel_warp" instead of the
  # latent "warp" the 600-step model beats the still frame on both splits (docs/results.md, 2026-12-22).
  c.model.target, c.model.prediction, c.model.prior = "change", "sample", "pixel_warp"
  # The warp also puts a background fill where the robot left (flow/warp.py, erase): 600 steps score 27.91 / 29.93 dB
  # (val / held out) against 26.79 / 29.56 without, and +1.02 dB on 16 training windows (docs/results.md, 2026-12-25).
  c.model.warp_erase = True
  c.objective.loss_space = "sample"
  c.model.trainable = (".*",)
  c.optim.learning_rate = 3e-4
  c.optim.warmup_steps = 20
  c.train.steps = 600
  c.train.log_every = 10
  c.train.checkpoint_every = 200
  c.train.sample_every = 0
  c.eval.num_windows = 4
  # One sampler step: the sample-predicting network's estimate from pure noise, i.e. its mean prediction of
  # the change. At the demo's 600 steps it scores above 4 and 20 steps (docs/results.md: 26.5 / 26.1 /
  # 25.5 dB on val, still frame 26.0); more steps give sharper samples once a model is better trained.
  c.eval.num_steps = 1
  return c.lock()
