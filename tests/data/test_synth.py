"""Built-in MuJoCo corpus generator (hydra0_jax.data.synth): episodes on disk, exact tracks (and their
end-effector flags) against the rendered segmentation, determinism, resume, embodiments, success
predicates, bad input."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest

from hydra0_jax.data import layout
from hydra0_jax.data.synth import __main__ as synth_cli
from hydra0_jax.data.synth import embodiments as emb_lib
from hydra0_jax.data.synth import generate as gen
from hydra0_jax.data.synth import objects as obj_lib
from hydra0_jax.data.synth import tasks as task_lib
from hydra0_jax.flow import surface

SEED = 5
# One IK arm, one mocap-welded floating gripper, the held-out SCARA (no wrist camera).
MIX = ["arm7", "handheld", "scara"]
# The end effector of each by name (hand + fingers; the whole floating gripper; the SCARA's tool).
GRIPPER_ROOTS = {"arm7": "hand", "handheld": "umi_hand", "scara": "scara_tool"}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
  root = tmp_path_factory.mktemp("synth")
  written = gen.generate(root, "tiny", len(MIX), seed=SEED, workers=1, embodiments=MIX, progress=False)
  return root, written


def _robot_geoms(seed, index, embodiment):
  """[ngeom] bool: geoms on the embodiment's bodies, from the rebuilt scene (MuJoCo's own body tree)."""
  *_, emb, _, model, _ = gen.episode_scene("tiny", seed, index, embodiment=embodiment)
  categories = surface.body_categories(model, list(emb.roots))
  return categories[model.geom_bodyid] == 1, model


def test_episodes_read_back_with_manifest(corpus):
  root, written = corpus
  assert written == [gen.episode_id(i) for i in range(len(MIX))]
  manifest = layout.read_manifest(root)
  assert manifest.license == gen.LICENSE and manifest.resolution == (64, 64) and manifest.fps == 16
  assert manifest.embodiments["scara"].startswith("held_out") and not manifest.embodiments["arm7"].startswith("held")
  assert sorted(sum(manifest.splits.values(), [])) == written
  assert gen.episode_id(2) in manifest.splits["test"]  # the held-out embodiment is test-only
  for index, name in enumerate(MIX):
    episode = layout.read_episode(root, gen.episode_id(index))
    assert episode.embodiment_id == name and episode.num_frames == 17 and episode.seed == SEED
    assert isinstance(episode.success, bool) and episode.caption.startswith(emb_lib.get(name).noun)
    target = next(o for o in episode.extra["objects"] if o["name"] == episode.extra["target_object"])
    assert target["colour"] in episode.caption and target["kind"] in episode.caption
    expected = {"ext0"} | ({"wrist"} if emb_lib.get(name).has_wrist_camera else set())
    assert set(episode.cameras) == expected
    for cam, data in episode.cameras.items():
      assert data.video.shape == (17, 64, 64, 3) and data.depth.shape == (17, 64, 64)
      assert data.flow.tracks.shape == (17, 16 * 16, 2) and data.query_grid == (16, 16)
      assert (np.asarray(data.T_CW).ndim == 3) == (cam == "wrist")
      category = np.asarray(data.flow.category)
      assert (category == 1).any() and (category == 0).any()


def test_embodiment_tracks_land_on_robot_pixels(corpus):
  """Kinematic tracks (frame-0 depth grid + recorded states) against the independent renderer's
  segmentation at every frame: visible robot tracks must mostly fall on robot geoms' pixels."""
  root, _ = corpus
  checked = gripper_tracks = 0
  for index, name in enumerate(MIX):
    robot_geom, model = _robot_geoms(SEED, index, name)
    episode = layout.read_episode(root, gen.episode_id(index))
    for cam, data in episode.cameras.items():
      tracks, visible = np.asarray(data.flow.tracks), np.asarray(data.flow.visible)
      robot = np.asarray(data.flow.category) == 1
      seg = data.segmentation
      hits = total = 0
      for t in range(episode.num_frames):
        sel = visible[t] & robot
        cols = np.clip(np.floor(tracks[t, sel, 0]).astype(int), 0, 63)
        rows = np.clip(np.floor(tracks[t, sel, 1]).astype(int), 0, 63)
        labels = seg[t, rows, cols]
        hits += int(((labels >= 0) & robot_geom[np.maximum(labels, 0)]).sum())
        total += int(sel.sum())
      assert total > 0, (name, cam)
      assert hits / total > 0.8, (name, cam, hits, total)
      checked += 1
      # Objects and scene tracks are attached to non-robot bodies at frame 0.
      labels0 = seg[0, np.floor(data.query_points[:, 1]).astype(int), np.floor(data.query_points[:, 0]).astype(int)]
      on_robot0 = (labels0 >= 0) & robot_geom[np.maximum(labels0, 0)]
      assert np.array_equal(on_robot0, robot)
      # end_effector flags the robot tracks whose frame-0 geom is on the named gripper subtree.
      gripper_body = np.isin(np.arange(model.nbody), surface.body_subtree(model, GRIPPER_ROOTS[name]))
      on_gripper0 = on_robot0 & gripper_body[model.geom_bodyid[np.maximum(labels0, 0)]]
      assert data.end_effector is not None and np.array_equal(data.end_effector, on_gripper0), (name, cam)
      gripper_tracks += int(on_gripper0.sum())
  assert checked == 5 and gripper_tracks > 0


