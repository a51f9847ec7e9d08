"""Shipped weights (train/weights.py): one tiny run with an EMA and a bf16 frozen part, trained once through
the train CLI and exported through the weights CLI; the shards stay under the size limit (a small one, so
several are written), the folder loads back bit-exactly as the run's EMA weights cast through bf16, in
`load_run` (and a rollout) and as a new run's `init_from` at step 0; bad folders are errors naming what
differs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

import tiny_run

from hydra0_jax import checkpoint, resume
from hydra0_jax import rollout as rollout_lib
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import inference, loop, weights

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STEPS, EVERY = 4, 2
TRAINABLE = (r"^patch_embedding\.", r"(^|\.)adapters?(\.|_|$)", r"^head\.")  # the rest: a frozen bf16 base

# The shared tiny run (tests/tiny_run.py) with an EMA, a frozen bf16 part and no final samples.
SETTINGS = {"data.generate_episodes": 4, "data.window": 17, "data.floor_px": 10.0,
            "data.filters": ("frozen_gripper", "caption"), "model.codec": "pixel_shuffle", "model.codec_stride": 8,
            "model.trainable": TRAINABLE, "model.frozen_dtype": "bfloat16", "optim.warmup_steps": 1,
            "optim.learning_rate": 1e-2, "optim.ema_decay": 0.5, "train.steps": STEPS, "train.log_every": 2,
            "train.checkpoint_every": EVERY, "train.async_checkpoint": False, "eval.num_windows": 0}


@pytest.fixture(scope="module")
def shipped(tmp_path_factory, tiny_corpus):
  """{"run", "root", "weights"}: the tiny run (checkpoints at 2 and 4) and its CLI export (default limits)."""
  base = tmp_path_factory.mktemp("weights")
  run, out = base / "run", base / "weights" / "tiny"
  root = tiny_run.copy_corpus(tiny_corpus, base / "data")
  config = tiny_run.write_config(base / "config.py", run, root, SETTINGS)
  env = tiny_run.subprocess_env()
  done = subprocess.run([sys.executable, "-m", "hydra0_jax.train", f"--config={config}"], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  card = base / "card.json"
  card.write_text(json.dumps({"title": "Tiny test model", "Intended use": "Tests only.", "Training": "4 steps."}))
  done = subprocess.run([sys.executable, "-m", "hydra0_jax.train.weights", "export", "--run", str(run), "--out",
                         str(out), "--card-json", str(card)], cwd=ROOT, env=env, capture_output=True, text=True,
                        timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  assert json.loads(done.stdout)["step"] == STEPS
  return {"run": str(run), "root": str(root), "weights": str(out), "base": base}


def _bf16(x) -> np.ndarray:
  x = np.asarray(x)
  return x.astype(ml_dtypes.bfloat16).astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x


def _flat(params) -> dict:
  return {".".join(map(str, p)): np.asarray(v.get_value()) for p, v in nnx.to_flat_state(params)}


@pytest.fixture(scope="module")
def reference(shipped):
  """The run's EMA parameters as load_run gives them."""
  return inference.load_run(shipped["run"], devices=1)


