"""GPU experiment: the native-action baseline on the built-in `small` corpus (issue 5 item 9).

configs/small_flow.py with the condition swapped: per-frame relative 6D end-effector actions +
gripper (10 per end effector, padded to 20), pooled to latent frames, embedded by an MLP and added to
the time modulation (Cosmos-Predict 2.5's action conditioning; models/conditioning.py). Same backbone,
data and budget, so the difference between the two runs is the condition.
"""

import importlib.util
import os


def get_config():
  path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "small_flow.py")
  spec = importlib.util.spec_from_file_location("small_flow", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  c = module.get_config()
  c.workdir = "runs/small_native"
  c.model.condition = "native_action"
  return c
