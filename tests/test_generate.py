"""The forward-mode generator: `python -m hydra0_jax.generate` from a recorded window and from the README's
command example executed in MJX (each writes a readable MP4 of the expected frames and size), a cloth scene
refused up front, `load_run` against a direct Checkpointer restore, the scene rebuilt from an episode
against its recorded video, and the errors of bad checkpoints, episode specs and command files.

`trained_run` trains ONE tiny run through the train CLI per session (cached under pytest's base temp);
tests/test_rollout.py and tests/test_notebook.py import it from here. Subprocesses share a persistent
JAX compilation cache, so the notebook reuses what the README's --command example compiled.
"""

from __future__ import annotations

import dataclasses

import json
import os
import shlex
import subprocess
import sys

import jax
import numpy as np
import pytest

import tiny_run
from tiny_run import subprocess_env

from hydra0_jax import checkpoint, generate
from hydra0_jax.data import video_io, windows
from hydra0_jax.eval import metrics
from hydra0_jax.flow import camera, egomotion
from hydra0_jax.train import inference, loop

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS, CHECKPOINT_EVERY, NUM_STEPS = 6, 3, 2

# The shared tiny run, with a lossless codec: the rollout tests check exact frames.
SETTINGS = {"data.window": 17, "data.floor_px": 10.0, "data.filters": ("frozen_gripper", "caption"),
            "model.codec": "pixel_shuffle", "model.codec_stride": 8, "train.steps": STEPS, "train.log_every": 3,
            "train.checkpoint_every": CHECKPOINT_EVERY, "train.async_checkpoint": False}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, tiny_corpus):
  """{"workdir", "root", "cache"}: a tiny side-input run (6 steps, checkpoints at 3 and 6), trained once."""
  base = tiny_run.shared_base(tmp_path_factory)  # one run for every module (and xdist worker) that uses it
  run = {"workdir": str(base / "generate_run"), "root": str(base / "generate_data"), "cache": str(base / "jax_cache")}
  with tiny_run.locked(base / "generate_run.lock"):
    if not os.path.exists(os.path.join(run["workdir"], "summary.json")):
      if not os.path.exists(run["root"]):
        tiny_run.copy_corpus(tiny_corpus, run["root"])
      config = tiny_run.write_config(base / "generate_config.py", run["workdir"], run["root"], SETTINGS)
      done = subprocess.run([sys.executable, "-m", "hydra0_jax.train", f"--config={config}"], cwd=ROOT,
                            env=subprocess_env(run["cache"]), capture_output=True, text=True, timeout=600)
      assert done.returncode == 0, done.stderr[-3000:]
  return run


def _generate(run, *args):
  cmd = [sys.executable, "-m", "hydra0_jax.generate", "--checkpoint", run["workdir"], "--num-steps", str(NUM_STEPS),
         *args]
  return subprocess.run(cmd, cwd=ROOT, env=subprocess_env(run["cache"]), capture_output=True, text=True, timeout=600)


def _summary(stdout: str) -> dict:
  return json.loads(stdout[stdout.index("{"):])


def _with_gripper(root, record) -> bool:
  """Whether the window has end-effector tracks visible at its first frame (a gripper EPE to report)."""
  window = windows.load_window(root, record, load_video=False, load_extras=False).cameras[record["camera"]]
  return bool(np.any(window.end_effector & np.asarray(window.flow.visible)[0]))


