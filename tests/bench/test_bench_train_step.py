"""The train-step benchmark on 8 fake CPU devices: it runs under two presets, and both give the step the
same loss (sharding is configuration: the same seed and batch, the same numbers)."""

from __future__ import annotations

import pytest

from hydra0_jax.bench import train_step

TINY = ["--config", "configs/demo.py", "--config.data.resolution=(32,32)", "--config.data.window=5",
        "--config.data.max_tracks=64", "--config.model.num_layers=1", "--config.model.dim=32",
        "--config.model.ffn_dim=64", "--config.model.num_heads=2"]


def test_train_step_bench_agrees_across_presets(capsys):
  dp = train_step.run(["--iters", "1", "--warmup", "1", *TINY, "--config.mesh.preset=dp"])
  fsdp = train_step.run(["--iters", "1", "--warmup", "1", *TINY, "--config.mesh.preset=fsdp",
                         "--config.mesh.data=1", "--config.mesh.fsdp=-1"])
  assert dp["config"]["mesh"]["data"] == 8 and fsdp["config"]["mesh"]["fsdp"] == 8
  k, h, w, _ = dp["config"]["latents"]
  assert (k, h, w) == (2, 8, 8) and dp["tokens_per_step"] == 8 * k * (h // 2) * (w // 2)
  assert dp["flops_per_step"] > 0 and dp["trained_matmul_fraction"] == 1.0 and dp["median_s"] > 0
  # Warm-up and timed steps advance the state identically on both meshes: the last losses agree.
  assert fsdp["loss"] == pytest.approx(dp["loss"], rel=1e-4)
  assert capsys.readouterr().out.count('"train.step"') == 2


def test_missing_resolution_is_named():
  with pytest.raises(SystemExit, match="data.resolution"):
    train_step.run(["--config", "configs/demo.py"])
