"""The training system: train step (trainable/frozen split, NaN guard, per-mode metrics), the CLI end to
end with a SIGKILL mid-run and a resume that continues exactly, config errors, and the abstract memory
plan of the paper-scale configs against an independent parameter count."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import tiny_run

from hydra0_jax.models import configs as dit_configs
from hydra0_jax.models import world
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import objective as objective_lib
from hydra0_jax.train import step as step_lib
from hydra0_jax.train.loop import NonFiniteLoss, _check_finite

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FAST_COMPILE = {"xla_backend_optimization_level": 0}  # the same numerics, much faster CPU compiles


def _flat(draw, key, shape, **kwargs):
  """`draw(key, shape)` (jax.random.normal / uniform) drawn flat and reshaped: the same values (threefry is
  partitionable), but XLA's CPU compile of a random draw of rank >= 4 takes ~15 s on the 2-core machine, flat 0.4 s."""
  return draw(key, (int(np.prod(shape)),), **kwargs).reshape(shape)


TINY = dit_configs.DiTConfig(in_channels=12, out_channels=12, dim=32, ffn_dim=64, num_heads=4, num_layers=2,
                             text_dim=16, text_len=8, dtype="float32", attention="xla")


def _batch(key, b=4, k=3, n=6, action_dim=20):
  keys = jax.random.split(key, 3)
  return dict(latents=_flat(jax.random.normal, keys[0], (b, k, 4, 4, 12)),
              context=jax.random.normal(keys[1], (b, 5, 16)),
              latent_tracks=_flat(jax.random.uniform, keys[2], (b, k, n, 2), minval=-1, maxval=1),
              latent_visible=jnp.ones((b, k, n), bool), actions=jnp.zeros((b, 1 + 4 * (k - 1), action_dim)),
              mode=jnp.arange(b) % 4, dataset=jnp.zeros((b,), jnp.int32))


def _setup(condition="side_input", lora_rank=None, trainable=(".*",), ema=None, backbone=TINY):
  spec = None if lora_rank is None else world.lora.LoRASpec(rank=lora_rank, alpha=lora_rank,
                                                            targets=world.lora.BACKBONE_TARGETS)
  model = world.WorldModel(backbone, condition=condition, latent_channels=12, lora_spec=spec, trainable=trainable)
  optim = step_lib.OptimConfig(learning_rate=1e-2, warmup_steps=0, ema_decay=ema)
  tx = step_lib.make_tx(optim)
  trainable_state, frozen = step_lib.split_params(model, world.init_params(model, jax.random.key(0)))
  state = step_lib.init_state(trainable_state, tx, jax.random.key(1), ema=ema is not None)
  step = jax.jit(step_lib.make_train_step(model, objective_lib.Objective(), tx, optim), compiler_options=FAST_COMPILE)
  return model, state, frozen, step


