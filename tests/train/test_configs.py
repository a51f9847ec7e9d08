"""Every shipped config (configs/*.py) loads, and the staged ones keep their stage's invariants."""

from __future__ import annotations

import glob
import os

import pytest

from hydra0_jax.flow import sampling
from hydra0_jax.train.config import from_file

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "configs")
FILES = sorted(glob.glob(os.path.join(ROOT, "*.py")))


@pytest.mark.parametrize("path", FILES, ids=os.path.basename)
def test_config_loads(path):
  c = from_file(path)
  assert c.workdir and c.data.window > 0


def test_world_action_model_is_trained_and_evaluated_on_object_flow_alone():
  # Paper §2.4: the inverse model's condition is object flow only; evaluating it under the robot's flow (the
  # default of the configs it derives from) would score a condition it never sees in use.
  c = from_file(os.path.join(ROOT, "small_wam.py"))
  trained = {m for m, p in zip(sampling.MODE_NAMES, c.data.probs) if p > 0}
  assert c.stage == "wam" and trained == {"object"} and c.eval.flow_mode == "object"
  assert c.objective.teacher_forcing


@pytest.mark.parametrize("name", ["small_causal", "small_distill", "small_wam"])
def test_staged_configs_start_from_a_shipped_folder(name):
  # A stage's default start is a folder the repository ships (weights/NAME), so the stage runs on a fresh clone.
  c = from_file(os.path.join(ROOT, f"{name}.py"))
  folder = os.path.join(ROOT, "..", c.init_from)
  assert c.init_from.startswith("weights/") and os.path.isfile(os.path.join(folder, "index.json"))


def test_the_loop_stops_at_the_first_of_its_two_clocks():
  from hydra0_jax.train import loop
  from hydra0_jax.train.config import base_config

  c = base_config()
  assert loop._deadline(c, 1000.0) is None  # neither set: no clock
  c.train.max_minutes = 2.0
  assert loop._deadline(c, 1000.0) == 1120.0
  c.train.stop_at = 1100.0  # an absolute end before the relative one
  assert loop._deadline(c, 1000.0) == 1100.0
  c.train.stop_at = 5000.0
  assert loop._deadline(c, 1000.0) == 1120.0
  c.train.max_minutes = 0.0
  assert loop._deadline(c, 1000.0) == 5000.0
