"""The world action model stage (train/wam.py, paper §2.4, Eq. world_action_objective): the masked losses
against numpy with random masks, the object-only condition, one train step that moves exactly the rank-r
self-attention LoRA, the motion input projection and the heads (its loss terms recomputed from a
block-causal clean forward, the deployment path of `predict`), and the stage through the CLI from a causal
run's checkpoint with a kill and a bit-equal resume."""

from __future__ import annotations

import functools
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

import tiny_run

from hydra0_jax import checkpoint
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, PADDING, SCENE
from hydra0_jax.models import action_heads, configs, lora, world
from hydra0_jax.train import __main__ as cli
from hydra0_jax.train import loop
from hydra0_jax.train import objective as objective_lib
from hydra0_jax.train import step as step_lib
from hydra0_jax.train import wam
from hydra0_jax.train.config import base_config

FAST_COMPILE = {"xla_backend_optimization_level": 0}  # the same numerics, much faster CPU compiles
# The model of the CLI run below (and of tests/causal's): the inits compile once for the three tests.
C, K, N, A, S = 16, 3, 6, 12, 16
T = 1 + 4 * (K - 1)
HEADS = action_heads.HeadsSpec(action_dim=A, state_dim=S, hidden=32)
BASE = configs.DiTConfig(in_channels=C, out_channels=C, dim=32, ffn_dim=64, num_heads=2, num_layers=1, text_dim=16,
                         text_len=8, dtype="float32", attention="auto")
MOTION_PROJECTION = (r"(^|\.)adapters?(\.|_|$)",)
MODEL = world.WorldModel(BASE, condition="side_input", latent_channels=C, heads=HEADS,
                         lora_spec=lora.LoRASpec(rank=4, alpha=4.0, targets=lora.SELF_ATTN_TARGETS),
                         trainable=MOTION_PROJECTION)
CATEGORY = np.array([EMBODIMENT, OBJECT, EMBODIMENT, OBJECT, SCENE, PADDING], np.int8)


def _numpy_huber(e, delta):
  a = np.abs(e)
  return np.where(a <= delta, 0.5 * e * e, delta * (a - 0.5 * delta))


def test_masked_huber_and_first_difference_l1_against_numpy():
  rng = np.random.default_rng(0)
  pred, target = rng.normal(size=(3, 7, 4)) * 2, rng.normal(size=(3, 7, 4))
  mask = rng.random((3, 7, 4)) < 0.6
  for delta in (1.0, 0.3):
    want = _numpy_huber(pred - target, delta)[mask].mean()
    np.testing.assert_allclose(float(wam.masked_huber(pred, target, mask, delta)), want, rtol=1e-5)
  # First differences along time, only where both slots of a consecutive pair are valid (a loop, not np.diff).
  terms = [abs((pred[b, t + 1, d] - pred[b, t, d]) - (target[b, t + 1, d] - target[b, t, d]))
           for b in range(3) for t in range(6) for d in range(4) if mask[b, t, d] and mask[b, t + 1, d]]
  np.testing.assert_allclose(float(wam.masked_diff_l1(pred, target, mask)), np.mean(terms), rtol=1e-5)
  nothing = np.zeros_like(mask)
  assert float(wam.masked_huber(pred, target, nothing)) == 0.0 == float(wam.masked_diff_l1(pred, target, nothing))


def _batch(seed=0):
  """Numpy draws (eager jax.random ops would each compile on CPU)."""
  rng = np.random.default_rng(seed)
  b, f32 = 2, np.float32
  return dict(latents=rng.normal(size=(b, K, 4, 4, C)).astype(f32), context=rng.normal(size=(b, 3, 16)).astype(f32),
              latent_tracks=rng.uniform(-0.9, 0.9, (b, K, N, 2)).astype(f32),
              latent_visible=np.broadcast_to(CATEGORY >= 0, (b, K, N)).copy(),
              category=np.broadcast_to(CATEGORY, (b, N)).copy(), mode=np.array([2, 3], np.int32),
              dataset=np.zeros((b,), np.int32), target_actions=(rng.normal(size=(b, T, A)) * 2 + 1).astype(f32),
              target_action_mask=rng.random((b, T, A)) < 0.8,
              target_states=(rng.normal(size=(b, T, S)) - 1).astype(f32), target_state_mask=rng.random((b, T, S)) < 0.8)


