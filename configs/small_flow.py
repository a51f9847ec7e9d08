"""GPU experiment: action flow (additive side input) on the built-in `small` corpus.

The same backbone, data and budget as configs/small_native.py, which swaps the condition for the
native-action baseline (Cosmos-Predict 2.5's relative end-effector actions), so the two runs isolate
the condition (paper §4, Table "Checkpoint evaluation"). The backbone is trained from scratch (no
pretrained Wan weights on the device), fully: LoRA needs a pretrained backbone (configs/demo.py).
81-frame windows at 224 x 128 through the DCT codec (stride 8, 48 channels: 21 x 16 x 28 x 48 latents,
16x compression, 32 dB round trip on the corpus; 8 x 14 tokens per latent frame after the (1, 2, 2)
patch, 2352 tokens per window).

The from-scratch recipe (docs/results.md): the model diffuses the change of each latent frame
from the first one and its network predicts the clean change (model.target = "change", model.prediction =
"sample"), so a fresh model predicts the first frame held still and training only has to learn motion;
the decoded change is added to the observed first frame (rollout.decode); with model.prior = "warp" the
predicted change is added to the change the action flow implies (the first frame's features carried along
the tracks), so a fresh model already moves the robot. 20.5 M parameters (384 wide,
8 blocks): the EMA weights fit the 48 MiB of bf16 safetensors that weights/ ships.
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
  # External cameras only (the paper's main setting, §3-4): a wrist camera's image moves with the robot, and
  # its action flow (the robot's own points, nearly fixed in that view) does not say how (egomotion is a
  # separate condition, flow/egomotion.py). Evaluation uses the same cameras.
  c.data.cameras = ("ext0", "ext1", "ext2")
  c.data.batch_size = 16
  c.data.num_threads = 8
  c.data.prefetch = 8
  c.data.cache_gb = 8.0  # the whole small corpus' decoded windows (~5 GB for 160 episodes) stay in memory
  c.model.backbone = "custom"
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 384, 1536, 6, 8
  c.model.text_dim, c.model.text_len = 128, 32
  c.model.dtype = "bfloat16"
  c.model.attention = "auto"
  c.model.codec, c.model.codec_stride, c.model.codec_channels = "dct", 8, 48
  c.model.condition = "side_input"
  c.model.target, c.model.prediction = "change", "sample"
  c.model.prior = "warp"  # the network adds to the flow-warped first frame (configs/small_flow_plain.py: not)
  c.model.trainable = (".*",)
  c.optim.learning_rate = 3e-4
  c.optim.warmup_steps = 200
  c.optim.decay = "constant"  # runs stop on a wall-clock budget (train.max_minutes), not a step count
  c.optim.ema_decay = 0.999  # warmed up: min(0.999, (1 + t) / (10 + t))
  c.train.steps = 100_000
  c.train.log_every = 50
  c.train.checkpoint_every = 1000
  c.train.sample_every = 0
  c.eval.num_windows = 64
  c.eval.num_steps = 30
  return c.lock()
