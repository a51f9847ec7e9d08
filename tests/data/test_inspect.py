"""The inspection video: tracks drawn over the frames of a generated episode, written as MP4."""

from __future__ import annotations

import numpy as np

from hydra0_jax.data import inspect, layout, video_io
from hydra0_jax.data.synth import generate


def test_inspect_draws_tracks_over_the_episode(tmp_path):
  root = tmp_path / "corpus"
  ids = generate.generate(str(root), "tiny", 1, seed=3, embodiments=["arm7"], progress=False)
  episode = layout.read_episode(str(root), ids[0], load_extras=False)
  camera = sorted(episode.cameras)[0]
  out = tmp_path / "inspect.mp4"
  inspect.main([str(root), "--episode", ids[0], "--camera", camera, "--out", str(out)])
  frames, fps = video_io.read_video(out)
  raw = episode.cameras[camera].video
  assert frames.shape == raw.shape and fps == episode.fps
  # Drawing changes pixels where visible tracks are (and the caption band), and only adds, never drops frames.
  flow = episode.cameras[camera].flow
  t = int(np.argmax(np.asarray(flow.visible).sum(-1)))
  uv = np.asarray(flow.tracks)[t][np.asarray(flow.visible)[t]]
  rows, cols = np.clip(uv[:, 1].astype(int), 0, raw.shape[1] - 1), np.clip(uv[:, 0].astype(int), 0, raw.shape[2] - 1)
  changed = np.abs(frames[t].astype(int) - raw[t].astype(int)).sum(-1) > 40
  assert uv.shape[0] > 0 and changed[rows, cols].mean() > 0.5
