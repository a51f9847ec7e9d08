"""The VAE benchmark on CPU at a tiny shape: one JSON line per mode, with timings and memory fields."""

from __future__ import annotations

import json

import pytest

from hydra0_jax.bench import vae as bench_vae

# One latent frame of 2 x 4 cells; 32 px tiles every 32 px: the tiled decode runs two tiles of one shape.
# XLA's backend optimisation level 0 keeps this smoke run's compiles short on CPU.
TINY = ["--config", "tiny", "--frames", "1", "--height", "32", "--width", "64", "--iters", "2",
        "--tiled", "--tile-size", "32", "--tile-stride", "32", "--compile-option", "xla_backend_optimization_level=0"]


def test_tiny_run_emits_tiled_then_whole(capsys):
  records = bench_vae.run(TINY)
  assert [(r["name"], r["config"]["mode"]) for r in records] == [("vae.decode", "tiled"), ("vae.decode", "whole")]
  for r in records:
    assert r["config"]["model"] == "tiny-wan2.2-vae" and r["config"]["dtype"] == "float32"
    assert 0 < r["min_s"] <= r["median_s"] <= r["max_s"] and r["iters"] == 2
    assert r["frames_per_s"] == pytest.approx(1 / r["median_s"])
    assert "peak_device_bytes" in r and (r["compiled_bytes"] is None or r["compiled_bytes"] > 0)
  lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
  assert [line["config"]["mode"] for line in lines] == ["tiled", "whole"]


def test_bad_arguments_are_named():
  with pytest.raises(SystemExit, match="--config expected one of"):
    bench_vae.run(["--config", "wan3-vae"])
  with pytest.raises(SystemExit, match="expected --height/--width multiples of 16"):
    bench_vae.run(["--config", "tiny", "--frames", "1", "--height", "40", "--width", "64"])
  with pytest.raises(SystemExit, match="--compile-option expected KEY=VALUE"):
    bench_vae.run(["--config", "tiny", "--compile-option", "opt"])