def test_cli_export_writes_the_folder_and_card(shipped, reference):
  out = shipped["weights"]
  assert weights.is_weights_dir(out) and not weights.is_weights_dir(shipped["run"])
  assert sorted(os.listdir(out)) == ["config.json", "index.json", "model_card.md", "params-00000-of-00001.safetensors"]
  assert not os.path.exists(out + ".tmp")
  index = weights.read_index(out)
  assert index["step"] == STEPS and index["ema"] and index["dtype"] == "bfloat16"
  flat = _flat(reference.params)
  assert set(index["tensors"]) == set(flat) and index["parameters"] == sum(v.size for v in flat.values())
  for key, value in flat.items():  # as trained: fp32 trainable part, bf16 frozen base
    assert index["tensors"][key]["dtype"] == str(value.dtype) and index["tensors"][key]["shape"] == list(value.shape)
  assert {index["tensors"][k]["dtype"] for k in flat} == {"float32", "bfloat16"}
  stored = json.loads(open(os.path.join(out, "config.json")).read())
  assert stored == inference.read_metadata(shipped["run"], STEPS)["config"]
  card = open(os.path.join(out, "model_card.md")).read()
  assert card.startswith("# Tiny test model\n") and "## Intended use\n\nTests only." in card
  for text in (f"| step | {STEPS} (train.steps {STEPS}) |", f"{index['parameters']:,}", "EMA (optim.ema_decay 0.5)",
               "| model.condition | side_input |", "pixel_shuffle (stride 8)", "'tiny'", "| seed | 0 |",
               f"python -m hydra0_jax.train.weights export --run {shipped['run']} --out {out} --card-json"):
    assert text in card, text
  # An existing folder is refused (before the run is loaded).
  with pytest.raises(ValueError, match=r"tiny: out: expected a new folder .*existing"):
    weights.export(shipped["run"], out)


def test_small_shards_load_back_as_the_ema_weights_through_bf16(shipped, reference, tmp_path):
  limit = 256 * 1024  # a head / patch-embedding kernel of 3072 x 32 bf16 (192 KiB) each fit, not together
  out = tmp_path / "small"
  index = weights.export(shipped["run"], out, max_shard_bytes=limit, card={"Note": "sharded"})
  files = sorted(f for f in os.listdir(out) if f.endswith(".safetensors"))
  assert len(files) >= 3 and files == index["files"] == [weights.shard_name(i, len(files)) for i in range(len(files))]
  assert all(os.path.getsize(out / f) <= limit for f in files)
  assert set(index["files"]) == {e["file"] for e in index["tensors"].values()}
  config, params = weights.load(out)
  assert config.model.dim == 32 and config.optim.ema_decay == 0.5 and config.train.steps == STEPS
  with pytest.raises(AttributeError):
    config.model.dimm = 3  # locked
  got, want = _flat(params), _flat(reference.params)
  assert set(got) == set(want)
  for key in want:
    assert got[key].dtype == want[key].dtype, key
    np.testing.assert_array_equal(got[key], _bf16(want[key]), err_msg=key)
  assert any(not np.array_equal(_bf16(v), v) for v in want.values())  # the fp32 part did round
  # The EMA, not the live weights, was exported.
  live = _flat(inference.load_run(shipped["run"], use_ema=False, devices=1).params)
  assert any(not np.array_equal(_bf16(live[k]), got[k]) for k in got)


def test_limits_are_errors_and_leave_nothing(shipped, tmp_path):
  out = tmp_path / "x"
  with pytest.raises(ValueError, match=r"tensor 'adapter\.proj\.kernel' \(3076, 32\) bfloat16: expected at most "):
    weights.export(shipped["run"], out, max_shard_bytes=100 * 1024)
  with pytest.raises(ValueError, match=r"x: size: expected at most max_total_bytes"):
    weights.export(shipped["run"], out, max_total_bytes=200 * 1024)
  with pytest.raises(ValueError, match=r"max_shard_bytes: expected an integer in \[1, 16777216\]"):
    weights.export(shipped["run"], out, max_shard_bytes=17 * 2**20)
  assert sorted(os.listdir(tmp_path)) == []
  index = weights.export(shipped["run"], out, step=EVERY, use_ema=False)
  assert index["step"] == EVERY and not index["ema"]
  index = weights.export(shipped["run"], out, overwrite=True)
  assert index["step"] == STEPS and sorted(os.listdir(tmp_path)) == ["x"]


