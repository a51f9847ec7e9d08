"""The Table 1-style statistics: counts per dataset and embodiment against a corpus built to known numbers."""

from __future__ import annotations

import os

import numpy as np
import pytest
from test_windows import dataset, motion_episode

from hydra0_jax.data import stats, windows


def _corpus(root, rng):
  """arm7: 2 episodes, 33 frames each (4 windows of 8), one of them static; hand: 1 episode of 17 frames
  (2 windows) with a contentless caption and frozen embodiment tracks."""
  episodes = [
      motion_episode(rng, "arm_move", steps=[1.0] * 4, category=[1] * 4, t=33),
      motion_episode(rng, "arm_still", steps=[0.0] * 4, category=[1] * 4, t=33),
      motion_episode(rng, "hand_idle", steps=[0.0, 0.0, 2.0, 2.0], category=[1, 1, 0, 0], caption="unknown",
                     embodiment="hand"),
  ]
  return dataset(root, episodes, embodiments={"arm7": "single arm", "hand": "human hands"})


def test_rows_count_episodes_windows_filters_and_hours(tmp_path):
  root = _corpus(tmp_path / "toy", np.random.default_rng(0))
  windows.build_index(root, window=8, fps=16.0)
  rows = {r["embodiment_id"]: r for r in stats.dataset_rows(root)}
  arm, hand = rows["arm7"], rows["hand"]
  assert (arm["dataset"], arm["embodiment"], arm["license"]) == ("toy", "single arm", "MIT")
  assert (arm["episodes"], arm["windows_before"], arm["windows_after"]) == (2, 8, 4)
  # Static arm windows fail both motion filters (their embodiment tracks are still too).
  assert arm["dropped"] == {"static": 4, "frozen_gripper": 4, "caption": 0}
  assert (hand["episodes"], hand["windows_before"], hand["windows_after"]) == (1, 2, 0)
  # 90th percentile of (0, 0, 14, 14) px passes the static floor; the hand does not move; caption empty.
  assert hand["dropped"] == {"static": 0, "frozen_gripper": 2, "caption": 2}
  assert arm["hours"] == pytest.approx(4 * 8 / 16.0 / 3600)
  assert arm["video_hours"] == pytest.approx(2 * 33 / 16.0 / 3600) and hand["hours"] == 0.0
  total = stats.total_row(list(rows.values()))
  assert (total["episodes"], total["windows_before"], total["windows_after"]) == (3, 10, 4)
  assert total["dropped"] == {"static": 4, "frozen_gripper": 6, "caption": 2}
  windows.build_index(root, window=8, fps=16.0, filters=("static",))
  rows = {r["embodiment_id"]: r for r in stats.dataset_rows(root)}
  assert rows["hand"]["dropped"] == {"static": 0, "frozen_gripper": None, "caption": None}
  assert rows["hand"]["windows_after"] == 2


def test_cli_builds_and_prints_the_table(tmp_path, capsys):
  rng = np.random.default_rng(1)
  _corpus(tmp_path / "a", rng)
  _corpus(tmp_path / "b", rng)
  with pytest.raises(ValueError, match=r"windows\.jsonl: file: expected a window index"):
    stats.main([str(tmp_path / "a")])
  table = stats.main([str(tmp_path), "--build", "--window", "8", "--fps", "16"])
  assert capsys.readouterr().out.strip() == table
  lines = table.splitlines()
  assert lines[0].split()[:3] == ["dataset", "embodiment", "episodes"]
  data = [line.split() for line in lines if line.startswith("toy")]
  assert len(data) == 4  # two datasets x two embodiments
  assert data[0][:9] == ["toy", "single", "arm", "2", "8", "4", "4", "0", "4"]
  assert float(data[0][9]) == pytest.approx(4 * 8 / 16 / 3600, rel=0.01)  # hours of the kept windows
  assert float(data[0][10]) == pytest.approx(2 * 33 / 16 / 3600, rel=0.01)  # all stored video
  assert data[1][:9] == ["toy", "human", "hands", "1", "2", "0", "2", "2", "0"] and data[1][-1] == "MIT"
  total = lines[-1].split()
  assert total[:7] == ["Total", "6", "20", "8", "12", "4", "8"]
  assert float(total[7]) == pytest.approx(8 * 8 / 16 / 3600, rel=0.01)
  assert os.path.isfile(tmp_path / "b" / windows.INDEX_FILE)
  with pytest.raises(ValueError, match="expected a dataset root"):
    stats.main([str(tmp_path / "a" / "episodes")])