def test_frozen_part_and_optimizer_state_follow_the_filter():
  # A pretrained-like backbone: a non-zero head, so LoRA gets gradients (Wan's zero head gives none).
  model, state, frozen, step = _setup(lora_rank=4, trainable=world.lora.DEFAULT_TRAINABLE, ema=0.15)
  frozen = nnx.from_flat_state([
      (p, v.replace(v.get_value() + 0.05 * _flat(jax.random.normal, jax.random.key(3), v.shape))
       if isinstance(v, nnx.Param) else v) for p, v in nnx.to_flat_state(frozen)])
  paths = {".".join(map(str, p)) for p, _ in nnx.to_flat_state(state["params"])}
  assert paths and all("lora" in p or p.startswith(("patch_embedding", "adapter")) for p in paths), paths
  assert not any(isinstance(v, nnx.LoRAParam) for _, v in nnx.to_flat_state(frozen))
  opt_leaves = sum(x.size for x in jax.tree.leaves(state["opt_state"]) if x.ndim)
  assert opt_leaves == 2 * world.count_params(state["params"])  # Adam's mu and nu over the trainable part only
  before = jax.tree.map(np.asarray, state["params"])
  batch = _batch(jax.random.key(4))
  ema_ref = [np.asarray(x, np.float64) for x in jax.tree.leaves(before)]
  for t in range(3):
    state, metrics = step(state, frozen, batch)
    # The warmed-up EMA, in float64: decay_t = min(0.15, (1 + t) / (10 + t)) (0.1, then capped at 0.15).
    d = min(0.15, (1 + t) / (10 + t))
    ema_ref = [d * e + (1 - d) * np.asarray(p, np.float64) for e, p in zip(ema_ref, jax.tree.leaves(state["params"]))]
  assert int(state["step"]) == 3 and bool(metrics["finite"])
  changed = [not np.allclose(a, np.asarray(b)) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(state["params"]))]
  assert any(changed)
  lora_b = [np.asarray(v) for p, v in nnx.to_flat_state(state["params"]) if str(p[-1]) == "b"]
  assert any(np.abs(b).max() > 0 for b in lora_b)  # B left zero-init: LoRA learns
  ema = jax.tree.leaves(state["ema"])
  assert all(e.shape == p.shape for e, p in zip(ema, jax.tree.leaves(state["params"])))
  for e, ref in zip(ema, ema_ref):
    np.testing.assert_allclose(np.asarray(e, np.float64), ref, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def default_setup():
  """One compiled step shared by the tests below (a compile costs ~10 s on 2 CPU cores)."""
  return _setup()


def test_loss_decreases_when_overfitting_one_batch(default_setup):
  _, state, frozen, step = default_setup
  batch = _batch(jax.random.key(5))
  # Latents a smooth function of a per-sample code: learnable, unlike white noise.
  code = jnp.linspace(-1, 1, 4)[:, None, None, None, None]
  batch["latents"] = jnp.broadcast_to(code * jnp.linspace(-1, 1, 12), batch["latents"].shape)
  losses = []
  for _ in range(40):
    state, metrics = step(state, frozen, batch)
    losses.append(float(metrics["loss"]))
  assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses


def test_per_mode_sums_match_the_per_sample_losses(default_setup):
  _, state, frozen, step = default_setup
  batch = _batch(jax.random.key(6))
  batch["mode"] = jnp.array([2, 0, 2, 3])
  _, m = step(state, frozen, batch)
  per, mode = np.asarray(m["loss_per"]), np.asarray(batch["mode"])
  for g in range(4):
    np.testing.assert_allclose(m["mode_loss_sum"][g], per[mode == g].sum(), rtol=1e-6)
    assert m["mode_count"][g] == (mode == g).sum()
  np.testing.assert_allclose(m["loss"], per.mean(), rtol=1e-6)


def test_non_finite_batch_leaves_the_state_and_names_the_episodes(default_setup):
  _, state, frozen, step = default_setup
  batch = _batch(jax.random.key(7))
  batch["latents"] = batch["latents"].at[1, 2].set(jnp.nan)
  before = jax.tree.map(np.asarray, state["params"])
  new, metrics = step(state, frozen, batch)
  assert not bool(metrics["finite"])
  for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(new["params"])):
    np.testing.assert_array_equal(a, np.asarray(b))
  info = {"episode_id": np.array(["ep1", "ep2", "ep3", "ep4"]), "camera": np.array(["ext0"] * 4),
          "window_index": np.arange(4)}
  with pytest.raises(NonFiniteLoss, match=r"step 11: .*ep1/ext0#0, ep2/ext0#1"):
    _check_finite([metrics], [info], 10)


# side_input trains in the tests above; "none" is the backbone alone (every other test trains it).
@pytest.mark.parametrize("condition", ["side_concat", "i2v", "native_action"])
def test_every_condition_trains(condition):
  channels = TINY.in_channels + (16 if condition == "i2v" else 0)
  backbone = dit_configs.DiTConfig(**{**TINY.__dict__, "in_channels": channels})
  _, state, frozen, step = _setup(condition, backbone=backbone)
  batch = _batch(jax.random.key(8))
  losses = []
  for _ in range(8):
    state, metrics = step(state, frozen, batch)
    losses.append(float(metrics["loss"]))
  assert bool(metrics["finite"]) and losses[-1] < losses[0]


