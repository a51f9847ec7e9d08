"""The causal stages as a user runs them (paper §2.3): a bidirectional run, then a teacher-forced run started
from its parameters (`init_from`: its EMA, a fresh optimizer at step 0), then the few-step student distilled
from it (stage "dmd"), whose evaluation samples chunk by chunk through the KV cache."""

from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np

import tiny_run

from hydra0_jax import checkpoint
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import loop
from hydra0_jax.train.config import base_config


def _config(workdir, root, **changes):
  c = base_config()
  c.workdir, c.data.roots = str(workdir), (str(root),)
  c.data.generate_preset, c.data.generate_episodes, c.data.generate_workers = "tiny", 8, 1
  c.data.batch_size, c.data.num_threads, c.mesh.data = 2, 1, 1
  c.model.dim, c.model.ffn_dim, c.model.num_heads, c.model.num_layers = 32, 64, 2, 1
  c.model.text_dim, c.model.text_len, c.model.codec_stride = 16, 8, 8
  c.model.trainable, c.model.splat_impl = (".*",), "dense"
  c.optim.warmup_steps, c.optim.learning_rate, c.optim.ema_decay = 2, 1e-3, 0.5
  c.train.steps, c.train.log_every, c.train.checkpoint_every = 3, 1, 3
  c.train.progress, c.train.async_checkpoint = False, False
  c.train.compiler_options = tiny_run.FAST_COMPILE  # the train steps' compiles were most of this test's time
  c.eval.num_windows, c.eval.num_steps, c.eval.flow_epe = 0, 1, False
  for key, value in changes.items():
    section, name = key.split("__")
    c[section][name] = value
  return c.lock()


def test_teacher_forced_stage_from_a_bidirectional_run(tmp_path, tiny_corpus, compile_cache):
  first, causal = tmp_path / "bidirectional", tmp_path / "causal"
  root = tiny_run.copy_corpus(tiny_corpus, tmp_path / "data")
  assert loop.run(_config(first, root))["steps"] == 3
  # (The causal run's own chunked evaluation is the student's below with the unipc sampler: not repeated here.)
  c = _config(causal, root, objective__teacher_forcing=True, objective__chunk_frames=1, objective__max_frames=0,
              train__steps=2)
  c.unlock()
  c.init_from = str(first)
  c.lock()
  job = loop.build_job(c)
  state, _, data_state, plan = loop.restore_or_init(job, str(causal))
  assert plan.source == "init" and int(state["step"]) == 0 and data_state is None
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(first), read_only=True) as reader:
    source = reader.restore(loop._abstract(job)[0], 3).state
  for got, want in zip(jax.tree.leaves(state["params"]), jax.tree.leaves(source["ema"])):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))  # the EMA, not the raw parameters
  assert any(not np.array_equal(np.asarray(a), np.asarray(b))
             for a, b in zip(jax.tree.leaves(source["ema"]), jax.tree.leaves(source["params"])))
  summary = loop.run(c)
  assert (summary["start"], summary["start_step"], summary["steps"]) == ("init", 0, 2)
  # The few-step student (stage "dmd", distill/dmd.py) from the causal run: the student, critic and real
  # score start from its EMA; its evaluation (the evaluator's code is the causal run's) samples with 2
  # re-noising steps per chunk.
  student = tmp_path / "student"
  d = _config(student, root, objective__teacher_forcing=True, objective__chunk_frames=1, objective__max_frames=0,
              train__steps=3, train__checkpoint_every=1, eval__num_windows=1, distill__num_steps=2,
              distill__critic_updates=2)
  d.unlock()
  d.init_from, d.stage = str(causal), "dmd"
  d.lock()
  settings = config_lib.make_sample_settings(d)
  assert (settings.sampler, settings.num_steps, settings.chunk_frames, settings.guidance) == ("renoise", 2, 1, 0.0)
  summary = loop.run(d)
  assert (summary["start"], summary["start_step"], summary["steps"]) == ("init", 0, 3)
  train = [json.loads(line) for line in open(summary["metrics"])]
  train = [r for r in train if "generator_updates" in r]
  assert [r["generator_updates"] for r in train] == [1, 0, 1], train  # iterations 0 and 2 update the student
  assert all(np.isfinite(r["loss"]) for r in train) and np.isfinite(train[-1]["dmd_loss"])
  scores = {k: v for k, v in summary["eval"].items() if k.endswith("/psnr")}
  assert scores and all(np.isfinite(v) for v in scores.values()), summary["eval"]

  # Two optimizer states in one checkpoint: the critic-only iteration 1 (step 1 -> 2) leaves the student's
  # parameters, EMA and optimizer state bit-equal and moves the critic's; the real score is the teacher's EMA.
  abstract = loop._abstract(loop.build_job(d))[0]
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(student), read_only=True) as reader:
    states = {s: reader.restore(abstract, s).state for s in (1, 2, 3)}
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(causal), read_only=True) as reader:
    teacher = reader.restore(loop._abstract(job)[0], 2).state["ema"]
  same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y))  # noqa: E731
                          for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  assert same(states[1]["params"], states[2]["params"]) and same(states[1]["opt_state"], states[2]["opt_state"])
  assert same(states[1]["ema"], states[2]["ema"])
  assert not same(states[1]["critic"], states[2]["critic"])
  assert not same(states[2]["params"], states[3]["params"])  # iteration 2 updates the student
  assert all(same(states[s]["real"], teacher) for s in states)

  # Killed after step 2 (its last checkpoint): the resumed run redoes iteration 2 bit-equally.
  shutil.rmtree(os.path.join(checkpoint.checkpoint_dir(student), "3"))
  d.unlock()
  d.eval.num_windows = 0
  d.lock()
  resumed = loop.run(d)
  assert (resumed["start"], resumed["start_step"], resumed["steps"]) == ("workdir", 2, 3)
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(student), read_only=True) as reader:
    again = reader.restore(abstract, 3).state
  assert same(jax.tree.map(jax.random.key_data, again["rng"]), jax.tree.map(jax.random.key_data, states[3]["rng"]))
  assert same({k: v for k, v in again.items() if k != "rng"}, {k: v for k, v in states[3].items() if k != "rng"})
  records = [json.loads(line) for line in open(resumed["metrics"])]
  (step3,) = [r for r in records if r.get("step") == 3 and "generator_updates" in r]  # the log keeps one
  assert (step3["loss"], step3["dmd_loss"]) == (train[-1]["loss"], train[-1]["dmd_loss"])
