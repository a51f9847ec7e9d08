"""Inverse control with the world action model (eval/inverse.py, eval/inverse_scenes.py; paper §2.4): the paired
scenes agree on objects, goal and cameras (MuJoCo C API, per body), the desired flow holds object tracks only
(checked against the rendered segmentation's bodies), the executor replays the expert's recorded joint targets to
the recorded states bit for bit (an independent check of the executor against tasks.simulate), and the CLI end to
end on a tiny untrained WAM checkpoint, with a resume that recomputes nothing."""

from __future__ import annotations

import json
import os

import jax
import mujoco
import numpy as np
import pytest
from flax import nnx

import tiny_run

from hydra0_jax import checkpoint
from hydra0_jax import frozen as frozen_lib
from hydra0_jax.data.synth import generate, render
from hydra0_jax.eval import inverse, inverse_scenes as scenes
from hydra0_jax.flow.tracks import EMBODIMENT, OBJECT
from hydra0_jax.models import action_heads, world
from hydra0_jax.train import loop
from hydra0_jax.train import step as step_lib
from hydra0_jax.train.config import base_config

PRESET = generate.get_preset("tiny")
SEED = 5


def _body_xpos(sim, t):
  return {sim.model.body(b).name: sim.xpos[t, b] for b in range(sim.model.nbody)}


@pytest.mark.parametrize("task", scenes.TASKS)
def test_demo_and_robot_scenes_share_objects_goal_and_cameras(task):
  for index in (0, 3):
    demo = scenes.simulate(PRESET, SEED, index, task, "handheld", "arm7")
    robot = scenes.simulate(PRESET, SEED, index, task, "arm7", "arm7")
    assert demo.name == "handheld" and robot.name == "arm7" and demo.specs == robot.specs
    (x0, x1), (y0, y1) = scenes.workspace_of("arm7")
    assert all(x0 <= s.pos[0] <= x1 and y0 <= s.pos[1] <= y1 for s in robot.specs)  # the robot can reach them
    np.testing.assert_array_equal(demo.plan.goal, robot.plan.goal)
    assert (demo.plan.target, demo.plan.direction) == (robot.plan.target, robot.plan.direction)
    a, b = _body_xpos(demo, 0), _body_xpos(robot, 0)
    for spec in robot.specs:  # frame-0 object poses from each compiled scene
      np.testing.assert_array_equal(a[spec.name], b[spec.name])
    for cam in generate.EXTERNAL_CAMERAS[:PRESET.external_cameras]:
      ca, cb = demo.model.camera(cam), robot.model.camera(cam)
      np.testing.assert_array_equal(ca.pos, cb.pos)
      np.testing.assert_array_equal(ca.quat, cb.quat)
    start = scenes.target_start(PRESET, SEED, index, task, "arm7")
    np.testing.assert_array_equal(start.plan.goal, robot.plan.goal)
  # Without the shared workspace the handheld gripper's own (larger) one moves the objects: the parameter matters.
  own = generate.simulate_episode(PRESET, SEED, 0, embodiment="handheld", task=task, skill=1.0)
  assert own.specs != robot.specs or own.specs[0].pos != robot.specs[0].pos


def test_object_flow_holds_only_object_tracks():
  sim = scenes.simulate(PRESET, SEED, 1, "push", "handheld", "arm7")
  episode = render.render_episode(sim)
  camera = scenes.judged_camera(sim, episode)
  data = episode.cameras[camera]
  category = np.asarray(data.flow.category)
  assert (category == EMBODIMENT).any() and (category == OBJECT).any()
  # Each track's body from the frame-0 segmentation at its query pixel (the C API's geom -> body map).
  qi = np.clip(np.floor(data.query_points[:, 1]).astype(int), 0, PRESET.height - 1)
  qj = np.clip(np.floor(data.query_points[:, 0]).astype(int), 0, PRESET.width - 1)
  geom = data.segmentation[0][qi, qj]
  objects = {mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in sim.specs}
  on_object = np.array([g >= 0 and int(sim.model.geom_bodyid[g]) in objects for g in geom])
  for n in (8, 10_000):
    tracks, visible, cat = scenes.object_flow(data.flow, n, np.random.default_rng(0))
    kept = int((cat == OBJECT).sum())
    assert tracks.shape == (PRESET.num_frames, n, 2) and set(np.unique(cat)) <= {OBJECT, -1}
    assert kept == min(n, int(((category == OBJECT) & np.asarray(data.flow.visible)[0]).sum()))
    assert not visible[:, kept:].any()
    # Every kept track is one of the object tracks, and those sit on the objects' bodies (never the gripper).
    rows = [int(np.flatnonzero((np.asarray(data.flow.tracks)[0] == tracks[0, k]).all(-1))[0]) for k in range(kept)]
    assert (category[rows] == OBJECT).all() and on_object[rows].mean() > 0.9


