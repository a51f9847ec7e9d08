"""`python -m hydra0_jax.eval` (eval/runner.py) on a tiny run's two checkpoints: the per-window lines score
what the written (bit-exact) videos show, the report and the summary are their means, a killed evaluation
resumes to the same numbers without generating the finished batches again, other settings are refused,
imported tracks of the same videos give the fallback tracker's EPE, and the page loads its table and every
video in headless Chromium."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import av
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(__file__)))
import tiny_run  # noqa: E402

from hydra0_jax.eval import compare, metrics, runner, tracking  # noqa: E402
from hydra0_jax.train import inference  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
WINDOWS, BATCH, PANELS = 3, 2, 2
NAMES = ("tiny@2", "tiny@4")


@pytest.fixture(scope="module")
def run(tmp_path_factory, tiny_corpus):
  """A tiny run with checkpoints at steps 2 and 4 and a periodic evaluation at each."""
  base = tmp_path_factory.mktemp("eval_runner")
  workdir = base / "tiny"
  root = tiny_run.copy_corpus(tiny_corpus, base / "data")
  config = tiny_run.write_config(base / "config.py", workdir, root, {
      "train.steps": 4, "train.checkpoint_every": 2, "train.sample_every": 2, "eval.lpips": "",
      "eval.panel_windows": 1, "data.eval_splits": ("train", "val")})  # the tiny corpus has no val episodes
  done = subprocess.run([sys.executable, "-m", "hydra0_jax.train", f"--config={config}"], cwd=ROOT,
                        env=tiny_run.subprocess_env(), capture_output=True, text=True, timeout=900)
  assert done.returncode == 0, done.stderr[-3000:]
  return str(workdir)


def _argv(run, out, *extra):
  return ["--checkpoint", f"{run}@2", "--checkpoint", run, "--windows", str(WINDOWS), "--batch", str(BATCH),
          "--panels", str(PANELS), "--devices", "1", "--quiet", "--lpips", "none", "--out", str(out), *extra]


def _clip_stats(clips) -> np.ndarray:
  """3 statistics per clip: the FVD extractor of these tests (the CPU cannot afford 224-pixel I3D here;
  the I3D itself is tests/eval/test_fvd.py's)."""
  x = np.asarray(clips, np.float64)
  return np.stack([x.mean(axis=(1, 2, 3, 4)), x[:, -1].std(axis=(1, 2, 3)), (x[:, -1] - x[:, 0]).mean(axis=(1, 2, 3))], 1)


class _StubI3D:
  def features(self, clips):
    return _clip_stats(clips)


@pytest.fixture(scope="module")
def evaluated(run, tmp_path_factory):
  """Both checkpoints evaluated with every metric (FVD through `_StubI3D`) and the tracking export."""
  import warnings  # noqa: PLC0415

  from hydra0_jax.eval import frechet  # noqa: PLC0415

  out = tmp_path_factory.mktemp("eval_out") / "eval"
  with pytest.MonkeyPatch.context() as patch, warnings.catch_warnings():
    patch.setattr(runner.CheckpointEvaluation, "_load_i3d", lambda self: _StubI3D() if self.settings.fvd else None)
    warnings.simplefilter("ignore", frechet.FewSamplesWarning)  # 3 clips of 3 features
    assert runner.main(_argv(run, out, "--export-tracking", "--fvd")) == 0
  return out


def _read_video(path) -> np.ndarray:
  with av.open(str(path)) as container:
    return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _lines(folder) -> list[dict]:
  return [json.loads(line) for line in open(os.path.join(folder, runner.WINDOWS_FILE))]


def test_windows_score_the_written_videos_and_the_report_is_their_mean(evaluated):
  for name in NAMES:
    folder = evaluated / name
    lines = _lines(folder)
    summary = json.loads((folder / "summary.json").read_text())
    counts = {split: summary["eval"][f"{split}/windows"] for split in ("val", "heldout")}
    assert counts["val"] == WINDOWS and 1 <= counts["heldout"] <= WINDOWS  # the tiny corpus has 2 held-out windows
    assert sorted((r["split"], r["index"]) for r in lines) == sorted((s, i) for s, n in counts.items() for i in range(n))
    assert summary["step"] == int(name.split("@")[1])
    for r in lines:
      # The exported videos are lossless: numpy float64 PSNR of them is the line's PSNR.
      base = folder / "tracking" / r["split"] / f"{r['index']:04d}"
      generated, gt = _read_video(f"{base}.generated.mp4"), _read_video(f"{base}.gt.mp4")
      mse = ((generated[1:].astype(np.float64) - gt[1:].astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
      assert r["psnr"] == pytest.approx(float(np.mean(10 * np.log10(255.0 ** 2 / mse))), rel=1e-4)
      still = np.broadcast_to(gt[:1], gt[1:].shape).astype(np.float64)
      mse = ((still - gt[1:]) ** 2).mean(axis=(1, 2, 3))
      assert r["psnr_still"] == pytest.approx(float(np.mean(10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12)))),
                                              rel=1e-4)
      ssim = metrics.ssim(generated[1:], gt[1:], data_range=255.0).mean
      assert r["ssim"] == pytest.approx(float(ssim), abs=1e-5)
      queries = np.load(f"{base}.queries.npy")
      assert queries.ndim == 2 and queries.shape[1] == 3 and (queries[:, 0] == 0).all()
    for split in ("val", "heldout"):
      rows = sorted((r for r in lines if r["split"] == split), key=lambda r: r["index"])
      assert summary["eval"][f"{split}/window_ids"] == [r["window_id"] for r in rows]
      for key in ("psnr", "ssim", "epe_robot", "floor_epe_robot", "static_epe_object"):
        values = [r[key] for r in rows if r.get(key) is not None]
        assert summary["eval"][f"{split}/{key}"] == pytest.approx(np.mean(values), rel=1e-9)
        assert summary["eval"][f"{split}/{key}_windows"] == [r.get(key) for r in rows]
  # The report: one row per checkpoint, then the references; each cell mean ± s.e. of the lines.
  text = (evaluated / "report.md").read_text()
  val = [r for r in _lines(evaluated / NAMES[1]) if r["split"] == "val"]
  psnr = np.asarray([r["psnr"] for r in val])
  cell = f"{psnr.mean():.2f} ± {psnr.std(ddof=1) / np.sqrt(psnr.size):.2f}"
  rows = [line for line in text.splitlines() if line.startswith("| ")]
  labels = [line.split("|")[1].strip() for line in rows]
  assert labels == ["", *NAMES, "first frame held still", "every track kept at frame 0 (static)",
                    "tracker on the ground truth (floor)"] * 2
  assert cell in rows[2]
  # eval.compare pairs two evaluations window by window.
  pairs = compare.compare(compare._summary(str(evaluated / NAMES[1])), compare._summary(str(evaluated / NAMES[0])))
  assert any(p.get("metric") == "psnr" and p.get("windows") == WINDOWS for p in pairs)


def test_a_killed_evaluation_resumes_to_the_same_numbers(run, evaluated, tmp_path, monkeypatch, capsys):
  out = tmp_path / "eval"
  shutil.copytree(evaluated, out)
  folder = out / NAMES[1]
  lines = (folder / runner.WINDOWS_FILE).read_text().splitlines(keepends=True)
  # Killed while appending the last val batch (window 2): its line is torn; heldout was never reached.
  val = [line for line in lines if '"split": "val"' in line]
  (folder / runner.WINDOWS_FILE).write_text("".join(val[:2]) + val[2][:40])
  os.remove(folder / "summary.json")
  monkeypatch.setattr(runner.CheckpointEvaluation, "_load_i3d", lambda self: _StubI3D() if self.settings.fvd else None)
  calls = []
  original = runner.CheckpointEvaluation._generate
  monkeypatch.setattr(runner.CheckpointEvaluation, "_generate",
                      lambda self, *a: calls.append((self.settings.name, a[:2])) or original(self, *a))
  assert runner.main(_argv(run, out, "--fvd")) == 0
  # tiny@2 was complete; tiny@4 generates val batch 1 (its window 2) and the heldout batches (2 windows: one).
  assert calls == [(NAMES[1], (0, 1)), (NAMES[1], (1, 0))]
  before = json.loads((evaluated / NAMES[1] / "summary.json").read_text())["eval"]
  after = json.loads((folder / "summary.json").read_text())["eval"]
  for key, value in before.items():
    if key.endswith("_windows") or key in ("val/psnr", "heldout/psnr", "val/epe_robot", "val/fvd", "heldout/fvd"):
      np.testing.assert_allclose(np.asarray(after[key], np.float64), np.asarray(value, np.float64), rtol=1e-5,
                                 err_msg=key)
  # Other settings into the same folder: an error naming the file, the field and both values.
  capsys.readouterr()
  assert runner.main(_argv(run, out, "--fvd", "--num-steps", "3")) == 2
  err = capsys.readouterr().err
  assert "settings.json: num_steps: expected 2" in err and "got 3" in err
  # The decoding's still_detail_tau is a setting too. A folder written before the key existed reads as its
  # default (0), so it resumes as it was and refuses another value.
  for name in NAMES:
    path = out / name / "settings.json"
    record = json.loads(path.read_text())
    assert record.pop("still_detail_tau") == 0.0  # the tiny run's own
    path.write_text(json.dumps(record))
  assert runner.main(_argv(run, out, "--fvd")) == 0
  capsys.readouterr()
  assert runner.main(_argv(run, out, "--fvd", "--still-detail-tau", "0.5")) == 2
  err = capsys.readouterr().err
  assert "settings.json: still_detail_tau: expected 0.0" in err and "got 0.5" in err
  # ... and the value reaches the model that decodes (rollout.decode reads model.still_detail_tau).
  record = {k: v for k, v in json.loads((folder / "settings.json").read_text()).items() if k != "schema"}
  settings = runner.Settings(**{**record, "splits": tuple(record["splits"]), "still_detail_tau": 0.5})
  evaluation = runner.CheckpointEvaluation(inference.load_run(run, devices=1), settings, str(tmp_path / "tau"),
                                           progress=False)
  assert evaluation.job.model.still_detail_tau == 0.5 and evaluation.config.model.still_detail_tau == 0.5


def test_imported_tracks_of_the_exported_videos_give_the_fallback_epe(run, evaluated, tmp_path, monkeypatch):
  """An external tracker's files: here the fallback tracker itself run on the exported videos and written
  in CoTracker's layout; scoring them (on the exported videos, `--videos-from`: nothing is generated again)
  must reproduce the evaluation's own EPE, and its PSNR exactly."""
  tracks = tmp_path / "tracks"
  folder = evaluated / NAMES[1]
  counts = {s: json.loads((folder / "summary.json").read_text())["eval"][f"{s}/windows"] for s in ("val", "heldout")}
  for split, count in counts.items():
    os.makedirs(tracks / split)
    for index in range(count):
      base = folder / "tracking" / split / f"{index:04d}"
      queries = np.load(f"{base}.queries.npy")
      for kind in ("generated", "gt"):
        video = _read_video(f"{base}.{kind}.mp4")
        uv, visible = tracking.track_video(video, queries[:, 1:] + 0.5)
        np.savez(tracks / split / f"{index:04d}.{kind}.npz", tracks=uv - 0.5, visibility=visible)
  out = tmp_path / "imported"
  argv = ["--checkpoint", run, "--name", NAMES[1], "--windows", str(WINDOWS), "--batch", str(BATCH), "--panels", "0",
          "--devices", "1", "--quiet", "--lpips", "none", "--out", str(out), "--tracks", str(tracks)]
  monkeypatch.setattr(runner.CheckpointEvaluation, "_generate", lambda *a: pytest.fail("generated again"))
  assert runner.main(argv + ["--videos-from", str(evaluated)]) == 0
  ours = json.loads((folder / "summary.json").read_text())["eval"]
  imported = json.loads((out / NAMES[1] / "summary.json").read_text())["eval"]
  assert json.loads((out / NAMES[1] / "settings.json").read_text())["tracker"] == str(tracks)
  assert imported["val/psnr_windows"] == ours["val/psnr_windows"]
  stored = {k: v for k, v in json.loads((out / NAMES[1] / "settings.json").read_text()).items() if k != "schema"}
  other = runner.Settings(**{**stored, "seed": 1, "splits": tuple(stored["splits"])})
  with pytest.raises(ValueError, match=r"settings.json: seed: expected 1 \(what this evaluation would generate\), got 0"):
    runner.check_videos_from(str(folder), other)
  for split in ("val", "heldout"):
    for key in ("epe_robot", "floor_epe_robot", "epe_object", "floor_epe_object"):
      if f"{split}/{key}" in ours:
        assert imported[f"{split}/{key}"] == pytest.approx(ours[f"{split}/{key}"], abs=1e-3), (split, key)


def test_the_page_shows_the_table_and_plays_every_video(evaluated):
  browser = shutil.which("chromium-headless-shell") or shutil.which("chromium")
  if browser is None:
    pytest.skip("no headless Chromium (make sysdeps installs chromium-headless-shell)")
  page = evaluated / "index.html"
  done = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000",
                         "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
  assert done.returncode == 0, done.stderr[-2000:]
  dom = done.stdout
  videos = 2 * PANELS * len(NAMES)  # per split (both have >= PANELS windows), per evaluation
  assert dom.count("<video") == videos
  assert f'data-videos-loaded="{videos}"' in dom and 'data-videos-failed="0"' in dom, dom[:400]
  assert dom.count('<table class="metrics"') == 2 and all(f"<td>{name}</td>" in dom for name in NAMES)
  assert "first frame held still" in dom
  # The training curves the run logged (two periodic evaluations), as images the page references.
  for name in ("val_psnr.png", "heldout_ssim.png", "loss.png"):
    assert f'src="plots/{name}"' in dom and (evaluated / "plots" / name).stat().st_size > 1000


def test_fvd_over_the_windows_features(evaluated):
  """--fvd: each window's clip features are stored as it is scored, and the split's FVD is the Fréchet
  distance of all of them against the ground truth's, with the still-frame reference."""
  from hydra0_jax.eval import frechet, fvd  # noqa: PLC0415

  folder = evaluated / NAMES[1]
  summary = json.loads((folder / "summary.json").read_text())["eval"]
  for split in ("val", "heldout"):
    features = {"generated": [], "gt": [], "still": []}
    for index in range(summary[f"{split}/windows"]):
      base = folder / "tracking" / split / f"{index:04d}"
      gt = _read_video(f"{base}.gt.mp4")
      for name, video in (("generated", _read_video(f"{base}.generated.mp4")), ("gt", gt),
                          ("still", np.broadcast_to(gt[:1], gt.shape))):
        features[name].append(_clip_stats(fvd.video_clips(video)))
    want = {k: np.concatenate(v) for k, v in features.items()}
    assert summary[f"{split}/fvd_clips"] == len(want["gt"]) >= summary[f"{split}/windows"]
    assert summary[f"{split}/fvd"] == pytest.approx(frechet.frechet_distance_features(want["gt"], want["generated"]),
                                                    rel=1e-6)
    assert summary[f"{split}/fvd_still"] == pytest.approx(frechet.frechet_distance_features(want["gt"], want["still"]),
                                                          rel=1e-6)
  assert "| FVD ↓ |" in (evaluated / "report.md").read_text()
