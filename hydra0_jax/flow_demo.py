"""`python -m hydra0_jax.flow_demo --out DIR`: a command becomes action flow, and action flow a motion condition.

The whole deployment lane of the paper's method figure on the built-in arm scene (§2.1-2.2):
1. sample surface points of the arm (embodiment) and of the blocks (object) visible in frame 0;
2. execute an end-effector command (reach above a block, descend, close the gripper, lift) through the
   MJX controller-and-physics rollout — one jit from commands to tracks + ray-cast visibility;
3. build C_motion = (M, g) by pooling into latent frames and splatting first-frame features (Gaussian
   weights, top-2, presence gate); with no VAE in this demo, the "latent" is the frame-0 RGB image
   average-pooled over 8x8 pixel cells, so M shows the first-frame colours carried along the tracks;
4. write `flow_demo.mp4`: the rendered video with tracks drawn over it (coloured by category, fading
   trails) | the presence gate g as a heat map | the propagated features M.

`--backend cpu` runs the same command through the MuJoCo C API and depth-buffer visibility instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from hydra0_jax.data import video_io  # noqa: E402
from hydra0_jax.data.synth import arm  # noqa: E402
from hydra0_jax.flow import command, draw, kinematic, motion, surface, video, visibility  # noqa: E402
from hydra0_jax.flow.tracks import OBJECT  # noqa: E402

LATENT_STRIDE = 8  # pixels per latent cell, as Wan2.1's VAE


def pick_and_lift_command(frames: int) -> np.ndarray:
  """End-effector deltas [frames, 4] (dx, dy, dz, gripper opening) for reach -> descend -> grasp -> lift.

  From the home pose (gripper 0.2 m above the table at x = 0.42) to block0 at (0.45, -0.12).
  """
  if frames < 16:
    raise ValueError(f"frames: expected >= 16 for the pick-and-lift script, got {frames}")
  reach, descend, grasp = int(frames * 0.3), int(frames * 0.25), int(frames * 0.15)
  lift = frames - reach - descend - grasp
  rows = []
  rows += [(0.03 / reach, -0.12 / reach, 0.0, arm.GRIPPER_OPEN)] * reach
  rows += [(0.0, 0.0, -0.16 / descend, arm.GRIPPER_OPEN)] * descend
  rows += [(0.0, 0.0, 0.0, 0.0)] * grasp
  rows += [(0.0, 0.0, 0.16 / lift, 0.0)] * lift
  return np.asarray(rows, np.float32)


def render_frames(model, qpos, camera: str, width: int, height: int) -> np.ndarray:
  data = mujoco.MjData(model)
  renderer = mujoco.Renderer(model, height, width)
  try:
    frames = []
    for q in qpos:
      data.qpos[:] = q
      mujoco.mj_forward(model, data)
      renderer.update_scene(data, camera=camera)
      frames.append(renderer.render().copy())
  finally:
    renderer.close()
  return np.stack(frames)


def stand_in_latent(frame0: np.ndarray) -> np.ndarray:
  """Frame 0 average-pooled over LATENT_STRIDE^2 cells, in [-1, 1]: [h, w, 3] (a VAE-free stand-in)."""
  h, w = frame0.shape[0] // LATENT_STRIDE, frame0.shape[1] // LATENT_STRIDE
  cells = frame0[: h * LATENT_STRIDE, : w * LATENT_STRIDE].reshape(h, LATENT_STRIDE, w, LATENT_STRIDE, 3)
  return cells.mean(axis=(1, 3)).astype(np.float32) / 127.5 - 1.0


def run(out: str, *, frames: int = 32, width: int = 416, height: int = 240, camera: str = "front",
        robot_points: int = 384, object_points: int = 64, backend: str = "mjx", seed: int = 0) -> dict:
  if width % LATENT_STRIDE or height % LATENT_STRIDE:
    raise ValueError(f"width/height: expected multiples of {LATENT_STRIDE}, got {width}x{height}")
  if (frames % 4) != 0:
    raise ValueError(f"frames: expected a multiple of 4 (T = frames + 1 = 1 + 4(K - 1)), got {frames}")
  os.makedirs(out, exist_ok=True)
  timings = {}
  model, data = arm.arm_scene(num_blocks=2)
  t0 = time.perf_counter()
  points = surface.concat_points(
      surface.sample_visible_points(model, data, camera, width, height, arm.ROBOT_ROOT, robot_points, seed=seed),
      surface.sample_visible_points(model, data, camera, width, height, ["block0", "block1"], object_points,
                                    seed=seed + 1, category=OBJECT))
  timings["sample_points_s"] = time.perf_counter() - t0

  spec = command.CommandSpec.create(model, "ee_delta", site=arm.EE_SITE)
  commands = pick_and_lift_command(frames)
  t0 = time.perf_counter()
  if backend == "mjx":
    command_to_flow = command.make_command_to_flow(model, points, camera, width, height, spec, visibility="ray")
    tracks, visible, qpos = jax.block_until_ready(command_to_flow(data, commands[None]))
    qpos = np.asarray(qpos[0], np.float64)
    flow = command.command_flow(command_to_flow, data, commands)
  elif backend == "cpu":
    qpos = command.rollout_cpu(model, data, commands, spec)
    flow = kinematic.recorded_flow(model, qpos, points, camera, width, height, backend="cpu", depth="render")
  else:
    raise ValueError(f"backend: expected 'mjx' or 'cpu', got {backend!r}")
  timings["command_to_flow_s"] = time.perf_counter() - t0

  rgb = render_frames(model, qpos, camera, width, height)
  # The paper's visibility test (rendered depth buffer, 1.2 cm, 3x3) as a cross-check of the ray casts.
  depth_flow = kinematic.recorded_flow(model, qpos, points, camera, width, height, backend="cpu", depth="render")
  agree = float((np.asarray(flow.visible) == np.asarray(depth_flow.visible))[:, np.asarray(points.valid)].mean())

  t0 = time.perf_counter()
  first_latent = stand_in_latent(rgb[0])
  M, g = jax.block_until_ready(motion.motion_condition(first_latent, flow.tracks, flow.visible, width=width,
                                                       height=height))
  timings["motion_condition_s"] = time.perf_counter() - t0
  M, g = np.asarray(M), np.asarray(g)

  # Video frame t belongs to latent frame ceil(t / 4) (architecture.md §3).
  latent_of_frame = (np.arange(rgb.shape[0]) + 3) // 4
  overlay = draw.label(draw.draw_tracks(rgb, flow.tracks, flow.visible, flow.category), "action flow")
  gate = draw.label(draw.heatmap(g[latent_of_frame], (width, height)), "presence gate g")
  feats = draw.label(draw.features_to_rgb(M[latent_of_frame], (width, height)), "propagated features M")
  panel = np.concatenate([overlay, gate, feats], axis=2)
  video_path = video_io.write_mp4(os.path.join(out, "flow_demo.mp4"), panel, fps=16)
  tracks_path = os.path.join(out, "flow.npz")
  video.save_tracks(tracks_path, flow)

  category = np.asarray(flow.category)
  vis = np.asarray(flow.visible)
  summary = {
      "video": video_path, "tracks": tracks_path, "backend": backend, "frames": int(rgb.shape[0]),
      "latent_frames": int(M.shape[0]), "latent_grid": list(M.shape[1:3]), "size": [width, height],
      "tracks_embodiment": int((category == 1).sum()), "tracks_object": int((category == 2).sum()),
      "visible_fraction_last_frame": float(vis[-1][category >= 0].mean()),
      "ray_vs_depth_buffer_visibility_agreement": agree,
      "gate_mean_last_latent": float(g[-1].mean()), **{k: round(v, 3) for k, v in timings.items()},
  }
  with open(os.path.join(out, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  return summary


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="runs/demo")
  parser.add_argument("--frames", type=int, default=32, help="command length; the video has frames + 1")
  parser.add_argument("--width", type=int, default=416)
  parser.add_argument("--height", type=int, default=240)
  parser.add_argument("--camera", default="front", choices=["front", "side", "wrist"])
  parser.add_argument("--backend", default="mjx", choices=["mjx", "cpu"])
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  summary = run(args.out, frames=args.frames, width=args.width, height=args.height, camera=args.camera,
                backend=args.backend, seed=args.seed)
  print(json.dumps(summary, indent=2))
  print(f"\nwrote {summary['video']} (tracks | presence gate | propagated features), {summary['tracks']}, "
        f"{os.path.join(args.out, 'summary.json')}", file=sys.stderr)


if __name__ == "__main__":
  main()
