"""Benchmark of the geometry-aware flow route (paper §2.1, Eq. kinematic_projection) on MJX vs the C API.

`python -m hydra0_jax.bench flow_kinematic [--quick] [--iters N]` prints one JSON line per measurement:

- `route=recorded`: recorded states qpos[B, 81, nq] -> flow of 1024 points on the 7-DoF arm scene at
  480p (MJX forward kinematics + projection + ray-cast visibility, one jit), for B in {1, 64, 256}, next
  to the C API route on the host (`kinematic.recorded_flow` backend "cpu": `mj_kinematics`, projection,
  `mj_multiRay` per frame, one candidate at a time). The MJX line carries its agreement with it (track
  error, visibility mismatches). Target on one H100: 256 x 81 x 1024 under 50 ms.
- `route=command`: the deployment route, ee_delta commands[B, 80, 7] -> 80 x 25 MJX physics steps ->
  81-frame flow, for B in {1, 64}.

Rays are cast only against the arm's and the table's collision geoms (the blocks do not occlude the arm
from the front camera, and each extra geom costs every ray). `--quick`: B = 1, 8 frames, 64 points.
"""

from __future__ import annotations

import argparse
import copy
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hydra0_jax.bench.common import compiled_temp_bytes, emit, peak_device_bytes, time_fn
from hydra0_jax.data.synth.arm import HOME_ARM_QPOS, ROBOT_ROOT, arm_scene
from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import command, kinematic
from hydra0_jax.flow.surface import SurfacePoints, body_subtree

FULL = dict(recorded_batches=(1, 64, 256), command_batches=(1, 64), frames=81, points=1024)
QUICK = dict(recorded_batches=(1,), command_batches=(1,), frames=8, points=64)
WIDTH, HEIGHT = 832, 480
TOL = 0.012


def _ray_sampled_points(model, data, camera, num_points, seed=0):
  """Visible surface points without a renderer: the first hit of rays through random pixels.

  Half of them aim at the arm's pixels (a projected-bounding-box guess refined by rejection), as the
  embodiment mode of the sampler would; the rest anywhere in the image (table, blocks, arm).
  """
  rng = np.random.default_rng(seed)
  K, T_CW = camera_lib.from_mujoco(model, data, camera, WIDTH, HEIGHT)
  origin = data.cam_xpos[camera_lib.camera_id(model, camera)]
  arm = set(body_subtree(model, ROBOT_ROOT).tolist())
  floor = model.geom("floor").id
  picked_body, picked_local, picked_geom = [], [], []
  geomid = np.zeros(1, np.int32)
  while len(picked_body) < num_points:
    uv = rng.uniform([0, 0], [WIDTH, HEIGHT])
    ray_cam = np.linalg.inv(K) @ np.array([uv[0], uv[1], 1.0])
    direction = T_CW[:3, :3].T @ ray_cam
    dist = mujoco.mj_ray(model, data, origin, direction, None, 1, -1, geomid)
    if dist < 0 or geomid[0] == floor:
      continue
    body = int(model.geom_bodyid[geomid[0]])
    if len(picked_body) < num_points // 2 and body not in arm:
      continue
    world = origin + dist * direction
    picked_body.append(body)
    picked_geom.append(int(geomid[0]))
    picked_local.append(data.xmat[body].reshape(3, 3).T @ (world - data.xpos[body]))
  body = np.asarray(picked_body)
  category = np.where(np.isin(body, list(arm)), 1, np.where(body > 0, 2, 0)).astype(np.int8)
  return SurfacePoints.create(body, np.asarray(picked_local), np.asarray(picked_geom), category)


