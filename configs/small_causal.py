"""GPU experiment: the causal stage (paper §2.3) of configs/small_flow.py.

Starts from the trained bidirectional model (`init_from = weights/small_flow`, the shipped EMA weights of
configs/small_flow.py; a run directory of your own works the same: its EMA parameters), with a fresh
optimizer, and trains the same model with block-causal teacher forcing: the clean window rides along as
a second stream, each chunk of 7 latent frames gets its own noise level and attends to the clean chunks
before it (causal/teacher_forcing.py); attention is capped to 24 latent frames (sink chunk + window). Its
evaluation, and `python -m hydra0_jax.generate` on it, sample chunk by chunk through the KV cache
(causal/rollout.py). 81-frame windows are 21 latent frames: 3 chunks.
"""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_flow.py"))
  c.workdir = "runs/small_causal"
  c.init_from = "weights/small_flow"
  c.objective.teacher_forcing = True
  c.objective.chunk_frames = 7
  c.objective.max_frames = 24
  # The block-causal teacher-forcing mask as one unmasked attention call per query chunk over its gathered
  # visible keys (models/attention.py `chunked_attention`) instead of a dense [L, L] mask: 151 against 266 ms a
  # step of batch 32 on an H200, the same loss (docs/perf.md, 2026-12-25). Inherited by the student and the WAM.
  c.model.attention = "auto+chunks"
  c.optim.warmup_steps = 100
  c.optim.total_steps = c.train.steps = 3000
  return c
