"""`python -m hydra0_jax.convert` (in-process `main(argv)`): round trips through the Orbax output for one
and two experts and a VAE, errors that name the tensor / field, unused tensors listed, atomic output
and overwrite refusal, bf16 storage, and the peak host memory of a conversion (a fresh process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import convert_helpers as helpers
from hydra0_jax import frozen as frozen_lib
from hydra0_jax.convert import export, load_pretrained
from hydra0_jax.convert.__main__ import main
from hydra0_jax.models import dit

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


@pytest.fixture(scope="module")
def model():
  return helpers.tiny_model()


@pytest.fixture(scope="module")
def official(model, tmp_path_factory):
  return helpers.write_official(tmp_path_factory.mktemp("src") / "official", helpers.state_dict(model),
                                helpers.official_config(model))


def _convert(source, target, *extra, model="auto"):
  return main(["--from", str(source), "--to", str(target), "--model", model, "--quiet", *extra])


def test_round_trip_one_expert(official, tmp_path, capsys):
  out = tmp_path / "out"
  record = _convert(official, out)
  printed = capsys.readouterr().out
  assert "skipped (pickle files are never loaded): Wan2.2_VAE.pth" in printed and f"wrote {out}" in printed
  manifest = json.loads((out / export.MANIFEST).read_text())
  assert manifest == json.loads(json.dumps(record))
  assert (manifest["kind"], manifest["layout"], manifest["unused"], manifest["skipped"]) == (
      "dit", "official", [], ["Wan2.2_VAE.pth"])
  assert sorted(os.listdir(out)) == [export.BACKBONE, export.MANIFEST] and not os.path.exists(f"{out}.tmp")
  config, params = load_pretrained(out)
  want_config, want = load_pretrained(official)
  assert config == want_config
  helpers.assert_same_params(params, want)
  # The backbone/ folder is frozen_lib.save_frozen's layout: restore_frozen reads it as well.
  frozen = frozen_lib.restore_frozen(out / export.BACKBONE, dit.abstract_params(config))
  helpers.assert_same_params(frozen, want)
  # Overrides as for the other sources; another param_dtype is cast on load.
  tuned, half = load_pretrained(out, text_len=8, param_dtype="bfloat16")
  assert tuned.text_len == 8 and {v.dtype.name for v in helpers.flat(half).values()} == {"bfloat16"}


def test_round_trip_two_experts_and_bf16(tmp_path):
  for name, seed in (("high_noise_model", 0), ("low_noise_model", 1)):
    m = helpers.tiny_model(seed)
    helpers.write_official(tmp_path / "src" / name, helpers.state_dict(m), helpers.official_config(m, "i2v"))
  out = tmp_path / "out"
  record = _convert(tmp_path / "src", out, "--dtype", "bfloat16")
  assert record["experts"] == ["high", "low"] and record["boundary"] == 900.0
  assert record["skipped"] == ["high_noise_model/Wan2.2_VAE.pth", "low_noise_model/Wan2.2_VAE.pth"]
  config, params = load_pretrained(out)
  want_config, want = load_pretrained(tmp_path / "src", param_dtype="bfloat16")
  assert config == want_config and config.experts == ("high", "low") and config.boundary == 900.0
  for name in ("high", "low"):
    helpers.assert_same_params(params[name], want[name])
    one_config, one = load_pretrained(out / name)  # an expert folder alone: what the trainer takes
    assert one_config.experts == () and one_config.param_dtype == "bfloat16"
    helpers.assert_same_params(one, want[name])
  _, low = load_pretrained(out, expert="low", param_dtype="float32")
  full = helpers.flat(load_pretrained(tmp_path / "src" / "low_noise_model")[1])
  for k, v in helpers.flat(low).items():  # bf16 on disk: equal to within its rounding
    np.testing.assert_allclose(v, full[k], rtol=2 ** -8, atol=1e-30)
  with pytest.raises(ValueError, match=r"--model ti2v-5b: experts: expected 1 \(one DiT\), got 2"):
    load_pretrained(out, model="ti2v-5b")


def test_errors_name_the_tensor_or_field(model, official, tmp_path):
  state = helpers.state_dict(model)
  config = helpers.official_config(model)
  with pytest.raises(ValueError, match=r"--model ti2v-5b: in_channels: expected 48, got 4"):
    _convert(official, tmp_path / "a", model="ti2v-5b")
  with pytest.raises(ValueError, match=r"--model i2v-a14b: experts: expected 2 \(high_noise_model/"):
    _convert(official, tmp_path / "a", model="i2v-a14b")
  big = helpers.tiny_model(in_channels=48, out_channels=48)
  wide = helpers.write_official(tmp_path / "wide", helpers.state_dict(big), helpers.official_config(big))
  with pytest.raises(ValueError, match=r"--model ti2v-5b: dim: expected 3072, got 24"):
    _convert(wide, tmp_path / "a", model="ti2v-5b")
  missing = {k: v for k, v in state.items() if k != "blocks.1.attn1.norm_k.weight"}
  source = helpers.write_official(tmp_path / "missing", missing, config)
  with pytest.raises(ValueError, match=r"missing source tensors \(1\).*blocks\.1\.self_attn\.norm_k\.weight"):
    _convert(source, tmp_path / "a")
  wrong = {**state, "blocks.0.ffn.net.2.weight": np.zeros((24, 31), np.float32)}
  source = helpers.write_official(tmp_path / "wrong", wrong, config)
  with pytest.raises(ValueError, match=r"blocks\.0\.ffn\.2\.weight -> blocks\.ffn\.fc2\.kernel: expected shape "
                                       r"\(32, 24\).*got \(31, 24\)"):
    _convert(source, tmp_path / "a")
  assert not os.path.exists(tmp_path / "a") and not os.path.exists(tmp_path / "a.tmp")  # nothing left


def test_unused_tensors_are_listed(model, tmp_path, capsys):
  tensors = {**helpers.state_dict(model), "blocks.0.attn2.norm_added_k.weight": np.ones(24, np.float32),
             "blocks.2.attn1.to_q.weight": np.ones((24, 24), np.float32)}  # CLIP branch; beyond num_layers
  source = helpers.write_official(tmp_path / "src", tensors, helpers.official_config(model))
  record = _convert(source, tmp_path / "out")
  assert record["unused"] == ["blocks.0.cross_attn.norm_k_img.weight", "blocks.2.self_attn.q.weight"]
  assert "2 unused source tensors: blocks.0.cross_attn.norm_k_img.weight, blocks.2.self_attn.q.weight" in \
      capsys.readouterr().out
  with pytest.raises(ValueError, match=r"2 unused source tensors.*\(--strict\)"):
    _convert(source, tmp_path / "strict", "--strict")
  with pytest.raises(ValueError, match="2 source tensors unused"):
    load_pretrained(source)  # the library default is strict


def test_existing_output_is_refused_unless_overwrite(official, tmp_path):
  out = tmp_path / "out"
  os.makedirs(out)
  _convert(official, out)  # an existing empty directory is fine
  with pytest.raises(FileExistsError, match=r"out: --to: expected an empty or new directory.*--overwrite"):
    _convert(official, out)
  os.makedirs(f"{out}.tmp/junk")  # left by a killed run
  _convert(official, out, "--overwrite", "--dtype", "bfloat16")
  assert json.loads((out / export.MANIFEST).read_text())["dtype"] == "bfloat16"
  assert sorted(os.listdir(tmp_path)) == ["out"]
  with pytest.raises(ValueError, match="--to: expected a directory outside --from"):
    _convert(official, os.path.join(official, "converted"))


def test_vae_round_trip(tmp_path):
  from hydra0_jax.models import vae  # noqa: PLC0415

  torch.manual_seed(0)
  tiny = vae.CONFIGS["tiny-wan2.1-vae"]
  source = diffusers.AutoencoderKLWan(base_dim=tiny.base_dim, z_dim=tiny.z_dim, dim_mult=list(tiny.dim_mult),
                                      num_res_blocks=tiny.num_res_blocks, temperal_downsample=[False, True, True])
  source.save_pretrained(tmp_path / "vae")
  (tmp_path / "vae" / "Wan2.1_VAE.pth").write_bytes(b"not a pickle")
  with pytest.raises(ValueError, match=r"--model vae2.1: base_dim: expected 96, got 8"):
    _convert(tmp_path / "vae", tmp_path / "bad", model="vae2.1")
  with pytest.raises(ValueError, match=r"--model ti2v-5b: expected a Wan DiT checkpoint, got a VAEConfig"):
    load_pretrained(tmp_path / "vae", model="ti2v-5b")
  record = _convert(tmp_path / "vae", tmp_path / "out")
  assert record["kind"] == "vae" and record["skipped"] == ["Wan2.1_VAE.pth"]
  config, params = load_pretrained(tmp_path / "out")
  want_config, want = load_pretrained(tmp_path / "vae")
  assert isinstance(config, vae.VAEConfig) and config == want_config
  helpers.assert_same_params(params, want)
  official = tmp_path / "official_download"
  os.makedirs(official)
  (official / "Wan2.1_VAE.pth").write_bytes(b"not a pickle")
  with pytest.raises(FileNotFoundError, match=r"got only \['Wan2.1_VAE.pth'\] \(a pickle: never loaded"):
    _convert(official, tmp_path / "none", model="vae2.1")


@pytest.mark.slow
def test_peak_host_memory_of_a_conversion(tmp_path):
  """A 130 MB official checkpoint converted in a fresh process: the peak RSS (VmHWM) above the
  post-import baseline stays under 1.6x the model + 128 MiB; one extra model copy would exceed it.
  Measured on 2 cores: 1.0x the model + ~105 MiB of fixed costs (the fingerprint's jit, the writer's
  chunk buffers) here, 1.07x in all at 2 GB."""
  m = helpers.tiny_model(in_channels=16, out_channels=16, heads=4, head_dim=64, ffn=1024, layers=32, text_dim=256)
  source = helpers.write_official(tmp_path / "src", helpers.state_dict(m), helpers.official_config(m), shards=3)
  del m
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  run = subprocess.run([sys.executable, os.path.join(HERE, "peak_rss.py"), "convert", source, str(tmp_path / "out")],
                       cwd=ROOT, env=env, capture_output=True, text=True, check=False, timeout=300)
  assert run.returncode == 0, run.stderr[-3000:]
  report = json.loads(run.stdout.strip().splitlines()[-1])
  assert report["model_mib"] > 120
  assert report["peak_mib"] - report["baseline_mib"] < 1.6 * report["model_mib"] + 128, report