@pytest.mark.parametrize("task", scenes.TASKS)
def test_replaying_the_experts_joint_targets_reproduces_its_episode(task):
  for index in (0, 1):
    expert = scenes.simulate(PRESET, SEED, index, task, "arm7", "arm7")
    start = scenes.target_start(PRESET, SEED, index, task, "arm7")
    padded = np.pad(expert.result["ctrl"], ((0, 0), (0, 4)))  # the WAM's padded width: extra columns ignored
    out = scenes.execute(start, padded)
    np.testing.assert_array_equal(out["qpos"], expert.result["qpos"])
    ids = [mujoco.mj_name2id(expert.model, mujoco.mjtObj.mjOBJ_BODY, s.name) for s in expert.specs]
    np.testing.assert_array_equal(out["object_xyz"][-1], expert.xpos[-1, ids])
    assert out["success"] == expert.success
  # Holding the start pose moves nothing and fails the task.
  held = scenes.execute(start, np.broadcast_to(start.data.ctrl, (PRESET.num_frames, start.model.nu)))
  assert not held["success"]


# ----------------------------------------------------------------------------------------------- the CLI


def _wam_run(workdir):
  """A WAM checkpoint at step 0 (init, no training: the loop needs its format, not its skill), bidirectional."""
  c = base_config()
  settings = {**tiny_run.BASE, "mesh.data": 1, "model.codec_stride": 8, "model.splat_impl": "dense",
              "eval.num_steps": 2, "wam.hidden": 32, "data.max_tracks": 64}
  for key, value in settings.items():
    section, name = key.split(".")
    c[section][name] = value
  c.workdir, c.stage, c.data.roots = str(workdir), "wam", ()
  job = loop.build_job(c.lock())
  loop._abstract(job)
  params = world.init_params(job.model, jax.random.key(0))
  # The heads' statistics from expert episodes: a fresh head predicts each dimension's mean joint target.
  ctrl = np.concatenate([scenes.simulate(PRESET, 0, i, "push", "arm7", "arm7").result["ctrl"] for i in range(2)])
  a, s = int(c.wam.action_dim), int(c.wam.state_dim)
  mean = np.zeros(a, np.float32)
  mean[:ctrl.shape[1]] = ctrl.mean(0)
  stats = dict(action_mean=mean, action_std=np.ones(a, np.float32), state_mean=np.zeros(s, np.float32),
               state_std=np.ones(s, np.float32))
  base, heads = action_heads.split_heads(params)
  params = nnx.State({**base, action_heads.HEADS_KEY: action_heads.with_statistics(heads, stats)})
  trainable, frozen = step_lib.split_params(job.model, params)
  state = step_lib.init_state(trainable, job.tx, jax.random.key(1), ema=job.optim.ema_decay is not None)
  fingerprint = frozen_lib.save_frozen(checkpoint.frozen_dir(workdir), frozen) if jax.tree.leaves(frozen) else None
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(workdir), async_save=False) as writer:
    writer.save(0, state, metadata=loop._metadata(job, fingerprint), force=True)
  return mean


