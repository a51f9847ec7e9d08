"""train/evaluate.py's evaluation sets: "val", "heldout" and the optional "train" windows (eval.train_windows),
read from the window index of a generated corpus and checked against its manifest."""

import json
import os
import pathlib

import pytest
import tiny_run

from hydra0_jax.data import pipeline
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import data as data_lib
from hydra0_jax.train import evaluate


@pytest.fixture(scope="module")
def indexed(tiny_corpus, tmp_path_factory):
  root = pathlib.Path(tiny_run.copy_corpus(tiny_corpus, tmp_path_factory.mktemp("splits") / "tiny"))
  c = config_lib.base_config()
  c.data.roots = (str(root),)
  c.data.generate_preset, c.data.generate_episodes = "tiny", 8
  c.data.filters = ("frozen_gripper", "caption")
  data_lib.ensure_corpus(c, log=lambda *_: None)
  manifest = json.loads((root / "manifest.json").read_text())
  return c, manifest


def _held(manifest) -> set[str]:
  return {name for name, text in manifest["embodiments"].items() if text.startswith("held_out")}


def test_train_windows_are_training_windows_of_training_embodiments(indexed):
  c, manifest = indexed
  held = _held(manifest)
  train_episodes = set(manifest["splits"]["train"])
  got = {tag: evaluate.eval_windows(c, tag, 1000) for tag in ("train", "val", "heldout")}
  assert got["train"], "the tiny corpus has training windows"
  for w in got["train"]:  # what the training pipeline reads: the training split, filtered
    assert w.record["episode_id"] in train_episodes and w.record["embodiment_id"] not in held and w.record["keep"]
  for w in got["val"]:
    assert w.record["split"] in c.data.eval_splits and w.record["embodiment_id"] not in held
  for w in got["heldout"]:
    assert w.record["embodiment_id"] in held
  ids = {tag: {w.id for w in ws} for tag, ws in got.items()}
  assert not ids["train"] & ids["val"] and not ids["train"] & ids["heldout"] and not ids["val"] & ids["heldout"]
  # Exactly the windows the training pipeline reads (its own dataset specs), in index order.
  trained = [evaluate.window_id(os.path.basename(os.path.normpath(spec.root)), record)
             for spec in data_lib.specs(c, "train") for _, record in pipeline.load_records(spec)]
  assert [w.id for w in got["train"]] == trained
  # The first N in index order, always the same ones.
  assert [w.id for w in evaluate.eval_windows(c, "train", 2)] == [w.id for w in got["train"][:2]]


def test_split_limits_add_train_only_when_asked(indexed):
  c, _ = indexed
  c = c.copy_and_resolve_references()
  c.eval.num_windows = 3
  assert evaluate.split_limits(c) == {"val": 3, "heldout": 3}
  c.eval.train_windows = 5
  assert evaluate.split_limits(c) == {"val": 3, "heldout": 3, "train": 5}
  c.eval.train_windows = -1
  with pytest.raises(ValueError, match="eval.train_windows"):
    evaluate.split_limits(c)
  with pytest.raises(ValueError, match="split: expected one of"):
    evaluate.eval_windows(c, "test", 1)


def test_eval_sampling_fixes_the_flow_mode_and_count():
  import jax
  import numpy as np

  from hydra0_jax.flow import sampling
  from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT, PADDING, SCENE

  c = config_lib.base_config()
  category = np.array([EMBODIMENT] * 40 + [OBJECT] * 30 + [SCENE] * 50 + [PADDING] * 8)
  robot, objects = category == EMBODIMENT, category == OBJECT

  def draw(seed):
    cfg = evaluate.eval_sampling(c)
    mode, selected = sampling.sample_tracks(jax.random.key(seed), category, probs=cfg.probs,
                                            part_range=cfg.part_range, all_range=cfg.all_range)
    return sampling.MODE_NAMES[int(mode)], np.asarray(selected)

  # Default: the robot's own flow, a count from the training range, never another kind of track.
  counts = set()
  for seed in range(6):
    mode, selected = draw(seed)
    assert mode == "embodiment" and selected.any() and not selected[~robot].any()
    counts.add(int(selected.sum()))
  assert len(counts) > 1  # 1-128 clipped to the 40 robot tracks: varies over windows
  c.eval.flow_tracks = 25
  assert {int(draw(s)[1].sum()) for s in range(4)} == {25}
  c.eval.flow_tracks = 1000  # clipped to the pool
  assert int(draw(0)[1].sum()) == int(robot.sum())
  c.eval.flow_mode, c.eval.flow_tracks = "none", 0
  mode, selected = draw(1)
  assert mode == "none" and not selected.any()
  c.eval.flow_mode, c.eval.flow_tracks = "object", 7
  mode, selected = draw(2)
  assert mode == "object" and int(selected.sum()) == 7 and not selected[~objects].any()
  c.eval.flow_mode = "robot"
  with pytest.raises(ValueError, match="eval.flow_mode: expected one of"):
    evaluate.eval_sampling(c)
  c.eval.flow_mode, c.eval.flow_tracks = "all", -1
  with pytest.raises(ValueError, match="eval.flow_tracks"):
    evaluate.eval_sampling(c)
