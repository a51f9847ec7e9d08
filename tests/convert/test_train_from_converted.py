"""The trainer initialises from a converted checkpoint (`--config.model.pretrained=<converted dir>`), and
generation reads the resulting run (`python -m hydra0_jax.generate` loads trained run directories
through `train.inference.load_run`, not pretrained backbones, so a run started from the converted
backbone covers it): its frozen base is the converted backbone, bit for bit."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

import convert_helpers as helpers
from hydra0_jax.convert import load_pretrained
from hydra0_jax.convert.__main__ import main as convert
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import inference, loop

pytest.importorskip("torch")
pytest.importorskip("diffusers")


def _config(workdir, root, pretrained):
  """A tiny run (tests/train/test_train.py's CLI config) whose custom backbone is the tiny DiT below:
  dim 32 (2 heads), ffn 64, 1 layer, text 16, DCT codec -> 16 latent channels, side_input condition;
  the patch embedding and adapter train, the rest is the frozen base."""
  c = config_lib.base_config()
  c.workdir, c.data.roots = str(workdir), (str(root),)
  c.data.generate_episodes, c.data.generate_workers, c.data.batch_size = 2, 1, 2
  c.data.filters = ()  # every window of the two episodes
  c.data.max_tracks, c.data.num_threads = 1024, 1
  c.mesh.data = 1
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 32, 64, 2, 1
  c.model.text_dim, c.model.text_len, c.model.codec_stride = 16, 8, 8
  c.model.splat_impl = "dense"
  c.model.pretrained = str(pretrained)
  c.optim.warmup_steps, c.optim.learning_rate = 1, 1e-3
  c.train.steps, c.train.log_every, c.train.checkpoint_every, c.train.progress = 2, 1, 2, False
  c.eval.num_windows = 0
  return c.lock()


@pytest.mark.slow
def test_trainer_starts_from_the_converted_backbone(tmp_path):
  model = helpers.tiny_model(in_channels=16, out_channels=16, heads=2, head_dim=16, ffn=64, layers=1, text_dim=16)
  source = helpers.write_official(tmp_path / "official", helpers.state_dict(model), helpers.official_config(model))
  converted = tmp_path / "converted"
  convert(["--from", source, "--to", str(converted), "--model", "auto", "--quiet"])
  _, backbone = load_pretrained(converted)

  summary = loop.run(_config(tmp_path / "run", tmp_path / "data", converted))
  assert summary["start"] == "pretrained" and summary["steps"] == 2
  assert os.path.isdir(tmp_path / "run" / "frozen")

  loaded = inference.load_run(tmp_path / "run", devices=1)
  assert loaded.step == 2
  with pytest.raises(ValueError, match="not one expert of two"):
    inference.load_run(tmp_path / "run", devices=1, other_expert=str(converted))
  got, want = helpers.flat(loaded.params), helpers.flat(backbone)
  trained = [k for k in want if k.startswith("patch_embedding.")]
  assert trained and any(not np.array_equal(got[k], want[k]) for k in trained)  # the trainable part moved
  for k, v in want.items():
    if k not in trained:
      np.testing.assert_array_equal(got[k], v, err_msg=k)  # the frozen base is the converted one


def test_trainer_refuses_two_experts_and_another_architecture(tmp_path):
  import types  # noqa: PLC0415

  from hydra0_jax.models import configs  # noqa: PLC0415

  for name, seed in (("high_noise_model", 0), ("low_noise_model", 1)):
    m = helpers.tiny_model(seed)
    helpers.write_official(tmp_path / "src" / name, helpers.state_dict(m), helpers.official_config(m, "t2v"))
  convert(["--from", str(tmp_path / "src"), "--to", str(tmp_path / "out"), "--model", "auto", "--quiet"])
  tiny = configs.DiTConfig(in_channels=4, out_channels=4, dim=24, ffn_dim=32, num_heads=2, num_layers=2, text_dim=16)
  model = types.SimpleNamespace(backbone=tiny, expert=None)
  with pytest.raises(ValueError, match=r"expected one expert's directory .* got experts \('high', 'low'\) and no "
                                       r"model.expert"):
    loop.load_backbone(model, str(tmp_path / "out"))
  helpers.assert_same_params(loop.load_backbone(model, str(tmp_path / "out" / "low")),
                             load_pretrained(tmp_path / "src" / "low_noise_model")[1])
  # model.expert picks one expert of the whole checkpoint, converted or official; its own folder works too.
  for name, source in (("high", "high_noise_model"), ("low", "low_noise_model")):
    model.expert = name
    want = load_pretrained(tmp_path / "src" / source)[1]
    helpers.assert_same_params(loop.load_backbone(model, str(tmp_path / "out")), want)
    helpers.assert_same_params(loop.load_backbone(model, str(tmp_path / "src")), want)
    helpers.assert_same_params(loop.load_backbone(model, str(tmp_path / "out" / name)), want)
  model.expert = None
  model.backbone = configs.DiTConfig(**{**tiny.__dict__, "ffn_dim": 64})
  with pytest.raises(ValueError, match=r"expected a backbone with .*ffn_dim 64.* got .*ffn_dim 32"):
    loop.load_backbone(model, str(tmp_path / "out" / "high"))


@pytest.mark.slow
def test_a_tuned_expert_samples_with_the_pretrained_other_one(tmp_path):
  """Wan2.2-A14B's layout at a tiny size (`model.custom_boundary`): the trainer tunes the high-noise expert (LoRA)
  from the converted two-expert checkpoint (`model.pretrained` = both, `model.expert` = high); `load_run` then
  samples with both experts, the low-noise one the pretrained expert exactly, found through model.pretrained or
  given as `other_expert` (the official directory), and a rollout routes between them."""
  from hydra0_jax import rollout as rollout_lib  # noqa: PLC0415

  for name, seed in (("high_noise_model", 0), ("low_noise_model", 1)):
    m = helpers.tiny_model(seed, in_channels=36, out_channels=16, heads=2, head_dim=16, ffn=64, layers=1, text_dim=16)
    helpers.write_official(tmp_path / "src" / name, helpers.state_dict(m), helpers.official_config(m, "i2v"))
  convert(["--from", str(tmp_path / "src"), "--to", str(tmp_path / "out"), "--model", "auto", "--quiet"])
  c = _config(tmp_path / "run", tmp_path / "data", tmp_path / "out").unlock()
  c.model.condition, c.model.custom_boundary, c.model.expert, c.model.lora_rank = "i2v", 900.0, "high", 4
  summary = loop.run(c.lock())
  assert summary["start"] == "pretrained" and summary["steps"] == 2

  alone = inference._load(str(tmp_path / "run"), step=None, use_ema=True, devices=1)  # noqa: SLF001
  assert alone.job.model.expert == "high"
  low = load_pretrained(tmp_path / "out", expert="low")[1]
  for other in (None, str(tmp_path / "src")):
    both = inference.load_run(tmp_path / "run", devices=1, other_expert=other)
    assert both.job.model.two_expert and sorted(both.params) == ["high", "low"]
    helpers.assert_same_params(both.params["high"], alone.params)
    got = helpers.flat(both.params["low"])
    for k, v in helpers.flat(low).items():
      np.testing.assert_array_equal(got[k], v, err_msg=k)
    lora_b = [k for k in got if k.endswith(".lora.b")]
    assert lora_b and all(np.all(got[k] == 0) for k in lora_b)  # the other expert's LoRA is zero
  # The trained expert differs from the pretrained high one (the LoRA moved), so routing is observable.
  assert any(k.endswith(".lora.b") and np.any(v != 0) for k, v in helpers.flat(both.params["high"]).items())

  rng = np.random.default_rng(0)
  frame = rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
  tracks = rng.uniform(4, 60, (1, 17, 8, 2)).astype(np.float32)
  context = both.job.text_encoder.encode(["a tiny test"])
  settings = rollout_lib.SampleSettings(num_steps=2, sampler="euler")
  video = rollout_lib.make_rollout(both.job.model, both.job.codec, settings)(
      both.params, frame, tracks, np.ones(tracks.shape[:3], bool), context, jax.random.key(0))
  assert video.shape == (1, 17, 64, 64, 3) and np.all(np.isfinite(np.asarray(video)))
