"""GPU experiment: the world action model (paper §2.4 "Inverse mode: world action model") of
configs/small_causal.py.

Starts from the shipped causal model (`init_from = weights/small_causal`, configs/small_causal.py's EMA weights;
a causal run directory of your own works the same) and post-trains it as the
inverse model (train/wam.py): the condition is object flow only (flow mode "object", embodiment and scene
tracks dropped), and two heads read the final DiT token embeddings of the clean latents (the teacher-forced
clean stream) to predict, per latent frame, the 4 video frames' commanded joint targets (actions) and
end-effector poses + gripper (states). Trained: rank-32 LoRA on the self-attention q, k, v, o, the motion
input projection (the side-input adapter) and the heads, with L_flow + 0.1 (L_act + L_state + 0.1 L_vel) on
per-dimension normalised targets; the rest of the causal model stays frozen. The built-in corpus' widest
embodiment has 12 actuators and 2 end effectors (8 state values each): the widths below.
"""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_causal.py"))
  c.workdir = "runs/small_wam"
  c.init_from = "weights/small_causal"
  c.stage = "wam"
  c.data.probs = (0.0, 0.0, 1.0, 0.0)  # object flow only (windows without object tracks fall back to none)
  c.model.lora_rank, c.model.lora_alpha, c.model.lora_targets = 32, 32.0, "self_attn"
  c.model.trainable = (r"(^|\.)adapters?(\.|_|$)",)  # the motion input projection (side input); LoRA and heads besides
  c.wam.action, c.wam.action_dim = "joint_targets", 12
  c.wam.state, c.wam.state_dim = "ee_state", 16
  c.wam.hidden = 1024
  c.wam.head_weight, c.wam.vel_weight = 0.1, 0.1
  c.optim.learning_rate = 1e-4
  c.optim.warmup_steps = 100
  c.optim.ema_decay = 0.999
  c.optim.total_steps = c.train.steps = 3000
  c.train.checkpoint_every = 500
  c.eval.num_windows = 16
  # Evaluated under the condition it is trained for (object flow only), not the robot's own flow of the
  # configs it derives from: the first GPU run (docs/results.md, 2026-12-24) scored its video under embodiment
  # flow, which says nothing about the inverse model.
  c.eval.flow_mode = "object"
  return c.lock()