def _recorded_qpos(model, data, batch, frames, seed=0):
  """Smooth joint-space motions around the home pose (what FK + rays cost does not depend on)."""
  rng = np.random.default_rng(seed)
  t = np.arange(frames)[None, :, None] / 16.0
  amplitude = rng.uniform(0.05, 0.35, (batch, 1, 7))
  omega = rng.uniform(0.5, 3.0, (batch, 1, 7))
  phase = rng.uniform(0, 2 * np.pi, (batch, 1, 7))
  qpos = np.broadcast_to(data.qpos, (batch, frames, model.nq)).copy()
  qpos[..., :7] = HOME_ARM_QPOS + amplitude * (np.sin(omega * t + phase) - np.sin(phase))
  return qpos


def _ray_geoms(model):
  arm = set(body_subtree(model, ROBOT_ROOT).tolist())
  return [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in arm] + [model.geom("table").id]


def _cpu_flow(model, points, camera, qpos, ray_geoms, tol=TOL):
  """The team's C API route (`kinematic.recorded_flow`, backend "cpu", `mj_multiRay` visibility), one
  candidate at a time, on a model copy whose group 0 holds just `ray_geoms` (the MJX side's selection)."""
  ray_model = copy.deepcopy(model)
  ray_model.geom_group[:] = np.where(np.isin(np.arange(model.ngeom), ray_geoms), 0, 1)
  # Its small jnp projection step would otherwise run on the GPU, where float32 dots default to TF32
  # (measured: 0.23 px off at 480p); the baseline is the host's alone.
  with jax.default_device(jax.devices("cpu")[0]):
    flows = [kinematic.recorded_flow(ray_model, q, points, camera, WIDTH, HEIGHT, backend="cpu", depth="ray",
                                     tol=tol, geomgroup=(1, 0, 0, 0, 0, 0)) for q in qpos]
  return np.stack([np.asarray(f.tracks) for f in flows]), np.stack([np.asarray(f.visible) for f in flows])


