"""GPU experiment: the few-step student (paper §2.3 "Few-step distillation") of configs/small_causal.py.

Self-forcing DMD2 (distill/dmd.py): the student, the frozen real score and the online critic all start
from the shipped causal model's EMA parameters (`init_from = weights/small_causal`; a causal run directory works
the same) and stay causal; the student
generates each 7-latent chunk with 4 re-noising steps through its KV cache, the critic is updated 5 times
per generator update, guidance is 0 on both score branches. The student's evaluation (and `generate` on
this run) samples with those 4 steps per chunk; the teacher's 30-step evaluation is the causal run's.
Learning rates follow LongLive-2.0's DMD stage (student 1e-5, critic 2e-6, betas (0, 0.999)), scaled up
for a model trained from scratch: every weight trains here (no LoRA), so the rates are those of the
whole network.
"""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_causal.py"))
  c.workdir = "runs/small_distill"
  c.init_from = "weights/small_causal"
  c.stage = "dmd"
  c.optim.learning_rate = 2e-5
  c.optim.b1, c.optim.b2 = 0.0, 0.999
  c.optim.warmup_steps = 20
  c.optim.ema_decay = 0.99
  c.optim.clip_norm = 10.0
  c.distill.num_steps = 4
  c.distill.critic_updates = 5
  c.distill.critic_learning_rate = 4e-6
  c.optim.total_steps = c.train.steps = 2000  # iterations (critic updates): 400 generator updates
  c.train.checkpoint_every = 200
  return c.lock()
