"""`python -m hydra0_jax.data.inspect DIR --episode ID [--camera NAME] [--out FILE]`: an episode for people.

Writes an MP4 of one episode camera with its action-flow tracks drawn over the frames (coloured by
category — embodiment orange, object cyan, scene grey — with fading trails) and the caption, task and
success label written on every frame, so a person can check a corpus or a converted dataset by eye.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from hydra0_jax.data import layout, video_io
from hydra0_jax.flow import draw


def render_episode(root, episode_id: str, camera: str | None = None, *, max_points: int = 256,
                   trail: int = 8) -> tuple[np.ndarray, float, str]:
  """(frames[T, H, W, 3] uint8 with tracks and captions drawn, fps, camera name)."""
  episode = layout.read_episode(root, episode_id, cameras=None if camera is None else [camera], load_extras=False)
  name = camera if camera is not None else sorted(episode.cameras)[0]
  data = episode.cameras[name]
  flow = data.flow
  frames = draw.draw_tracks(data.video, flow.tracks, flow.visible, flow.category, trail=trail, radius=1,
                            max_points=max_points)
  success = {True: "success", False: "failure", None: "unlabelled"}[episode.success]
  frames = draw.label(frames, f"{episode.caption} [{episode.task_id}, {success}]")
  return frames, float(episode.fps), name


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.data.inspect", description=__doc__.splitlines()[0])
  parser.add_argument("root", help="dataset root (the folder with manifest.json)")
  parser.add_argument("--episode", required=True)
  parser.add_argument("--camera", default=None, help="camera name (default: the first one)")
  parser.add_argument("--out", default=None, help="output MP4 (default: ROOT/inspect/<episode>_<camera>.mp4)")
  parser.add_argument("--max-points", type=int, default=256)
  args = parser.parse_args(argv)
  frames, fps, camera = render_episode(args.root, args.episode, args.camera, max_points=args.max_points)
  out = args.out or os.path.join(args.root, "inspect", f"{args.episode}_{camera}.mp4")
  video_io.write_mp4(out, frames, fps=fps)
  print(f"wrote {out} ({frames.shape[0]} frames, {frames.shape[2]}x{frames.shape[1]}, camera {camera})", file=sys.stderr)


if __name__ == "__main__":
  main()