def test_load_run_of_the_folder_samples_as_the_run(shipped, reference):
  loaded = inference.load_run(shipped["weights"], devices=1)
  assert loaded.step == STEPS and loaded.config.workdir == shipped["weights"] and loaded.job.mesh.size == 1
  assert loaded.config.model.to_dict() == reference.config.model.to_dict()
  ref = jax.tree.map(lambda x: jnp.asarray(_bf16(x)), reference.params)
  assert jax.tree.structure(loaded.params) == jax.tree.structure(ref)
  for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(ref)):
    assert a.dtype == b.dtype
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  fn = rollout_lib.make_rollout(loaded.job.model, loaded.job.codec, config_lib.make_sample_settings(loaded.config,
                                                                                                    num_steps=1))
  rng = np.random.default_rng(0)
  inputs = dict(first_frame=rng.integers(0, 256, (1, 32, 32, 3), dtype=np.uint8),
                tracks_px=rng.uniform(0, 32, (1, 5, 4, 2)).astype(np.float32), visible=np.ones((1, 5, 4), bool),
                context=loaded.job.text_encoder.encode(["pick up the cube"]))
  got = np.asarray(fn(loaded.params, key=jax.random.key(0), **inputs))
  want = np.asarray(fn(ref, key=jax.random.key(0), **inputs))
  assert got.shape == (1, 5, 32, 32, 3)
  np.testing.assert_array_equal(got, want)
  with pytest.raises(ValueError, match=rf"step: expected None or the step the weights were exported at \({STEPS}\)"):
    inference.load_run(shipped["weights"], step=EVERY)
  with pytest.raises(ValueError, match=r"use_ema: the folder holds the run's EMA weights only"):
    inference.load_run(shipped["weights"], use_ema=False)


def _new_run(shipped, workdir, **model):
  c = config_lib.base_config()
  stored = weights.read_config(shipped["weights"])
  c.model.update({k: stored.model[k] for k in ("dim", "ffn_dim", "num_heads", "num_layers", "text_dim", "text_len",
                                                 "codec", "codec_stride")})
  c.model.update(model)
  c.workdir, c.init_from, c.mesh.data, c.optim.ema_decay = str(workdir), shipped["weights"], 1, 0.9
  return loop.build_job(c.lock())


def test_init_from_the_folder_starts_at_the_shipped_parameters(shipped, tmp_path):
  _, shipped_params = weights.load(shipped["weights"])
  want = _flat(shipped_params)
  for trainable, frozen_dtype in (((".*",), ""), (TRAINABLE, "bfloat16")):
    job = _new_run(shipped, tmp_path / "new", trainable=trainable, frozen_dtype=frozen_dtype)
    state, frozen, data_state, plan = loop.restore_or_init(job, str(tmp_path / "new"))
    assert (plan.source, plan.format, plan.step, data_state) == ("init", "weights", STEPS, None)
    assert int(state["step"]) == 0
    got = {**_flat(state["params"]), **_flat(frozen)} if jax.tree.leaves(frozen) else _flat(state["params"])
    assert set(got) == set(want)
    for key, value in got.items():  # the new run's dtypes (fp32 everywhere for the first), the shipped values
      np.testing.assert_array_equal(value.astype(np.float32), want[key].astype(np.float32), err_msg=key)
    assert (len(jax.tree.leaves(frozen)) > 0) == (trainable == TRAINABLE)
    for a, b in zip(jax.tree.leaves(state["ema"]), jax.tree.leaves(state["params"])):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(state["opt_state"]) if x.ndim)  # fresh Adam
  with pytest.raises(ValueError, match=r"parameter '.*' shape: expected \(.*\) \(the model's\), got \(.*\)"):
    loop.restore_or_init(_new_run(shipped, tmp_path / "wide", ffn_dim=128), str(tmp_path / "wide"))
  with pytest.raises(ValueError, match=r"tensors: expected the model's \d+ parameters, got \d+: missing none, "
                                       r"unexpected \['adapter"):
    loop.restore_or_init(_new_run(shipped, tmp_path / "none", condition="none"), str(tmp_path / "none"))
  with pytest.raises(ValueError, match=r"resume: .*start from it with init_from"):
    resume.resume_plan(tmp_path / "other", resume=shipped["weights"])
  with pytest.raises(ValueError, match=r"pretrained: .*start from it with init_from"):
    resume.resume_plan(tmp_path / "other", pretrained=shipped["weights"])