def test_episode_cli_writes_the_panel_and_scores(trained_run, tmp_path):
  record = next(r for r in windows.read_index(trained_run["root"]) if _with_gripper(trained_run["root"], r))
  out, scores = tmp_path / "episode.mp4", tmp_path / "scores.json"
  done = _generate(trained_run, "--out", str(out), "--json", str(scores), "--episode",
                   f"{trained_run['root']}:{record['episode_id']}:{record['camera']}:0")
  assert done.returncode == 0, done.stderr[-3000:]
  summary = _summary(done.stdout)
  frames, fps = video_io.read_video(out)
  # Rows: action-flow overlay, generated, ground truth (eval/panels.py), one window of the index.
  assert frames.shape == (record["length"], 3 * record["height"], record["width"], 3)
  assert fps == pytest.approx(16.0)
  assert summary["frames"] == record["length"] and summary["step"] == STEPS
  assert np.isfinite(summary["psnr"]) and -1.0 <= summary["ssim"] <= 1.0
  # The ground-truth row is the window itself (H.264 twice: close, not equal), below its burned-in label.
  window = windows.load_window(trained_run["root"], record).cameras[record["camera"]]
  gt, row = window.video, frames[:, 2 * record["height"]:]
  assert float(metrics.psnr(row[:, 24:], gt[:, 24:], data_range=255.0).mean) > 30.0
  # --json: exactly the printed summary (written atomically: no temporary left beside it), with every metric.
  assert json.loads(scores.read_text()) == summary and sorted(os.listdir(tmp_path)) == ["episode.mp4", "scores.json"]
  epe = {f"{tag}{kind}_{pool}" for tag in ("", "floor_", "static_") for kind in ("epe", "epe480")
         for pool in ("gripper", "robot", "object")}  # this corpus flags its end-effector tracks
  assert {"psnr", "ssim", "psnr_still", "ssim_still"} | epe <= set(summary)
  # The still-frame references, recomputed from the window (the run keeps the stored size: the same frames).
  still = np.broadcast_to(gt[:1], gt[1:].shape)
  assert summary["psnr_still"] == pytest.approx(float(metrics.psnr(still, gt[1:], data_range=255.0).mean), rel=1e-6)
  assert summary["ssim_still"] == pytest.approx(float(metrics.ssim(still, gt[1:], data_range=255.0).mean), rel=1e-6)
  # The static EPE reference, in a loop: every point kept at frame 0, over the pool's tracks visible at
  # frame 0 and the point-frames visible after it (the gripper: the robot tracks flagged end_effector).
  tracks, visible = np.asarray(window.flow.tracks), np.asarray(window.flow.visible)
  robot = (np.asarray(window.flow.category) == 1) & visible[0]
  for pool, members in (("robot", robot), ("gripper", robot & window.end_effector)):
    moved = [np.hypot(*(tracks[t, n] - tracks[0, n])) for t in range(1, len(tracks)) for n in np.flatnonzero(members)
             if visible[t, n]]
    assert moved and summary[f"static_epe_{pool}"] == pytest.approx(float(np.mean(moved)), rel=1e-4, abs=1e-6)
    assert summary[f"epe_{pool}"] >= 0.0 and summary[f"floor_epe_{pool}"] >= 0.0


def _readme_command_example() -> tuple[list[str], dict]:
  """The README's `--command` line (argv after `python -m hydra0_jax.generate`) and its cmd.json."""
  with open(os.path.join(ROOT, "README.md")) as handle:
    section = handle.read().split("## Forward prediction", 1)[1].split("\n## ", 1)[0]
  line = next(text for text in section.splitlines() if text.startswith("python -m hydra0_jax.generate")
              and "--command" in text)
  example = json.loads(section.split("```json", 1)[1].split("```", 1)[0])
  return shlex.split(line)[3:], example