def test_object_only_condition_ignores_embodiment_and_scene_tracks():
  batch = _batch()
  latents = batch["latents"]
  m, g = world.conditions(MODEL, latents, wam.object_only(batch))["motion"]
  others = CATEGORY != OBJECT
  tracks, visible = batch["latent_tracks"].copy(), batch["latent_visible"].copy()
  tracks[:, :, others] += 0.3
  visible[:, 1:, others] = False
  moved = {**batch, "latent_tracks": tracks, "latent_visible": visible}
  m2, g2 = world.conditions(MODEL, latents, wam.object_only(moved))["motion"]
  np.testing.assert_array_equal(np.asarray(m2), np.asarray(m))
  np.testing.assert_array_equal(np.asarray(g2), np.asarray(g))
  # The same as a condition built from the object tracks alone; and the object tracks do move it.
  keep = np.flatnonzero(CATEGORY == OBJECT)
  alone = {"latent_tracks": batch["latent_tracks"][:, :, keep], "latent_visible": batch["latent_visible"][:, :, keep]}
  m3, _ = world.conditions(MODEL, latents, alone)["motion"]
  np.testing.assert_allclose(np.asarray(m3), np.asarray(m), rtol=1e-6, atol=1e-6)
  tracks = batch["latent_tracks"].copy()
  tracks[:, 1:, keep] += 0.3
  m4, _ = world.conditions(MODEL, latents, wam.object_only({**batch, "latent_tracks": tracks}))["motion"]
  assert not np.allclose(np.asarray(m4), np.asarray(m))


def _live(params, seed=1, scale=0.1):
  """Every parameter perturbed (zero-initialised LoRA B, adapter and head output are then live)."""
  rng = np.random.default_rng(seed)
  noisy = lambda v: jnp.asarray(np.asarray(v) + scale * rng.normal(size=v.shape).astype(np.float32))  # noqa: E731
  return nnx.from_flat_state([(p, v.replace(noisy(v.get_value()))) if isinstance(v, nnx.Param) else (p, v)
                              for p, v in nnx.to_flat_state(params)])


def test_wam_step_trains_only_self_attention_lora_motion_projection_and_heads():
  params = _live(world.init_params(MODEL, jax.random.key(0)))
  stats = dict(action_mean=np.linspace(1, -0.5, A), action_std=np.linspace(2, 0.5, A), state_mean=np.linspace(-1, 1, S),
               state_std=np.linspace(0.5, 1.5, S))
  base, heads = action_heads.split_heads(params)
  params = nnx.State({**base, action_heads.HEADS_KEY: action_heads.with_statistics(heads, stats)})
  trainable, frozen = step_lib.split_params(MODEL, params)
  names = sorted(".".join(map(str, p)) for p, _ in nnx.to_flat_state(trainable))
  expected = sorted(f"blocks.self_attn.{m}.lora.{f}" for m in "qkvo" for f in "ab")
  expected += ["adapter.proj.bias", "adapter.proj.kernel"]
  expected += sorted(p for p in (".".join(map(str, q)) for q, _ in nnx.to_flat_state(heads))
                     if not p.endswith(("_mean", "_std")))
  assert names == sorted(f"action_heads.{p}" if p.startswith(("action.", "state.")) else p for p in expected)

  objective = objective_lib.Objective(chunk_frames=1, teacher_forcing=True, max_frames=None)
  optim = step_lib.OptimConfig(learning_rate=1e-2, warmup_steps=0)
  tx = step_lib.make_tx(optim)
  state = step_lib.init_state(trainable, tx, jax.random.key(2), ema=False)
  step = jax.jit(wam.make_train_step(MODEL, objective, wam.WAMConfig(), tx, optim), compiler_options=FAST_COMPILE)
  batch = _batch()
  new, metrics = step(state, frozen, batch)
  m = {k: float(metrics[k]) for k in ("loss",) + wam.METRICS}
  assert bool(metrics["finite"])
  np.testing.assert_allclose(m["loss"], m["flow_loss"] + 0.1 * (m["act_loss"] + m["state_loss"] + 0.1 * m["vel_loss"]),
                             rtol=1e-6)

  # Only the named parameters moved (each of them did); everything else is bit-equal.
  before = {p: np.asarray(v.get_value()) for p, v in nnx.to_flat_state(params)}
  after = {p: np.asarray(v.get_value()) for p, v in nnx.to_flat_state(step_lib.merge_params(new["params"], frozen))}
  changed = sorted(".".join(map(str, p)) for p in before if not np.array_equal(before[p], after[p]))
  assert changed == names

  # The heads' terms recomputed in float64 from the deployment path: `predict` reads the clean latents through
  # one block-causal forward (the teacher-forced clean stream's view) and de-normalises.
  predict = jax.jit(functools.partial(wam.predict, MODEL, chunk_frames=1), compiler_options=FAST_COMPILE)
  pred = predict(params, batch["latents"], batch["context"], batch)
  norm = lambda x, name: (np.asarray(x, np.float64) - stats[f"{name}_mean"]) / stats[f"{name}_std"]  # noqa: E731
  pa, ps = norm(pred["actions"], "action"), norm(pred["states"], "state")
  ta, ts = norm(batch["target_actions"], "action"), norm(batch["target_states"], "state")
  ma, ms = np.asarray(batch["target_action_mask"]), np.asarray(batch["target_state_mask"])
  np.testing.assert_allclose(m["act_loss"], _numpy_huber(pa - ta, 1.0)[ma].mean(), rtol=1e-4)
  np.testing.assert_allclose(m["state_loss"], _numpy_huber(ps - ts, 1.0)[ms].mean(), rtol=1e-4)
  pairs = ma[:, 1:] & ma[:, :-1]
  np.testing.assert_allclose(m["vel_loss"], np.abs(np.diff(pa, axis=1) - np.diff(ta, axis=1))[pairs].mean(), rtol=1e-4)
  # Embodiment tracks do not reach the prediction (object-only condition).
  tracks = batch["latent_tracks"].copy()
  tracks[:, :, CATEGORY == EMBODIMENT] += 0.4
  again = predict(params, batch["latents"], batch["context"], {**batch, "latent_tracks": tracks})
  np.testing.assert_array_equal(np.asarray(again["actions"]), np.asarray(pred["actions"]))


