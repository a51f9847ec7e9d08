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
the decoded change is added to the observed first frame (rollout.decode); with model.prior = "pixel_warp" the
predicted change is added to the change the action flow implies (the first frame's pixels moved along the
tracks, then encoded: flow/warp.py), so a fresh model already moves the robot. The shipped weights/small_flow
are this config's run at 2250 steps (docs/results.md, 2026-12-22). 20.5 M parameters (384 wide,
8 blocks): the EMA weights fit the 48 MiB of bf16 safetensors that weights/ ships.
"""

from hydra0_jax.train.config import base_config


def get_config():
  c = base_config()
  c.workdir = "runs/small_flow"
  c.data.roots = ("runs/data/small",)
  c.data.generate_preset = "small"
  # 200 episodes (2 external cameras each: ~260 training windows of the training embodiments) were learnt by
  # heart: after 3400 steps of batch 32 the flow model scored 29.5 dB on training windows against 24.3 for the
  # still frame, and 24.0 against 24.9 on val (docs/results.md, 2026-12-22). More episodes are the next lever.
  c.data.generate_episodes = 1000
  c.data.generate_workers = 8
  # No wrist camera (the runs read the external ones, below): a third less rendering, the same external streams.
  c.data.generate_wrist = False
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
  # Batch 32 with rematerialised blocks (model.remat below): 424 samples/s alone on an H200 against 266 at batch 16
  # without remat (docs/perf.md, 2026-12-22).
  c.data.batch_size = 32
  # 16 reader threads with 64 samples in flight: the input path alone then served 12 batches/s on an H200's host
  # (the pipeline 18 ms a batch, the rows' transfer 61 ms), against the trainer's 8 steps/s with 8 threads and 8
  # samples in flight (docs/perf.md, 2026-12-25). A GPU step is ~85 ms.
  c.data.num_threads = 16
  c.data.prefetch = 64
  # The decoded training windows stay in memory (~10 MB each: ~12 GB for the ~1200 of 1000 episodes), so later
  # epochs skip the video decode, which 8 threads could not do at the step's rate.
  c.data.cache_gb = 20.0
  c.model.backbone = "custom"
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 384, 1536, 6, 8
  c.model.text_dim, c.model.text_len = 128, 32
  c.model.dtype = "bfloat16"
  c.model.attention = "auto"
  # Recompute each block's activations in the backward pass, keeping the matmul outputs: faster than storing
  # everything at this width (the step is bound by memory traffic, not matmuls): 75.5 against 93.1 ms a step
  # at batch 32 on an H200, 7.6 against 35.6 GB (docs/perf.md).
  c.model.remat = "dots_saveable"
  c.model.codec, c.model.codec_stride, c.model.codec_channels = "dct", 8, 48
  c.model.condition = "side_input"
  c.model.target, c.model.prediction = "change", "sample"
  # The network adds to the first frame moved along the flow in pixels (flow/warp.py; configs/small_flow_plain.py:
  # nothing). The latent-space warp ("warp") does not move DCT latents right (docs/results.md, 2026-12-22).
  c.model.prior = "pixel_warp"
  c.model.trainable = (".*",)
  # The x-loss (every noise level weighted alike; objective.py) as in configs/demo.py: the one-step evaluation
  # reads the network's estimate at the highest noise level, which the v-loss's 1 / sigma^2 weights underweight.
  c.objective.loss_space = "sample"
  c.optim.learning_rate = 3e-4
  c.optim.warmup_steps = 200
  c.optim.decay = "constant"  # runs stop on a wall-clock budget (train.max_minutes), not a step count
  c.optim.ema_decay = 0.999  # warmed up: min(0.999, (1 + t) / (10 + t))
  c.train.steps = 100_000
  c.train.log_every = 50
  c.train.checkpoint_every = 1000
  c.train.sample_every = 0
  c.eval.num_windows = 64
  c.eval.train_windows = 16  # training windows beside val / held-out: the memorisation gap (train/evaluate.py)
  c.eval.num_steps = 30
  return c.lock()