def test_readme_command_example_runs_mjx_and_writes_the_overlay(trained_run, tmp_path):
  """Exactly the README's example (its argv and cmd.json; the demo's paths mapped onto the tiny run, whose
  corpus is the demo's first episodes, and the run's sampler steps) through the CLI: ep000003, the handheld
  gripper, moved through its mocap body in MJX."""
  argv, example = _readme_command_example()
  paths = {"runs/demo": trained_run["workdir"], "cmd.json": str(tmp_path / "cmd.json"),
           "cmd.mp4": str(tmp_path / "cmd.mp4")}
  argv = [paths.get(arg, arg.replace("runs/data/tiny", trained_run["root"])) for arg in argv]
  (tmp_path / "cmd.json").write_text(json.dumps(example))
  episode = argv[argv.index("--episode") + 1]
  scene = generate.rebuild_scene(inference.parse_episode_spec(episode))
  assert scene.embodiment.name == "handheld" and scene.embodiment.effectors[0].mocap_body  # what the README says
  done = subprocess.run([sys.executable, "-m", "hydra0_jax.generate", *argv, "--num-steps", str(NUM_STEPS)],
                        cwd=ROOT, env=subprocess_env(trained_run["cache"]), capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  summary = _summary(done.stdout)
  frames, _ = video_io.read_video(tmp_path / "cmd.mp4")
  rows = len(example["commands"])
  assert frames.shape == (rows + 1, 2 * scene.height, scene.width, 3)  # flow over the generated video, then clean
  assert summary["candidates"] == 1 and summary["frames"] == rows + 1 and summary["tracks"] >= 1


def test_unsupported_scene_is_refused_before_loading_or_compiling(trained_run, tmp_path, capsys):
  """A cloth episode (flex, which MJX lacks): one error naming the episode, the feature and the route that
  works, from main() before the run loads (the checkpoint named does not even exist)."""
  root = trained_run["root"]
  record = next(r for r in windows.read_index(root) if "cloth" in r["task_id"])
  command = tmp_path / "cmd.json"
  command.write_text(json.dumps({"mode": "ee_delta", "commands": [[0.0, 0.0, 0.0, 0.04]] * 4}))
  argv = ["--checkpoint", str(tmp_path / "no_run"), "--episode", f"{root}:{record['episode_id']}", "--command",
          str(command), "--out", str(tmp_path / "cmd.mp4")]
  assert generate.main(argv) == 2
  message = capsys.readouterr().err
  assert f"{root}:{record['episode_id']}: scene: expected a scene MJX can simulate for --command" in message
  assert "flex object(s)" in message and "without --command" in message and "no_run" not in message
  assert not (tmp_path / "cmd.mp4").exists()


def test_load_run_restores_the_trained_parameters(trained_run):
  workdir = trained_run["workdir"]
  loaded = inference.load_run(workdir, devices=1)
  assert loaded.step == STEPS and loaded.job.mesh.size == 1
  assert inference.checkpoint_steps(workdir) == list(range(CHECKPOINT_EVERY, STEPS + 1, CHECKPOINT_EVERY))
  earlier = inference.load_run(workdir, step=CHECKPOINT_EVERY, devices=1)
  abstract, _ = loop._abstract(loop.build_job(loaded.config))
  for step, got in ((STEPS, loaded), (CHECKPOINT_EVERY, earlier)):
    with checkpoint.Checkpointer(checkpoint.checkpoint_dir(workdir), read_only=True) as reader:
      reference = reader.restore(abstract, step).state["params"]  # no EMA and no frozen part in this run
    ref_leaves, got_leaves = jax.tree.leaves(reference), jax.tree.leaves(got.params)
    assert len(ref_leaves) == len(got_leaves) == len(jax.tree.leaves(abstract["params"])) > 0
    for a, b in zip(ref_leaves, got_leaves):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  moved = [not np.array_equal(np.asarray(a), np.asarray(b))
           for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(earlier.params))]
  assert any(moved)  # steps 3 -> 6 trained something: the comparison above can tell steps apart
  # The run's config comes back with the stored values and the defaults of keys it never set.
  assert loaded.config.model.dim == 32 and loaded.config.train.steps == STEPS
  assert loaded.config.eval.shift == 5.0


def test_rebuilt_scene_renders_the_recorded_first_frame(trained_run):
  spec = generate.command_episode(trained_run["root"])
  scene = generate.rebuild_scene(spec)
  rgb, depth, seg = generate.render_start(scene)
  recorded = windows.load_window(spec.root, scene.record).cameras[scene.camera].video[0]
  # Same scene, state, lights and camera: only the corpus' H.264 coding separates the two.
  assert float(metrics.psnr(rgb[None], recorded[None], data_range=255.0).mean) > 25.0
  points = generate.robot_points(scene, depth, seg, num_tracks=5)
  assert 1 <= points.num_points <= 5 and np.all(np.asarray(points.category) == 1)
  # Where the flow starts: each point, moved by its link's pose at the first state and projected in
  # float64, lands on a query pixel centre of the generator's grid at the rendered depth.
  K, T_CW = (np.asarray(a, np.float64) for a in camera.from_mujoco(scene.model, scene.data, scene.camera,
                                                                    scene.width, scene.height))
  body, local = np.asarray(points.body_id), np.asarray(points.local, np.float64)
  world_xyz = scene.data.xpos[body] + np.einsum("nij,nj->ni", scene.data.xmat.reshape(-1, 3, 3)[body], local)
  cam = world_xyz @ T_CW[:3, :3].T + T_CW[:3, 3]
  uv = (cam @ K.T)[:, :2] / cam[:, 2:]
  grid = egomotion.query_grid(scene.height, scene.width, scene.preset.grid, scene.preset.grid)
  assert np.min(np.linalg.norm(uv[:, None] - grid[None], axis=-1), axis=1).max() < 1e-3
  np.testing.assert_allclose(cam[:, 2], depth[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)],
                             rtol=1e-5)