def test_determinism_and_resume(corpus, tmp_path):
  root, _ = corpus
  again = gen.make_episode("tiny", SEED, 1, embodiment=MIX[1])
  stored = layout.read_episode(root, gen.episode_id(1))
  np.testing.assert_array_equal(again.states.qpos, stored.states.qpos)
  np.testing.assert_array_equal(again.states.joint_targets, stored.states.joint_targets)
  for cam in stored.cameras:
    np.testing.assert_array_equal(np.asarray(again.cameras[cam].flow.tracks), np.asarray(stored.cameras[cam].flow.tracks))
    np.testing.assert_array_equal(np.asarray(again.cameras[cam].flow.visible), np.asarray(stored.cameras[cam].flow.visible))
  other = gen.make_episode("tiny", SEED + 1, 1, embodiment=MIX[1])
  assert not np.array_equal(other.states.qpos, stored.states.qpos)
  # Resume: nothing new is written, and the finished files are untouched.
  folder = layout.episode_dir(root, gen.episode_id(0))
  before = {f: os.stat(os.path.join(folder, f)).st_mtime_ns for f in os.listdir(folder)}
  assert gen.generate(root, "tiny", len(MIX), seed=SEED, embodiments=MIX, progress=False) == []
  assert synth_cli.main(["--out", str(root), "--preset", "tiny", "--episodes", str(len(MIX)), "--seed", str(SEED),
                         "--embodiments", *MIX]) == 0
  assert {f: os.stat(os.path.join(folder, f)).st_mtime_ns for f in os.listdir(folder)} == before
  assert sorted(layout.list_episodes(root)) == [gen.episode_id(i) for i in range(len(MIX))]


@pytest.mark.parametrize("name", emb_lib.EMBODIMENTS)
def test_embodiment_builds_steps_and_records_its_sites(name):
  rng, _, task, emb, specs, model, data = gen.episode_scene("tiny", 3, 0, embodiment=name, task="reach")
  controller = task_lib.Controller(model, emb)
  sites = gen.place_effectors(rng, controller, data)
  plan = task_lib.make_plan("reach", rng, emb, sites, specs, 16 / gen.FPS)
  result = task_lib.simulate(model, data, controller, plan, sites, 17, gen.FPS)
  assert all(np.isfinite(v).all() for v in result.values())
  # The recorded end-effector poses are the sites of the recorded states (re-evaluated by the C API).
  check = mujoco.MjData(model)
  for t in (0, 8, 16):
    check.qpos[:], check.mocap_pos[:], check.mocap_quat[:] = result["qpos"][t], result["mocap_pos"][t], result["mocap_quat"][t]
    mujoco.mj_kinematics(model, check)
    for k, eff in enumerate(controller.effectors):
      np.testing.assert_allclose(result["ee_pose"][t, k, :3], check.site_xpos[eff["site"]], atol=1e-9)
  # The controller tracks its plan: the active effector ends near its final waypoint.
  final = plan.positions[-1]
  assert np.linalg.norm(result["ee_pose"][-1, plan.effector, :3] - final) < 0.03
  assert np.linalg.norm(result["ee_pose"][-1, plan.effector, :3] - result["ee_pose"][0, plan.effector, :3]) > 0.01


