"""The train-step benchmark on 8 fake CPU devices: one data-parallel run gives the report's fields (the
sharded loop's equality with one device is tests/train/test_train.py's fsdp test)."""

from __future__ import annotations

import pytest

from hydra0_jax.bench import profile, train_step

TINY = ["--config", "configs/demo.py", "--config.data.resolution=(32,32)", "--config.data.window=5",
        "--config.data.max_tracks=64", "--config.model.num_layers=1", "--config.model.dim=32",
        "--config.model.ffn_dim=64", "--config.model.num_heads=2",
        "--config.train.compiler_options=('xla_backend_optimization_level=0',)"]  # tiny_run.FAST_COMPILE


def test_train_step_bench_reports_the_step_and_its_profile(capsys, tmp_path):
  trace = str(tmp_path / "trace")
  dp = train_step.run(["--iters", "1", "--warmup", "1", "--profile", trace, "--profile-steps", "2", *TINY,
                       "--config.mesh.preset=dp"])
  assert dp["config"]["mesh"]["data"] == 8
  k, h, w, _ = dp["config"]["latents"]
  assert (k, h, w) == (2, 8, 8) and dp["tokens_per_step"] == 8 * k * (h // 2) * (w // 2)
  assert dp["flops_per_step"] > 0 and dp["trained_matmul_fraction"] == 1.0 and dp["median_s"] > 0
  out = capsys.readouterr().out
  assert dp["loss"] > 0 and out.count('"train.step"') == 1 and out.count('"train.step.profile"') == 1
  # the trace's op events add up: every op in one kind, the shares sum to one, ranked by time
  summary = profile.summarise(trace, steps=2)
  assert summary["ops_ms_per_step"] > 0 and abs(sum(summary["kinds"].values()) - 1) < 1e-9
  times = [op["ms_per_step"] for op in summary["top"]]
  assert times == sorted(times, reverse=True) and all(op["kind"] in profile.KINDS for op in summary["top"])
  (tmp_path / "empty").mkdir()
  with pytest.raises(ValueError, match="xplane"):
    profile.summarise(str(tmp_path / "empty"))


def test_profile_kinds_of_op_names():
  assert profile.kind_of("cublas-gemm.3") == profile.kind_of("dot.12") == "matmul"
  assert profile.kind_of("custom-call.7", 'custom_call_target="__cudnn$fmhaSoftmax"') == "attention"
  assert profile.kind_of("fusion.41") == profile.kind_of("loop_add_fusion") == "fusion"
  assert profile.kind_of("all-reduce.2") == "collective" and profile.kind_of("copy.5") == "copy"
  assert profile.kind_of("custom-call.9", 'custom_call_target="__cublas$lt$matmul"') == "matmul"
  assert profile.kind_of("rng-bit-generator") == "other"
  # kernel names of an H200 trace (GPU stream lines: one event per kernel, CUDA-graph nodes included)
  assert profile.kind_of("nvjet_sm90_tss_192x96_64x5_1x2_h_bz_NTT") == profile.kind_of("gemm_fusion_dot_113") == "matmul"
  assert profile.kind_of("cudnn_generated_fort_native_sdpa_sm90_flash_bprop_wgmma_f16_knob_26_64") == "attention"
  assert profile.kind_of("memcpy128") == "copy" and profile.kind_of("loop_transpose_fusion_4") == "fusion"


def test_profile_reads_gpu_stream_lines_when_there_is_no_xla_ops_line():
  from types import SimpleNamespace as NS

  stream = NS(name="Stream #14(Memset,Compute)", events=[])
  host = NS(name="tf_XLACpu/1", events=[])
  data = NS(planes=[NS(name="/device:GPU:0", lines=[stream]), NS(name="/host:CPU", lines=[host])])
  assert [ln for _, ln in profile._op_lines(data)] == [stream]  # noqa: SLF001
  xla_ops = NS(name="XLA Ops", events=[])
  data.planes[0].lines.append(xla_ops)
  assert [ln for _, ln in profile._op_lines(data)] == [xla_ops]  # noqa: SLF001


def test_stored_resolution_is_the_preset_size_or_named():
  from hydra0_jax.data.synth.generate import get_preset

  c = train_step._load_config(["--config", "configs/demo.py"])  # resolution (): the stored one
  preset = get_preset(c.data.generate_preset)
  k, h, w, _ = train_step.latent_grid(c)
  stride = int(c.model.codec_stride)
  assert (h, w) == (preset.height // stride, preset.width // stride)
  c = train_step._load_config(["--config", "configs/demo.py", "--config.data.generate_preset="])
  with pytest.raises(SystemExit, match="data.resolution"):
    train_step.latent_grid(c)


def test_teacher_forcing_keys_per_query_frame():
  from hydra0_jax.bench.dit import dit_flops, teacher_forcing_key_frames
  from hydra0_jax.models import configs

  # No cap, K = n chunks of c: clean chunk i sees (i + 1) c clean frames, noisy chunk i sees i c clean frames
  # and its own c: both (i + 1) c, so the mean over chunks is c (n + 1) / 2.
  for n, c in ((1, 7), (3, 7), (4, 2)):
    assert teacher_forcing_key_frames(n * c, c) == c * (n + 1) / 2
  # Cap 14 = sink chunk + one chunk: every chunk after the first sees 14 frames, the first 7: 49 / 4.
  assert teacher_forcing_key_frames(28, 7, 14) == (7 + 14 + 14 + 14) / 4
  # The two streams' forward: twice the tokens of the one-stream window, each query with those keys.
  cfg = configs.CONFIGS["tiny"]
  one, two = dit_flops(cfg, 21, 8, 8), dit_flops(cfg, 42, 8, 8, key_frames=teacher_forcing_key_frames(21, 7))
  assert 2 * one * (14 / 21) < two < 2 * one


def test_train_step_bench_refuses_the_world_action_model_stage():
  # Its step needs action / state targets, which the synthetic batch does not make. (The stage "dmd" path was
  # run by hand, docs/perf.md 2026-12-24; a test of it compiles a DMD iteration, ~45 s of the CI's budget.)
  with pytest.raises(ValueError, match="stage 'wam'"):
    train_step.run(["--iters", "1", *TINY, "--config.stage=wam"])