def test_cli_end_to_end_on_a_tiny_wam_with_resume(tmp_path, monkeypatch, compile_cache):
  run, out = tmp_path / "wam", tmp_path / "inverse"
  mean = _wam_run(run)
  argv = ["--checkpoint", str(run), "--out", str(out), "--tasks", "push,pick_place", "--episodes", "2",
          "--batch", "4", "--seed", "11", "--devices", "1", "--no-progress"]
  assert inverse.main(argv) == 0
  records = [json.loads(line) for line in open(out / "inverse.jsonl")]
  assert [r["episode_id"] for r in records] == ["push-e000", "push-e001", "pick_place-e000", "pick_place-e001"]
  for r in records:
    assert r["object_tracks"] > 0 and all(isinstance(r[m], bool) for m in inverse.METHODS)
    assert os.path.getsize(out / "panels" / f"{r['episode_id']}.mp4") > 0
  # The untrained heads predict the statistics' mean: the executed joint targets are that constant.
  start = scenes.target_start(PRESET, 11, records[0]["index"], "push", "arm7")
  still = scenes.execute(start, np.broadcast_to(mean, (PRESET.num_frames, mean.size)))
  again = json.load(open(out / "episodes" / "push-e000.json"))
  assert again["wam"] == still["success"]
  np.testing.assert_allclose(again["wam_goal_error_m"], inverse._goal_error(start, still["object_xyz"]), atol=1e-4)
  target, goal = start.plan.target, np.asarray(start.plan.goal, np.float64)[:2]
  xy = np.asarray(still["object_xyz"], np.float64)[:, target, :2]
  np.testing.assert_allclose(again["start_goal_error_m"], np.linalg.norm(xy[0] - goal), atol=1e-4)
  np.testing.assert_allclose(again["wam_object_travel_m"], np.linalg.norm(xy[-1] - xy[0]), atol=1e-4)
  # The expert baseline is the scripted episode's own success.
  assert again["expert"] == scenes.simulate(PRESET, 11, records[0]["index"], "push", "arm7", "arm7").success
  report = json.load(open(out / "inverse.json"))
  rows = {(r["task"], r["method"]): r for r in report["summary"]["rows"]}
  assert rows[("all", "wam")]["trials"] == 4 and rows[("push", "expert")]["trials"] == 2
  assert "| all | expert |" in open(out / "inverse.md").read()

  # Resume: a finished episode is kept (its file untouched, nothing prepared again); a deleted one is redone.
  os.remove(out / "episodes" / "pick_place-e001.json")
  before = os.stat(out / "episodes" / "push-e000.json").st_mtime_ns
  prepared = []
  original = inverse.prepare
  monkeypatch.setattr(inverse, "prepare", lambda pair, **kw: prepared.append(pair.episode_id) or original(pair, **kw))
  assert inverse.main(argv) == 0
  assert prepared == ["pick_place-e001"]
  assert os.stat(out / "episodes" / "push-e000.json").st_mtime_ns == before
  assert [json.loads(line) for line in open(out / "inverse.jsonl")][:3] == records[:3]


def test_summary_rates_and_intervals_against_scipy():
  from scipy.stats import binomtest

  rng = np.random.default_rng(3)
  methods = inverse.METHODS + ("demo_success",)
  records = [dict(task=t, **{m: bool(rng.random() < p) for m, p in zip(methods, (0.3, 0.9, 0.1, 0.8))})
             for t in ("push", "pick_place") for _ in range(7)]
  rows = inverse.summarise(records, ["push", "pick_place"])["rows"]
  assert [(r["task"], r["method"]) for r in rows] == [(t, m) for t in ("push", "pick_place", "all") for m in methods]
  for r in rows:
    mine = [x[r["method"]] for x in records if r["task"] in ("all", x["task"])]
    assert (r["successes"], r["trials"]) == (sum(mine), len(mine))
    ci = binomtest(sum(mine), len(mine)).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(r["wilson"], [ci.low, ci.high], atol=1e-9)
  table = inverse.markdown(dict(demo_embodiment="handheld", robot="arm7", step=0, summary={"rows": rows}))
  assert table.count("\n| ") == len(rows) + 1
