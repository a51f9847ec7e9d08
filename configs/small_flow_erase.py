"""Ablation of configs/small_flow.py: the pixel warp prior that also erases where the robot was
(model.warp_erase, flow/warp.py). Untrained, on 20 held-out windows of the CPU corpus, the erase prior alone
scores +0.32 dB PSNR and -0.98 px gripper EPE against the plain warp (docs/results.md, 2026-12-25); whether a
model trained on it keeps that is this config's GPU run."""

import os

from hydra0_jax.train.config import from_file


def get_config():
  c = from_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_flow.py"))
  c.workdir = "runs/small_flow_erase"
  c.model.warp_erase = True
  return c