# ------------------------------------------------------------------------------------------ the stage


def _source_run(workdir, root):
  """A causal run's checkpoint at step 0 (fresh parameters, no training step: the stage needs its format)."""
  c = base_config()
  for key, value in {**tiny_run.BASE, **STAGE}.items():
    section, name = key.split(".")
    c[section][name] = value
  c.workdir, c.data.roots = str(workdir), (str(root),)
  job = loop.build_job(c.lock())
  loop._abstract(job)
  # Eager, from the cached DiT init of the step test's backbone (a jitted whole-state init compiles for seconds).
  trainable, _ = step_lib.split_params(job.model, world.init_params(job.model, jax.random.key(0)))
  state = step_lib.init_state(trainable, job.tx, jax.random.key(1), ema=job.optim.ema_decay is not None)
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(workdir), async_save=False) as writer:
    writer.save(0, state, metadata=loop._metadata(job, None), force=True)


STAGE = {"mesh.data": 1, "model.codec_stride": 8, "model.splat_impl": "dense", "objective.teacher_forcing": True,
         "objective.chunk_frames": 1, "objective.max_frames": 0, "eval.num_windows": 0}


def test_wam_stage_through_the_cli_kill_and_resume(tmp_path, tiny_corpus):
  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "data")
  source, run = tmp_path / "causal", tmp_path / "wam"
  _source_run(source, root)
  settings = {**STAGE, "stage": "wam", "init_from": str(source), "data.probs": (0.0, 0.0, 1.0, 0.0),
              "model.lora_rank": 4, "model.lora_targets": "self_attn", "model.trainable": MOTION_PROJECTION,
              "wam.hidden": 32, "train.steps": 2, "train.log_every": 1, "train.checkpoint_every": 1,
              "train.async_checkpoint": False}
  lines = open(tiny_run.write_config(tmp_path / "wam.py", run, root, {k: v for k, v in settings.items()
                                                                       if "." in k})).read().splitlines()
  lines.insert(-2, f"  c.stage, c.init_from = 'wam', {str(source)!r}")  # top-level keys
  (tmp_path / "wam.py").write_text("\n".join(lines))
  assert cli.main([f"--config={tmp_path / 'wam.py'}"]) == 0
  records = [json.loads(line) for line in open(run / "metrics.jsonl")]
  train = {r["step"]: r for r in records if "act_loss" in r}
  assert sorted(train) == [1, 2] and all(np.isfinite([r[k] for k in wam.METRICS]).all() for r in train.values())

  # The checkpoint holds the heads (trained) and the frozen base their statistics (the corpus', not 0 / 1).
  from hydra0_jax.train import inference  # noqa: PLC0415

  loaded = inference.load_run(str(run), devices=1)
  heads = action_heads.split_heads(loaded.params)[1]
  assert heads is not None and np.abs(np.asarray(heads["action"]["fc2"]["kernel"].get_value())).max() > 0
  stats = action_heads.statistics(heads)
  assert not np.allclose(np.asarray(stats["action_std"]), 1.0) and np.all(np.asarray(stats["state_std"]) > 0)

  # Killed after step 1: the resumed run redoes step 2 bit-equally (params, heads, optimizer, EMA).
  abstract = loop._abstract(loaded.job)[0]
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(run), read_only=True) as reader:
    first = reader.restore(abstract, 2).state
  shutil.rmtree(os.path.join(checkpoint.checkpoint_dir(run), "2"))
  resumed = loop.run(loaded.config)
  assert (resumed["start"], resumed["start_step"], resumed["steps"]) == ("workdir", 1, 2)
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(run), read_only=True) as reader:
    again = reader.restore(abstract, 2).state
  for a, b in zip(jax.tree.leaves({k: v for k, v in first.items() if k != "rng"}),
                  jax.tree.leaves({k: v for k, v in again.items() if k != "rng"})):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  step2 = [json.loads(line) for line in open(run / "metrics.jsonl")]
  assert [r["act_loss"] for r in step2 if r.get("step") == 2 and "act_loss" in r][-1] == train[2]["act_loss"]