def test_damaged_folders_are_errors_naming_the_file_and_tensor(shipped, tmp_path):
  def damaged(name, edit):
    path = tmp_path / name
    shutil.copytree(shipped["weights"], path)
    index = json.loads((path / "index.json").read_text())
    edit(path, index)
    (path / "index.json").write_text(json.dumps(index))
    return path

  shape = damaged("shape", lambda p, i: i["tensors"]["head.proj.bias"].update(shape=[7]))
  with pytest.raises(ValueError, match=r"parameter 'head\.proj\.bias' shape: expected \(3072,\) \(the model's\), "
                                       r"got \(7,\) \(params-00000-of-00001\.safetensors\)"):
    weights.load(shape)
  extra = damaged("extra", lambda p, i: i["tensors"].update(bogus=dict(i["tensors"]["head.proj.bias"])))
  with pytest.raises(ValueError, match=r"missing none, unexpected \['bogus'\] \(1\)"):
    weights.load(extra)
  lost = damaged("lost", lambda p, i: i["tensors"].pop("head.proj.bias"))
  with pytest.raises(ValueError, match=r"missing \['head\.proj\.bias'\] \(1\), unexpected none"):
    weights.load(lost)
  gone = damaged("gone", lambda p, i: os.remove(p / "params-00000-of-00001.safetensors"))
  with pytest.raises(ValueError, match=r"params-00000-of-00001\.safetensors: shard: expected the file index\.json "
                                       r"lists, got no such file"):
    weights.load(gone)
  version = damaged("version", lambda p, i: i.update(version=99))
  with pytest.raises(ValueError, match=r"index\.json: version: expected 1"):
    weights.load(version)
  assert not weights.is_weights_dir(damaged("format", lambda p, i: i.update(format="other")))


def test_the_shipped_model_loads_and_rolls_out_on_cpu():
  """weights/small_flow (the model the README and `make demo` use): within the size limits of the repository,
  loads through `load_run` as the model its card names, and a one-step rollout keeps frame 0 and stays finite."""
  folder = os.path.join(ROOT, "weights", "small_flow")
  index = weights.read_index(folder)
  sizes = [os.path.getsize(os.path.join(folder, f)) for f in index["files"]]
  assert max(sizes) <= 16 * 2**20 and sum(sizes) <= 48 * 2**20 and sum(sizes) >= index["bytes"]
  loaded = inference.load_run(folder, devices=1)
  model = loaded.job.model
  assert loaded.step == index["step"] and model.prior == "pixel_warp" and model.condition == "side_input"
  assert sum(int(np.prod(np.shape(x))) for x in jax.tree.leaves(loaded.params)) == index["parameters"]
  assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(loaded.params))
  fn = rollout_lib.make_rollout(model, loaded.job.codec, config_lib.make_sample_settings(loaded.config, num_steps=1))
  rng = np.random.default_rng(0)
  frame = rng.integers(0, 256, (1, 128, 224, 3), dtype=np.uint8)
  tracks = np.broadcast_to(rng.uniform([20, 20], [200, 100], (1, 1, 6, 2)), (1, 5, 6, 2)).astype(np.float32)
  tracks = tracks + np.arange(5, dtype=np.float32)[None, :, None, None] * 2.0  # moving 2 px a frame
  out = np.asarray(fn(loaded.params, key=jax.random.key(0), first_frame=frame, tracks_px=tracks,
                      visible=np.ones((1, 5, 6), bool), context=loaded.job.text_encoder.encode(["move the arm"])))
  assert out.shape == (1, 5, 128, 224, 3) and np.isfinite(out).all()
  np.testing.assert_allclose(out[0, 0], frame[0] / 127.5 - 1.0, atol=1e-5)
