"""The paired run comparison (eval/compare.py) against scipy's paired t-test, and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from hydra0_jax.eval import compare


def _write(tmp_path, name, scores: dict) -> str:
  run = tmp_path / name
  run.mkdir()
  (run / "summary.json").write_text(json.dumps({"workdir": str(run), "eval": scores}))
  return str(run)


def test_paired_interval_matches_scipys_paired_t_test(tmp_path, capsys):
  rng = np.random.default_rng(0)
  a, b = rng.normal(18, 2, 8), rng.normal(17.5, 2, 8)
  sa, sb = rng.uniform(0.3, 0.6, 8), rng.uniform(0.3, 0.6, 8)
  run_a = _write(tmp_path, "a", {"val/psnr": float(a.mean()), "val/psnr_windows": a.tolist(),
                                 "val/ssim_windows": sa.tolist(), "val/psnr_still_windows": a.tolist()})
  run_b = _write(tmp_path, "b", {"val/psnr_windows": b.tolist(), "val/ssim_windows": sb.tolist(),
                                 "val/psnr_still_windows": b.tolist()})
  with pytest.warns(UserWarning, match=r"records no window ids .* paired by position"):  # written before the ids
    assert compare.main([run_a, run_b, "--confidence", "0.9"]) == 0
  records = {r["metric"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
  assert sorted(records) == ["psnr", "ssim"]  # the still-frame reference is the same for both runs: skipped
  for metric, (x, y) in (("psnr", (a, b)), ("ssim", (sa, sb))):
    want = stats.ttest_rel(x, y).confidence_interval(0.9)
    np.testing.assert_allclose(records[metric]["ci"], [want.low, want.high], rtol=1e-10)
    np.testing.assert_allclose(records[metric]["mean_diff"], np.mean(x - y), rtol=1e-12)
    assert records[metric]["wins"] == int(np.sum(x > y)) and records[metric]["windows"] == 8


def test_windows_pair_by_id_whatever_their_order(tmp_path, capsys):
  rng = np.random.default_rng(1)
  ids = [f"synth/ep{i:06d}/ext0/0:17" for i in range(6)]
  a, b = rng.normal(18, 2, 6), rng.normal(17.5, 2, 6)
  ea, eb = rng.uniform(1, 5, 6), rng.uniform(1, 5, 6)
  ea[2] = np.nan  # an empty EPE pool in one window of run A (None in the summary)
  perm = rng.permutation(6)
  run_a = _write(tmp_path, "a", {"val/window_ids": ids, "val/psnr_windows": a.tolist(),
                                 "val/epe480_gripper_windows": [None if np.isnan(v) else v for v in ea],
                                 "val/floor_epe480_gripper_windows": ea.tolist(),
                                 "val/epe480_object_windows": [None] * 5 + [2.0]})  # one window: skipped
  run_b = _write(tmp_path, "b", {"val/window_ids": [ids[i] for i in perm], "val/psnr_windows": b[perm].tolist(),
                                 "val/epe480_gripper_windows": eb[perm].tolist(),
                                 "val/floor_epe480_gripper_windows": eb[perm].tolist(),
                                 "val/epe480_object_windows": [1.0] * 6})
  assert compare.main([run_a, run_b]) == 0
  records = {r["metric"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
  # The tracker's floor does not depend on the run; an EPE pool in < 2 windows of both has no interval.
  assert sorted(records) == ["epe480_gripper", "psnr"]
  want = stats.ttest_rel(a, b).confidence_interval(0.95)  # B's values back in A's window order
  np.testing.assert_allclose(records["psnr"]["ci"], [want.low, want.high], rtol=1e-10)
  assert records["psnr"]["wins"] == int(np.sum(a > b)) and records["psnr"]["better"] == "higher"
  keep = ~np.isnan(ea)  # the window A has no gripper EPE for is left out of that metric's pairs
  want = stats.ttest_rel(ea[keep], eb[keep]).confidence_interval(0.95)
  np.testing.assert_allclose(records["epe480_gripper"]["ci"], [want.low, want.high], rtol=1e-10)
  assert records["epe480_gripper"]["windows"] == 5 and records["epe480_gripper"]["better"] == "lower"
  assert records["epe480_gripper"]["wins"] == int(np.sum(ea[keep] < eb[keep]))  # lower EPE wins
  # Pairing by position would have compared other windows: a different interval.
  shuffled = compare.paired(a, b[perm])
  assert not np.allclose(shuffled["ci"], records["psnr"]["ci"])


def test_different_window_sets_name_both_runs_and_the_ids(tmp_path):
  ids = [f"synth/ep{i:06d}/ext0/0:17" for i in range(4)]
  run_a = _write(tmp_path, "a", {"val/window_ids": ids, "val/psnr_windows": [1.0, 2.0, 3.0, 4.0]})
  run_b = _write(tmp_path, "b", {"val/window_ids": ids[:3] + ["synth/ep000009/ext0/0:17"],
                                 "val/psnr_windows": [1.0, 2.0, 3.0, 4.0]})
  a, b = compare._summary(run_a), compare._summary(run_b)
  with pytest.raises(ValueError, match=rf"eval\['val/window_ids'\]: expected the same windows in both runs, got 1 "
                     rf"only in {run_a} \['synth/ep000003/ext0/0:17'\] and 1 only in {run_b} "
                     rf"\['synth/ep000009/ext0/0:17'\]"):
    compare.compare(a, b)
  twice = _write(tmp_path, "twice", {"val/window_ids": ids[:3] + ids[:1], "val/psnr_windows": [1.0, 2.0, 3.0, 4.0]})
  with pytest.raises(ValueError, match=r"expected distinct window ids in .*twice, got \['synth/ep000000/ext0/0:17'\]"):
    compare.compare(a, compare._summary(twice))
  short = _write(tmp_path, "short", {"val/window_ids": ids, "val/psnr_windows": [1.0, 2.0, 3.0]})
  with pytest.raises(ValueError, match=r"eval\['val/psnr_windows'\]: expected the same windows in both runs, got 4 "
                     r"in .*a and 3 in .*short for 4 window ids"):
    compare.compare(a, compare._summary(short))


def test_errors_name_the_file_and_field(tmp_path):
  run_a = _write(tmp_path, "a", {"val/psnr_windows": [1.0, 2.0, 3.0]})
  run_b = _write(tmp_path, "b", {"val/psnr_windows": [1.0, 2.0]})
  with pytest.warns(UserWarning, match=r"window_ids'\]: .* records no window ids .* paired by position"):
    with pytest.raises(ValueError, match=r"eval\['val/psnr_windows'\]: expected the same windows in both runs, got "
                       r"3 in .*a and 2 in .*b \(another corpus"):
      compare.compare(compare._summary(run_a), compare._summary(run_b))
  with pytest.raises(ValueError, match=r"nope: summary.json: expected a run's workdir"):
    compare._summary(str(tmp_path / "nope"))
  old = _write(tmp_path, "old", {"val/psnr": 17.0})
  with pytest.raises(ValueError, match=r"expected per-window scores"):
    compare.compare(compare._summary(old), compare._summary(old))