def test_change_target_with_sample_prediction_is_the_v_loss_of_the_change():
  # ("change", "sample"): the diffused variable is Y = (Z_0, Z_k - Z_0), the network outputs Y_0-hat, the
  # loss is || (Y_t - Y_0-hat) / sigma - (eps - Y) ||^2 over frames 1.. . Recomputed here in float64 from the
  # network's raw output (world._network) with the same draws of sigma and eps.
  model = world.WorldModel(TINY, condition="side_input", latent_channels=12, lora_spec=None, trainable=(".*",),
                           target="change", prediction="sample")
  params = world.init_params(model, jax.random.key(0))
  noise = lambda i, shape: 0.05 * _flat(jax.random.normal, jax.random.key(i), shape)  # noqa: E731
  params = nnx.from_flat_state([(p, v.replace(v.get_value() + noise(i, v.shape))) if isinstance(v, nnx.Param)
                                else (p, v) for i, (p, v) in enumerate(nnx.to_flat_state(params))])
  batch = _batch(jax.random.key(9))
  key = jax.random.key(10)
  objective = objective_lib.Objective()
  # Jitted (fast compile): op by op, its rank-5 noise draw alone compiles for ~15 s on CPU. Both loss spaces in
  # one compile: the v-loss and the sigma^2-weighted x-loss share the draws.
  x_objective = dataclasses.replace(objective, loss_space="sample")
  loss_terms = jax.jit(lambda p, b, k: (objective_lib.loss_terms(model, objective, p, b, k)[0],
                                        objective_lib.loss_terms(model, x_objective, p, b, k)[1]["loss"]),
                       compiler_options=FAST_COMPILE)
  loss, x_loss = loss_terms(params, batch, key)

  z = np.asarray(batch["latents"], np.float64)
  y = np.concatenate([z[:, :1], z[:, 1:] - z[:, :1]], axis=1)
  k_sigma, k_eps, _ = jax.random.split(key, 3)
  sigma = np.asarray(objective_lib.training_sigmas(objective, k_sigma, 4, 3), np.float64)
  sigma[:, 0] = 0.0
  eps = np.asarray(_flat(jax.random.normal, k_eps, z.shape, dtype=jnp.float32), np.float64)  # = the objective's draw
  noisy = (1 - sigma[..., None, None, None]) * y + sigma[..., None, None, None] * eps
  cond = world.conditions(model, jnp.asarray(z, jnp.float32), batch)
  t = jnp.asarray(1000 * sigma, jnp.float32)
  network = jax.jit(lambda p, x, t, ctx, cond: world._network(model, p, x, t, ctx, cond), compiler_options=FAST_COMPILE)
  sample = np.asarray(network(params, jnp.asarray(noisy, jnp.float32), t, jnp.asarray(batch["context"]), cond),
                      np.float64)
  v = (noisy - sample) / np.maximum(sigma, 0.05)[..., None, None, None]
  expected = np.mean((v - (eps - y))[:, 1:] ** 2)
  np.testing.assert_allclose(float(loss), expected, rtol=2e-4)
  x_err = (v - (eps - y)) * np.maximum(sigma, 0.05)[..., None, None, None]
  x_expected = np.mean(x_err[:, 1:] ** 2, axis=(1, 2, 3, 4))
  np.testing.assert_allclose(np.asarray(x_loss), x_expected, rtol=2e-4)


# ------------------------------------------------------------------------------------------ the CLI

SETTINGS = {"data.max_tracks": 1024, "model.codec_stride": 8, "model.splat_impl": "dense", "train.steps": 10,
            "train.log_every": 1, "train.checkpoint_every": 4}


def _write_config(tmp_path, workdir, root, **settings) -> str:
  return tiny_run.write_config(tmp_path / f"config_{os.path.basename(workdir)}.py", workdir, root,
                               {**SETTINGS, **settings})


def _train(config, *extra, check=True, cache=None):
  cmd = [sys.executable, "-m", "hydra0_jax.train", f"--config={config}", *extra]
  return subprocess.run(cmd, cwd=ROOT, env=tiny_run.subprocess_env(cache), capture_output=True, text=True,
                        check=False, timeout=600)


def _losses(workdir) -> dict[int, float]:
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    records = [json.loads(line) for line in f]
  return {r["step"]: r["loss"] for r in records if "loss" in r}


