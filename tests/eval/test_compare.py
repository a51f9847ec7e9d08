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
  assert compare.main([run_a, run_b, "--confidence", "0.9"]) == 0
  records = {r["metric"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
  assert sorted(records) == ["psnr", "ssim"]  # the still-frame reference is the same for both runs: skipped
  for metric, (x, y) in (("psnr", (a, b)), ("ssim", (sa, sb))):
    want = stats.ttest_rel(x, y).confidence_interval(0.9)
    np.testing.assert_allclose(records[metric]["ci"], [want.low, want.high], rtol=1e-10)
    np.testing.assert_allclose(records[metric]["mean_diff"], np.mean(x - y), rtol=1e-12)
    assert records[metric]["wins"] == int(np.sum(x > y)) and records[metric]["windows"] == 8


def test_errors_name_the_file_and_field(tmp_path):
  run_a = _write(tmp_path, "a", {"val/psnr_windows": [1.0, 2.0, 3.0]})
  run_b = _write(tmp_path, "b", {"val/psnr_windows": [1.0, 2.0]})
  with pytest.raises(ValueError, match=r"eval\['val/psnr_windows'\]: expected the same windows in both runs, got 3 and 2"):
    compare.compare(compare._summary(run_a), compare._summary(run_b))
  with pytest.raises(ValueError, match=r"nope: summary.json: expected a run's workdir"):
    compare._summary(str(tmp_path / "nope"))
  old = _write(tmp_path, "old", {"val/psnr": 17.0})
  with pytest.raises(ValueError, match=r"expected per-window scores"):
    compare.compare(compare._summary(old), compare._summary(old))
