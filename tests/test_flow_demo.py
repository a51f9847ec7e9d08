"""The flow demo end to end at a tiny size (C API backend; the MJX path is covered by test_command)."""

from __future__ import annotations

import json

import numpy as np

from hydra0_jax import flow_demo as demo
from hydra0_jax.data import video_io
from hydra0_jax.flow import video


def test_demo_writes_video_tracks_and_summary(tmp_path):
  summary = demo.run(str(tmp_path), frames=16, width=128, height=96, robot_points=64, object_points=16,
                     backend="cpu")
  frames, fps = video_io.read_video(summary["video"])
  assert frames.shape == (17, 96, 3 * 128, 3) and fps == 16
  flow = video.load_tracks(summary["tracks"], layout="native")
  assert flow.num_frames == 17 and (flow.width, flow.height) == (128, 96)
  assert summary["latent_frames"] == 5 and summary["latent_grid"] == [12, 16]
  assert summary["tracks_embodiment"] > 0 and summary["tracks_object"] > 0
  # The arm moves: its distal tracks travel several pixels over the clip (the base barely moves).
  tracks, vis, cat = np.asarray(flow.tracks), np.asarray(flow.visible), np.asarray(flow.category)
  both = vis[0] & vis[-1] & (cat == 1)
  assert both.any() and np.percentile(np.linalg.norm(tracks[-1, both] - tracks[0, both], axis=-1), 90) > 2.0
  # The gate panel is not blank where the tracks are.
  assert summary["gate_mean_last_latent"] > 0.0
  assert json.loads((tmp_path / "summary.json").read_text())["video"] == summary["video"]
