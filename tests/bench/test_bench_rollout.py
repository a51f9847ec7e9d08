"""The sampling benchmark on CPU at a tiny shape: one JSON line per mode (the teachers and the distilled
student), and its argument checks."""

from __future__ import annotations

import numpy as np
import pytest

from hydra0_jax.bench import rollout as bench_rollout

TINY = ["--config", "tiny", "--set", "num_layers=1", "--frames", "4", "--height", "4", "--width", "4", "--steps", "2", "--student-steps", "2",
        "--chunk-frames", "2",
        "--max-frames", "4", "--tracks", "8", "--iters", "1",
        "--compile-option", "xla_backend_optimization_level=0"]  # the compiles were most of these tests' time


def test_tiny_run_emits_every_mode():
  # The causal teacher's row and the student's with the VAE (the bidirectional and plain student rows are these
  # programs' parts: the window sampler of test_rollout.py, the student's sampler without the decode).
  records = bench_rollout.run(TINY + ["--set", "in_channels=16", "--set", "out_channels=16", "--vae", "tiny-wan2.1-vae",
                                      "--modes", "causal,student_vae"])
  assert [r["config"]["mode"] for r in records] == ["causal", "student_vae"]
  assert [r["config"]["sampler"] for r in records] == ["unipc", "renoise"]
  for r in records:
    assert r["config"]["latents"] == [1, 4, 4, 4, 16] and r["config"]["tokens"] == 16
    assert 0 < r["median_s"] and r["latent_frames_per_s"] == pytest.approx(4 / r["median_s"])
    assert r["video_frames_per_s"] == pytest.approx(13 / r["median_s"])
  assert records[1]["config"]["chunk_frames"] == 2 and records[0]["config"]["overrides"]["num_layers"] == 1
  assert records[1]["chunk_s"] == pytest.approx(records[1]["median_s"] / 2)
  assert all(r["dit_flops"] > 0 and r["mfu_datasheet"] is None for r in records)  # no datasheet peak on a CPU
  assert [r["config"]["steps"] for r in records] == [2, 2] and [r["config"]["vae"] for r in records] == [
      None, "tiny-wan2.1-vae"]
  with pytest.raises(SystemExit, match=r"--modes expected a comma list of \('bidirectional', 'causal', 'student', "
                                       r"'student_vae'\)"):
    bench_rollout.run(TINY + ["--modes", "teacher"])
  with pytest.raises(SystemExit, match=r"--vae tiny-wan2.1-vae has 16 latent channels, expected the DiT's in_channels = 4"):
    bench_rollout.run(TINY + ["--modes", "student_vae", "--vae", "tiny-wan2.1-vae"])


def test_profile_traces_one_more_call_per_mode(tmp_path, capsys):
  import json

  records = bench_rollout.run(TINY + ["--modes", "student", "--warmup", "1", "--profile", str(tmp_path)])
  lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
  assert [line["name"] for line in lines] == ["rollout.sample_latents", "rollout.profile"]
  prof = lines[1]
  assert prof["config"] == records[0]["config"] and prof["trace"].startswith(str(tmp_path / "student"))
  assert prof["ops_ms_per_step"] > 0 and abs(sum(prof["kinds"].values()) - 1) < 1e-9


def test_sample_flops_count_every_call_and_the_visible_keys():
  import dataclasses

  from hydra0_jax.bench.dit import dit_flops
  from hydra0_jax.models import configs

  cfg = dataclasses.replace(configs.CONFIGS["tiny"], num_layers=2)
  # Bidirectional: one full-window call per step.
  assert bench_rollout.sample_flops(cfg, 6, 4, 4, 3) == pytest.approx(3 * dit_flops(cfg, 6, 4, 4))
  # Causal, 3 chunks of 2 under a cap of 4 frames: (steps + 1) calls per chunk over the keys the cache holds
  # for it (kv_cache.visible_length, counted here from the cache itself): 2, 4, 4 frames.
  from hydra0_jax.models import kv_cache

  cache, visible = kv_cache.init_cache(1, 1, 2, tokens_per_frame=1, chunk_frames=2, max_frames=4), []
  for c in range(3):
    cache = kv_cache.write_chunk(cache, np.ones((1, 2, 1, 2)), np.ones((1, 2, 1, 2)), c)
    visible.append(int(kv_cache.visible_length(cache, c)))
  assert visible == [2, 4, 4]
  want = sum(4 * dit_flops(cfg, 2, 4, 4, key_frames=keys) for keys in visible)
  assert bench_rollout.sample_flops(cfg, 6, 4, 4, 3, chunk_frames=2, max_frames=4) == pytest.approx(want)
  # 5 frames: the last chunk is generated (and counted) whole
  assert bench_rollout.sample_flops(cfg, 5, 4, 4, 3, chunk_frames=2, max_frames=4) == pytest.approx(want)
  # One chunk attending to itself only is the bidirectional call over that chunk, plus the recache.
  assert bench_rollout.sample_flops(cfg, 2, 4, 4, 3, chunk_frames=2, max_frames=8) == pytest.approx(
      4 * dit_flops(cfg, 2, 4, 4))
  # Longer attention costs more: the key count enters the FLOPs.
  assert dit_flops(cfg, 2, 4, 4, key_frames=6) > dit_flops(cfg, 2, 4, 4, key_frames=2)


def test_bad_arguments_are_named():
  with pytest.raises(SystemExit, match="--config expected one of"):
    bench_rollout.run(["--config", "wan9"])
  with pytest.raises(SystemExit, match="--frames expected at least 1 latent frame, got 0"):
    bench_rollout.run(["--config", "tiny", "--frames", "0"])
  with pytest.raises(SystemExit, match=r"--set expected FIELD=INT with FIELD a DiTConfig field, got 'layers=2'"):
    bench_rollout.run(["--config", "tiny", "--set", "layers=2"])
  with pytest.raises(SystemExit, match="two experts"):
    bench_rollout.run(["--config", "wan2.2-i2v-a14b"])
