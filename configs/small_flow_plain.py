"""Ablation of configs/small_flow.py: action flow through the side input only, without the warp prior
(model.prior = "none"): the network predicts the whole change from the first frame itself."""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_flow.py"))
  c.workdir = "runs/small_flow_plain"
  c.model.prior = "none"
  return c
