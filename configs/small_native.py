"""GPU experiment: the native-action baseline on the built-in `small` corpus.

configs/small_flow.py with the condition swapped: per-frame relative 6D end-effector actions +
gripper (10 per end effector, padded to 20), pooled to latent frames, embedded by an MLP and added to
the time modulation (Cosmos-Predict 2.5's action conditioning; models/conditioning.py). Same backbone,
data and budget, so the difference between the two runs is the condition.
"""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_flow.py"))
  c.workdir = "runs/small_native"
  c.model.condition = "native_action"
  c.model.prior = "none"  # no action flow to warp with; the change target and sample prediction stay (fair copy prior)
  return c