def test_success_predicates_on_constructed_states():
  goal = np.array([0.45, 0.1, 0.06])
  assert task_lib.reach_success(goal + [0.01, 0.01, 0.0], goal)
  assert not task_lib.reach_success(goal + [0.035, 0.0, 0.0], goal)
  hh = 0.02
  rest = np.array([[0.40, 0.0, hh]] * 5)
  at_goal = rest.copy()
  at_goal[-1, :2] = [0.40, 0.09]
  assert task_lib.push_success(at_goal, [0.40, 0.1], hh)
  assert not task_lib.push_success(rest, [0.40, 0.1], hh)  # never moved
  tipped = at_goal.copy()
  tipped[-1, 2] = 0.06  # e.g. balanced on the gripper
  assert not task_lib.push_success(tipped, [0.40, 0.1], hh)
  lifted = at_goal.copy()
  lifted[2, 2] = hh + 0.08
  assert task_lib.pick_place_success(lifted, [0.40, 0.1], hh)
  assert not task_lib.pick_place_success(at_goal, [0.40, 0.1], hh)  # slid there: no lift
  dropped = lifted.copy()
  dropped[-1, :2] = [0.40, 0.0]
  assert not task_lib.pick_place_success(dropped, [0.40, 0.1], hh)
  # On a simulator state: an object moved to the goal through its free joint, read back by mj_forward.
  *_, specs, model, data = gen.episode_scene("tiny", 0, 0, embodiment="arm7")
  spec = specs[0]
  adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{spec.name}_free")]
  start = obj_lib.object_positions(model, data, specs)[0]
  goal_xy = start[:2] + [0.0, 0.08]
  data.qpos[adr:adr + 2] = goal_xy
  mujoco.mj_forward(model, data)
  moved = obj_lib.object_positions(model, data, specs)[0]
  assert task_lib.push_success(np.stack([start, moved]), goal_xy, spec.half_height)
  assert not task_lib.push_success(np.stack([moved, start]), goal_xy, spec.half_height)


def test_bad_input():
  with pytest.raises(ValueError, match="preset"):
    gen.get_preset("huge")
  with pytest.raises(ValueError, match="embodiment"):
    emb_lib.get("octopus")
  rng, _, _, emb, specs, model, data = gen.episode_scene("tiny", 0, 0, embodiment="scara")
  with pytest.raises(ValueError, match="task"):
    task_lib.make_plan("pick_place", rng, emb, np.zeros((1, 3)), specs, 1.0)
  with pytest.raises(ValueError, match="count"):
    obj_lib.random_objects(rng, 0, emb.workspace)
  with pytest.raises(ValueError, match="workers"):
    gen.generate("/nonexistent", "tiny", 1, workers=0)
  with pytest.raises(ValueError, match="embodiment"):
    gen.generate("/nonexistent", "tiny", 1, embodiments=["octopus"])


@pytest.mark.slow
def test_hard_kill_mid_corpus_then_resume_gives_the_uninterrupted_corpus(tmp_path):
  """SIGKILL the generator CLI once its first episode is committed; the rerun skips what is finished,
  clears the killed writer's temporary folder and yields exactly the episodes a clean run writes."""
  import signal  # noqa: PLC0415
  import subprocess  # noqa: PLC0415
  import sys  # noqa: PLC0415
  import time  # noqa: PLC0415

  root, mix, count = tmp_path / "corpus", ["handheld", "arm7"], 4
  cmd = [sys.executable, "-m", "hydra0_jax.data.synth", "--out", str(root), "--preset", "tiny", "--episodes",
         str(count), "--seed", str(SEED), "--embodiments", *mix]
  env = dict(os.environ, JAX_PLATFORMS="cpu", MUJOCO_GL="egl")
  proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
  deadline = time.time() + 240
  while time.time() < deadline and not layout.list_episodes(root):
    time.sleep(0.05)
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  finished = layout.list_episodes(root)
  assert 1 <= len(finished) < count, finished
  assert subprocess.run(cmd, env=env, capture_output=True, timeout=300).returncode == 0
  assert layout.list_episodes(root) == [gen.episode_id(i) for i in range(count)]
  assert not [n for n in os.listdir(root / layout.EPISODES) if n.startswith(".")]  # no temporaries left
  for i in range(count):
    stored = layout.read_episode(root, gen.episode_id(i))
    fresh = gen.make_episode("tiny", SEED, i, embodiment=mix[i % len(mix)])
    np.testing.assert_array_equal(stored.states.qpos, fresh.states.qpos)
    for cam in stored.cameras:
      np.testing.assert_array_equal(np.asarray(stored.cameras[cam].flow.tracks),
                                    np.asarray(fresh.cameras[cam].flow.tracks))


def _worker_platform(_):
  import jax  # noqa: PLC0415

  return jax.config.jax_platforms, jax.default_backend(), os.environ.get("JAX_PLATFORMS")


def test_pool_workers_run_jax_on_the_cpu_whatever_the_parent_asks(monkeypatch):
  # A parent on a GPU spawns its simulation workers with its own environment: before the fix each worker of
  # `eval.inverse` tried to open the card ("Unable to initialize backend 'cuda'"). Here the parent asks for a
  # platform this machine lacks; a worker that did not override it at initialisation would fail the same way.
  import multiprocessing  # noqa: PLC0415

  monkeypatch.setenv("JAX_PLATFORMS", "cuda")
  with multiprocessing.get_context("spawn").Pool(1, initializer=gen._init_pool_worker) as pool:
    platforms, backend, env = pool.map(_worker_platform, [0])[0]
  assert (platforms, backend, env) == ("cpu", "cpu", "cpu")