def run(argv: list[str] | None = None) -> list[dict]:
  parser = argparse.ArgumentParser(prog="python -m hydra0_jax.bench flow_kinematic")
  parser.add_argument("--quick", action="store_true", help="B = 1, 8 frames, 64 points (CPU smoke run)")
  parser.add_argument("--iters", type=int, default=None, help="timed calls per MJX measurement")
  parser.add_argument("--warmup", type=int, default=None, help="untimed calls first (compile excluded)")
  parser.add_argument("--camera", default="front")
  parser.add_argument("--skip-command", action="store_true", help="recorded route only")
  parser.add_argument("--cpu-max-batch", type=int, default=256, help="largest B timed on the CPU loop")
  args = parser.parse_args(argv or [])
  spec = QUICK if args.quick else FULL
  iters = args.iters if args.iters is not None else (2 if args.quick else 10)
  warmup = args.warmup if args.warmup is not None else (1 if args.quick else 3)
  if iters < 1 or warmup < 0:
    raise SystemExit(f"flow_kinematic: --iters expected >= 1 and --warmup >= 0, got {iters} and {warmup}")
  frames, num_points = spec["frames"], spec["points"]
  model, data = arm_scene(num_blocks=2)
  points = _ray_sampled_points(model, data, args.camera, num_points)
  ray_geoms = _ray_geoms(model)
  base = dict(frames=frames, points=num_points, camera=args.camera, image=[WIDTH, HEIGHT], visibility="ray",
              ray_geoms=len(ray_geoms), tol=TOL)
  records = []

  states_to_flow = command.make_states_to_flow(model, points, args.camera, WIDTH, HEIGHT, tol=TOL, ray_geoms=ray_geoms)
  for batch in spec["recorded_batches"]:
    qpos = _recorded_qpos(model, data, batch, frames, seed=batch)
    qpos_device = jnp.asarray(qpos, jnp.float32)
    timing = time_fn(lambda: states_to_flow(qpos_device), warmup=warmup, iters=iters)
    tracks, visible = (np.asarray(x) for x in states_to_flow(qpos_device))
    derived = dict(points_frames_per_s=batch * frames * num_points / timing["median_s"],
                   temp_bytes=compiled_temp_bytes(states_to_flow, qpos_device), peak_device_bytes=peak_device_bytes(),
                   visible_fraction=float(visible.mean()))
    cpu_timing = None
    if batch <= args.cpu_max_batch:
      cpu_iters = iters if batch == 1 else 1
      start = time.perf_counter()
      cpu_tracks, cpu_visible = _cpu_flow(model, points, args.camera, qpos, ray_geoms)
      first = time.perf_counter() - start
      cpu_timing = time_fn(lambda: _cpu_flow(model, points, args.camera, qpos, ray_geoms), warmup=0,
                           iters=cpu_iters) if cpu_iters > 1 else dict(median_s=first, min_s=first, max_s=first, iters=1)
      valid = np.asarray(points.category) >= 0
      both = visible & cpu_visible
      derived.update(
          speedup_vs_cpu=cpu_timing["median_s"] / timing["median_s"],
          max_track_error_px_vs_cpu=float(np.abs(tracks - cpu_tracks)[..., valid, :][both[..., valid]].max(initial=0)),
          visible_mismatch_fraction_vs_cpu=float((visible != cpu_visible).mean()))
    if batch == 256:
      derived.update(target_s=0.05, meets_target=timing["median_s"] < 0.05)
    records.append(emit("flow.kinematic", dict(route="recorded", impl="mjx", batch=batch, **base), timing, **derived))
    if cpu_timing is not None:
      records.append(emit("flow.kinematic", dict(route="recorded", impl="cpu_c_api", batch=batch, **base), cpu_timing,
                          points_frames_per_s=batch * frames * num_points / cpu_timing["median_s"]))

  if args.skip_command:
    return records
  ee_spec = command.CommandSpec.create(model, "ee_delta", rotation=True)
  command_to_flow = command.make_command_to_flow(model, points, args.camera, WIDTH, HEIGHT, ee_spec, tol=TOL,
                                                 ray_geoms=ray_geoms)
  data0 = command_to_flow.initial_data(data)
  for batch in spec["command_batches"]:
    rng = np.random.default_rng(batch)
    commands = np.zeros((batch, frames - 1, ee_spec.width), np.float32)
    commands[..., :3] = rng.uniform(-0.004, 0.004, (batch, 1, 3))  # a straight move per candidate
    commands[..., 3:6] = rng.uniform(-0.01, 0.01, (batch, 1, 3))
    commands[..., 6] = rng.uniform(0.0, 0.04, (batch, 1))
    commands_device = jnp.asarray(commands)
    fn = lambda: command_to_flow.jitted(data0, commands_device)  # noqa: E731 - validated once below
    _, _, qpos = command_to_flow(data0, commands)  # validates, compiles, and is the warm-up
    # The same commands through the C API: how far MJX physics lands from MuJoCo's (arm joints). Both
    # agree to ~2e-6 rad until a contact: the B = 1 candidate drives the hand into the table at frame
    # ~61, after which the two contact solvers part (~2e-2 rad, the same on MJX-CPU and MJX-GPU).
    reference = command.rollout_cpu(model, data, commands[0], ee_spec)
    arm_error = float(np.abs(np.asarray(qpos[0, :, :7]) - reference[:, :7]).max())
    timing = time_fn(fn, warmup=min(warmup, 1), iters=max(1, iters // 2))
    steps = batch * (frames - 1) * ee_spec.substeps
    records.append(emit(
        "flow.kinematic", dict(route="command", impl="mjx", batch=batch, mode="ee_delta", substeps=ee_spec.substeps,
                               **base), timing,
        points_frames_per_s=batch * frames * num_points / timing["median_s"],
        physics_steps_per_s=steps / timing["median_s"], traces=command_to_flow.traces,
        max_arm_qpos_error_vs_c_api=arm_error,
        temp_bytes=compiled_temp_bytes(command_to_flow.jitted, data0, commands_device),
        peak_device_bytes=peak_device_bytes()))
  return records


def main(argv: list[str]) -> None:
  run(argv)