def test_missing_checkpoints_are_errors_naming_the_workdir(trained_run, tmp_path):
  with pytest.raises(ValueError, match=r"nowhere: workdir: .*no such directory"):
    inference.load_run(tmp_path / "nowhere")
  with pytest.raises(ValueError, match=r"checkpoints: expected checkpoints/"):
    inference.load_run(tmp_path)
  with pytest.raises(ValueError, match=r"step: expected one of the committed steps \[3, 6\], got 4"):
    inference.load_run(trained_run["workdir"], step=4)
  done = _generate(trained_run, "--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.mp4"),
                   "--episode", f"{trained_run['root']}:ep000000")
  assert done.returncode == 2 and "no such directory" in done.stderr
  assert not (tmp_path / "x.mp4").exists()


def test_bad_episode_specs_are_errors(trained_run):
  root = trained_run["root"]
  for bad in ("just_a_root", f"{root}:", f"{root}:ep000000:ext0:one", "a:b:c:d:e"):
    with pytest.raises(ValueError, match=r"--episode"):
      inference.parse_episode_spec(bad)
  with pytest.raises(ValueError, match=r"episode: expected one of the indexed episodes .*got 'ep999999'"):
    inference.find_window(inference.parse_episode_spec(f"{root}:ep999999"))
  with pytest.raises(ValueError, match=r"camera: expected one of .*got 'nocam'"):
    inference.find_window(inference.parse_episode_spec(f"{root}:ep000000:nocam"))
  with pytest.raises(ValueError, match=r"window: expected one of \[0\], got 7"):
    inference.find_window(inference.parse_episode_spec(f"{root}:ep000000:ext0:7"))
  with pytest.raises(ValueError, match=r"windows.jsonl: file: expected a window index"):
    inference.find_window(inference.parse_episode_spec(f"{trained_run['workdir']}:ep000000"))


def test_bad_command_files_are_errors(trained_run, tmp_path):
  scene = generate.rebuild_scene(generate.command_episode(trained_run["root"]))
  good = generate.example_command(scene, frames=8)
  spec, commands = generate.read_command(good, scene)
  assert commands.shape == (1, 8, spec.width)
  np.testing.assert_allclose(commands[0], np.asarray(good["commands"], np.float32))
  cases = [({"commands": good["commands"], "speed": 2}, r"keys: .*unknown \['speed'\]"),
           ({"mode": good["mode"], "commands": [row + [0.0] for row in good["commands"]]}, r"commands: expected width"),
           ({"mode": good["mode"], "commands": good["commands"][:6]}, r"commands: expected T rows with T a multiple "
            r"of 4 .*got T = 6"),
           ({"mode": "teleport", "commands": good["commands"]}, r"mode: expected one of"),
           ({"rows": []}, r"commands: expected a JSON object with 'commands'")]
  handheld = generate.rebuild_scene(inference.parse_episode_spec(f"{trained_run['root']}:ep000003"))
  with pytest.raises(ValueError, match=r"command: mode: expected 'ee_delta' for site 'umi_ee', which the mocap body "
                                       r"'umi_target' moves .*use mode 'ee_delta'"):
    generate.read_command({"mode": "joint", "commands": [[0.04]] * 4}, handheld)
  for record, message in cases:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=rf"bad.json: {message}"):
      generate.read_command(str(path), scene)


