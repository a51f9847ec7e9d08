"""The paper-style table (eval/report.py) from two tiny runs' summaries: rows, references, numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hydra0_jax.eval import report


def _summary(rng, ids, lpips=True):
  n = len(ids)
  e = {"val/windows": n, "val/window_ids": list(ids)}
  for key in ("psnr", "ssim", "psnr_still", "ssim_still", "epe_gripper", "static_epe_gripper", "floor_epe_gripper"):
    e[f"val/{key}_windows"] = rng.normal(10, 2, n).tolist()
    e[f"val/{key}"] = float(np.mean(e[f"val/{key}_windows"]))
  e["val/epe_gripper_windows"][0] = None  # an empty pool in one window
  if lpips:
    e["val/lpips_windows"], e["val/lpips_still_windows"] = rng.uniform(0, 1, n).tolist(), rng.uniform(0, 1, n).tolist()
  return {"workdir": "x", "eval": e}


def test_rows_references_and_numbers(tmp_path):
  rng = np.random.default_rng(0)
  ids = [f"w{i}" for i in range(6)]
  a, b = _summary(rng, ids), _summary(rng, ids[::-1], lpips=False)  # the same windows, another order
  (tmp_path / "a").mkdir()
  (tmp_path / "a" / "summary.json").write_text(json.dumps(a))
  settings = tmp_path / "b.eval.json"
  settings.write_text(json.dumps({"settings": [{"num_steps": 1, **b["eval"]}, {"num_steps": 4, **b["eval"]}]}))
  evaluations = report.load_evaluations(str(tmp_path / "a")) + report.load_evaluations(str(settings), "native")
  assert [label for label, _ in evaluations] == ["a", "native (1 steps)", "native (4 steps)"]
  t = report.table(evaluations)["val"]
  labels = [label for label, _ in t["rows"]]
  assert labels == ["a", "native (1 steps)", "native (4 steps)", "first frame held still",
                    "every track kept at frame 0 (static)", "tracker on the ground truth (floor)"]
  row = dict(t["rows"])
  gripper = np.asarray(a["eval"]["val/epe_gripper_windows"][1:], np.float64)  # the None dropped
  c = row["a"]["epe_gripper"]
  assert c["n"] == 5 and c["mean"] == pytest.approx(gripper.mean())
  assert c["sem"] == pytest.approx(gripper.std(ddof=1) / math.sqrt(5))
  assert row["native (1 steps)"]["lpips"] is None and row["a"]["fvd"] is None
  still = np.asarray(a["eval"]["val/lpips_still_windows"])
  assert row["first frame held still"]["lpips"]["mean"] == pytest.approx(still.mean())
  assert row["first frame held still"]["epe_gripper"] is None
  text = report.markdown(report.table(evaluations))
  assert "LPIPS ↓" in text and "FVD" not in text and "| a | " in text and " ± " in text

  out = tmp_path / "table.md"
  assert report.main([str(tmp_path / "a"), str(settings), "--out", str(out)]) == 0
  assert out.read_text() == report.markdown(report.table(report.load_evaluations(str(tmp_path / "a"))
                                                         + report.load_evaluations(str(settings))))


def test_different_windows_and_bad_files_are_errors(tmp_path):
  rng = np.random.default_rng(1)
  a, b = _summary(rng, ["w0", "w1", "w2"]), _summary(rng, ["w0", "w1", "w9"])
  with pytest.raises(ValueError, match=r"same windows .*'w2'.*'w9'"):
    report.table([("a", a["eval"]), ("b", b["eval"])])
  bad = tmp_path / "bad.json"
  bad.write_text(json.dumps({"steps": 3}))
  with pytest.raises(ValueError, match=r"bad.json: eval / settings: expected .* got \['steps'\]"):
    report.load_evaluations(str(bad))
  with pytest.raises(ValueError, match="no such file"):
    report.load_evaluations(str(tmp_path / "missing"))
  assert report.main([str(bad)]) == 2
