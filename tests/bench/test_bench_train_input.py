"""`python -m hydra0_jax.bench train_input`: the trainer's input path alone, on the tiny corpus."""

from __future__ import annotations

import json

import numpy as np
import tiny_run

from hydra0_jax.bench import train_input
from hydra0_jax.data import layout


def test_train_input_times_the_stages_of_the_trainers_input_path(tiny_corpus, tmp_path, capsys):
  # batch 8: the test process has 8 fake CPU devices (conftest), and the batch divides over them
  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "corpus")
  config = tiny_run.write_config(tmp_path / "config.py", tmp_path / "run", root, {"data.batch_size": 8})
  line = train_input.run([
      "--config", config, "--batches", "3", "--warm-epochs", "1"])
  assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == line
  c = line["config"]
  assert c["batch"] == c["local_batch"] == 8 and c["windows"] > 0 and c["warm_batches"] >= 2
  # the three stages add up to each batch's total (one clock), every one of them measured
  for stage in ("next_batch", "host_inputs", "device_put"):
    assert 0 <= line[stage]["min_s"] <= line[stage]["median_s"] <= line[stage]["max_s"]
  assert line["max_s"] >= max(line[s]["min_s"] for s in ("next_batch", "host_inputs", "device_put"))
  assert np.isclose(line["steps_per_s"] * 8, line["samples_per_s"])
  # the batch's bytes hold at least its uint8 video: batch x window frames x the corpus's frame size
  width, height = layout.read_manifest(root).resolution
  from hydra0_jax.train.config import from_file  # noqa: PLC0415

  frames = int(from_file(config).data.window)
  assert line["batch_bytes"] >= 8 * frames * height * width * 3


def test_pipeline_only_times_the_wait_alone(tiny_corpus, tmp_path, capsys):
  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "corpus")
  config = tiny_run.write_config(tmp_path / "config.py", tmp_path / "run", root, {"data.batch_size": 8})
  line = train_input.run(["--config", config, "--batches", "2", "--warm-epochs", "0", "--pipeline-only"])
  assert line["config"]["pipeline_only"] and line["host_inputs"]["max_s"] < 1e-3 and line["device_put"]["max_s"] < 1e-3
  assert line["next_batch"]["max_s"] <= line["max_s"]