@pytest.mark.slow
def test_cli_kill_and_resume_continue_like_an_uninterrupted_run(tmp_path, tiny_corpus):
  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "data")
  straight, killed = tmp_path / "straight", tmp_path / "killed"
  cache = tmp_path / "jax_cache"  # the three processes compile the same train step: compiled once
  run = _train(_write_config(tmp_path, straight, root), cache=cache)
  assert run.returncode == 0, run.stderr[-3000:]
  summary = json.loads((straight / "summary.json").read_text())
  assert summary["steps"] == 10
  videos = [v for k, v in summary["eval"].items() if k.endswith("/video")]
  assert videos and all(os.path.getsize(v) > 0 for v in videos), summary["eval"]
  assert all(np.isfinite(v) for k, v in summary["eval"].items() if k.endswith(("/psnr", "/ssim")))
  for split in {k.split("/")[0] for k in summary["eval"]}:  # per-window scores, their mean the headline
    windows = summary["eval"][f"{split}/psnr_windows"]
    assert len(windows) == summary["eval"][f"{split}/windows"]
    np.testing.assert_allclose(np.mean(windows), summary["eval"][f"{split}/psnr"], rtol=1e-6)
  reference = _losses(straight)
  assert sorted(reference) == list(range(1, 11))
  with open(straight / "metrics.jsonl") as f:  # every interval says how much of it waited on the input
    waits = [r["input_wait_frac"] for r in map(json.loads, f) if "loss" in r]
  assert len(waits) == 10 and all(isinstance(w, float) and 0.0 <= w <= 1.0 for w in waits)

  config = _write_config(tmp_path, killed, root, **{"eval.num_windows": 0})  # the straight run tested the eval
  proc = subprocess.Popen([sys.executable, "-m", "hydra0_jax.train", f"--config={config}"], cwd=ROOT,
                          env=tiny_run.subprocess_env(cache),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
  deadline = time.time() + 300
  while time.time() < deadline and not (killed / "checkpoints" / "4").exists():
    time.sleep(0.05)
  # Past the first committed checkpoint, before the end: kill the whole process group at once.
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  assert (killed / "checkpoints" / "4").exists()
  assert not (killed / "summary.json").exists()
  resumed = _train(config, cache=cache)
  assert resumed.returncode == 0, resumed.stderr[-3000:]
  assert "restored step" in resumed.stdout
  got = _losses(killed)
  assert sorted(got) == list(range(1, 11))  # lines after the restored step were rewritten, none missing
  for s in range(1, 11):
    np.testing.assert_allclose(got[s], reference[s], rtol=1e-5, err_msg=f"step {s}")


def test_misspelt_config_key_is_an_error(tmp_path):
  run = _train(os.path.join(ROOT, "configs", "demo.py"), "--config.model.dimm=3")
  assert run.returncode != 0
  assert "dimm" in run.stderr


def test_the_cli_stores_absolute_paths(tmp_path, monkeypatch):
  # A run started with relative paths stores them absolute (against the directory the command ran in), so that
  # generate / eval / a resume started elsewhere find the same files; unset paths stay unset.
  from hydra0_jax.train import __main__ as train_cli  # noqa: PLC0415

  c = config_lib.from_file(os.path.join(ROOT, "configs", "wan22_ti2v_5b.py"))
  monkeypatch.chdir(tmp_path)
  with c.unlocked():
    c.model.codec_path, c.resume, c.data.roots = "ckpt/vae22", "", ("data/a", str(tmp_path / "b"))
  c = train_cli.absolute_paths(c)
  assert c.workdir == str(tmp_path / "runs" / "wan22_ti2v_5b") and c.model.codec_path == str(tmp_path / "ckpt/vae22")
  assert c.model.text_embeddings == str(tmp_path / "data" / "corpus" / "umt5.npz") and c.resume == ""
  assert c.data.roots == (str(tmp_path / "data" / "a"), str(tmp_path / "b"))


def _lora_count(cfg: dit_configs.DiTConfig, rank: int) -> int:
  """Independent count: rank x (in + out) for q, k, v, o of both attentions and the two FFN layers."""
  d, f = cfg.dim, cfg.ffn_dim
  per_layer = 8 * rank * (d + d) + rank * (d + f) + rank * (f + d)
  return cfg.num_layers * per_layer


@pytest.mark.parametrize("name, devices", [("wan22_ti2v_5b", 8), ("wan22_i2v_a14b", 32)])
def test_paper_configs_build_abstractly(name, devices):
  run = _train(os.path.join(ROOT, "configs", f"{name}.py"), f"--abstract={devices}")
  assert run.returncode == 0, run.stderr[-3000:]
  report = json.loads(run.stdout)
  cfg = dit_configs.CONFIGS[report["backbone"]]
  in_channels = cfg.in_channels + (cfg.in_channels + 1 if report["condition"] == "side_concat" else 0)
  patch = 4 * in_channels * cfg.dim + cfg.dim
  assert report["trainable"]["parameters"] == _lora_count(cfg, 64) + patch
  frozen = report["frozen"]
  assert frozen["total_gib"] == pytest.approx(frozen["parameters"] * 2 / 2**30)  # the bf16 base
  assert frozen["per_device_gib"] < 1.5 * frozen["total_gib"] / devices  # fsdp shards the base
  assert report["mesh"]["fsdp"] == devices


@pytest.mark.slow
def test_train_loop_under_fsdp_matches_one_device(tmp_path, tiny_corpus):
  """The whole loop (global batches from host-local data, sharded init, jit with shardings and
  donation, checkpoint) on 8 fake CPU devices equals the same run on one device, step by step; the sharded
  run takes its video as rows (data.stack_video False: each device stacks its own)."""
  from hydra0_jax.train import loop  # noqa: PLC0415

  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "data")
  runs = {}
  for name, mesh, preset in (("one", dict(data=1), "dp"), ("fsdp", dict(data=2, fsdp=4), "fsdp")):
    c = config_lib.from_file(_write_config(tmp_path, tmp_path / name, root)).unlock()
    c.data.batch_size, c.train.steps, c.train.checkpoint_every = 8, 3, 3
    c.model.num_heads, c.model.dim, c.model.ffn_dim = 4, 32, 64
    c.mesh.data, c.mesh.fsdp, c.mesh.preset = mesh.get("data", 1), mesh.get("fsdp", 1), preset
    c.eval.num_windows = 0
    c.data.stack_video = name == "one"
    loop.run(c)
    runs[name] = _losses(tmp_path / name)
  assert sorted(runs["one"]) == [1, 2, 3]
  for s in (1, 2, 3):
    np.testing.assert_allclose(runs["fsdp"][s], runs["one"][s], rtol=2e-5, err_msg=f"step {s}")