def test_policy_evaluation_cli_generates_judges_and_resumes(trained_run, tmp_path):
  """eval.policy on the tiny run: 2 policies x 1 task x 1 rollout recorded, generated in one batch, judged;
  the report's pairs agree with the per-rollout lines; a rerun keeps every judged rollout."""
  from hydra0_jax.eval import policy as policy_eval

  out = tmp_path / "policy_eval"
  args = ["--out", str(out), "--checkpoint", trained_run["workdir"], "--policies", "expert,random", "--tasks", "push",
          "--rollouts", "1", "--batch", "2", "--num-steps", str(NUM_STEPS), "--devices", "1", "--no-progress"]
  assert policy_eval.main(args) == 0
  report = json.loads((out / "policy_eval.json").read_text())
  rows = [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines()]
  assert [r["policy"] for r in rows] == ["expert", "random"] and report["step"] == STEPS
  for pair in report["world_model"]["pairs"]:
    mine = [r for r in rows if r["policy"] == pair["policy"]]
    assert pair["reference_successes"] == sum(r["reference"] for r in mine)
    assert pair["generated_successes"] == sum(bool(r["generated"]) for r in mine)
  known = [r for r in rows if r["travel_generated"] is not None and r["travel_truth"] is not None]
  assert report["object_travel"]["rollouts"] == len(known)
  assert report["median_psnr"] == pytest.approx(np.median([r["psnr"] for r in rows]))
  assert all(r["psnr_still"] > 0 for r in rows)  # the still-frame reference of the same windows
  assert (out / "policy_eval.png").stat().st_size > 0 and (out / "judge_on_ground_truth.png").stat().st_size > 0
  judged = sorted((out / "generated").glob("*.json"))
  assert len(judged) == 2 and len(list((out / "generated").glob("*.mp4"))) == 2
  stamps = [p.stat().st_mtime_ns for p in judged]
  assert policy_eval.main(args) == 0
  assert [p.stat().st_mtime_ns for p in judged] == stamps  # nothing regenerated
  with pytest.raises(ValueError, match="corpus seed 0"):
    policy_eval.main(args + ["--seed", "0"])
  # --camera all: every fixed camera generated and judged, verdicts combined (rollouts of a two-camera preset
  # at the tiny run's size; the tiny preset itself has one fixed camera)
  from hydra0_jax.data.synth import generate as synth  # noqa: PLC0415
  from hydra0_jax.train import inference  # noqa: PLC0415

  two = dataclasses.replace(synth.get_preset("tiny"), name="tiny_two_cameras", external_cameras=2, wrist=False)
  root, out2 = str(tmp_path / "two" / "episodes"), str(tmp_path / "two")
  rollouts = policy_eval.plan_rollouts(["expert", "random"], ["push"], 1, ["arm7"])
  policy_eval.record(root, rollouts, preset=two, seed=policy_eval.DEFAULT_SEED, progress=False)
  truth = policy_eval.judge_ground_truth(root, rollouts, camera="all")
  loaded = inference.load_run(trained_run["workdir"], devices=1)
  generated = policy_eval.generate_rollouts(root, out2, loaded, rollouts, camera="all", batch=2,
                                            num_steps=NUM_STEPS, progress=False, write_video=False)
  for t, g in zip(truth, generated):
    cams = sorted(policy_eval.rollout_info(root, t["episode_id"])["judge"])
    assert len(cams) == 2 and t["camera"] == g["camera"] == "all"
    assert sorted(t["cameras"]) == sorted(g["cameras"]) == cams
    assert t["judged"] == policy_eval.combine(t["cameras"].values())
    assert g["generated"] == policy_eval.combine(g["cameras"].values())
    parts = [json.loads((tmp_path / "two" / "generated" / f"{t['episode_id']}.{cam}.json").read_text()) for cam in cams]
    assert [p["generated"] for p in parts] == [g["cameras"][cam] for cam in cams]
    assert g["psnr"] == pytest.approx(np.mean([p["psnr"] for p in parts]))
  assert policy_eval.combine([None, False]) is False and policy_eval.combine([False, True, None]) is True
  assert policy_eval.combine([None, None]) is None
