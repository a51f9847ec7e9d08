"""Tests of the deployment route (paper §2.1): command -> MJX controller-and-physics rollout -> flow.

References are independent of the code under test: the MuJoCo C API (`mj_step`, `mj_jacSite` in
`rollout_cpu`; `mj_kinematics`, `mj_camlight`, `mj_ray` for the flow), numpy float64 projection written
from Eq. (kinematic_projection), and surface points taken from MuJoCo's renderer (depth + segmentation).

MJX on CPU compiles slowly (tens of seconds per function), so the file builds two jitted functions
once (module fixtures) and the tests share them: an ee_delta command -> flow batch (B = 2, T = 4, the
moving wrist camera, two blocks) and a joint-mode rollout on the arm alone.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hydra0_jax.data.synth.arm import ROBOT_ROOT, arm_scene
from hydra0_jax.flow import camera as camera_lib
from hydra0_jax.flow import command, kinematic
from hydra0_jax.flow.surface import SurfacePoints

W, H = 160, 120
T, B = 4, 2
SUBSTEPS = 8  # fewer than the 25 of 16 fps: the control law and causality do not depend on it
TOL = 0.012


def _subtree(model, root: int) -> set[int]:
  bodies = {root}
  for b in range(model.nbody):
    if int(model.body_parentid[b]) in bodies:
      bodies.add(b)
  return bodies


def rendered_points(model, data, camera, num_points, seed, padding=2):
  """Surface points from the renderer's depth + segmentation at frame 0, attached to their bodies."""
  renderer = mujoco.Renderer(model, H, W)
  renderer.enable_depth_rendering()
  renderer.update_scene(data, camera=camera)
  depth = renderer.render().copy()
  renderer.disable_depth_rendering()
  renderer.enable_segmentation_rendering()
  renderer.update_scene(data, camera=camera)
  seg = renderer.render().copy()
  renderer.close()
  K, T_CW = camera_lib.from_mujoco(model, data, camera, W, H)
  floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
  ii, jj = np.nonzero((seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & (seg[..., 0] >= 0) & (seg[..., 0] != floor))
  pick = np.random.default_rng(seed).choice(len(ii), num_points, replace=False)
  ii, jj = ii[pick], jj[pick]
  uv = np.stack([jj + 0.5, ii + 0.5], -1)
  x = np.linalg.inv(K) @ np.concatenate([uv, np.ones((num_points, 1))], 1).T * depth[ii, jj]
  world = (T_CW[:3, :3].T @ (x - T_CW[:3, 3:4])).T
  geom = seg[ii, jj, 0]
  body = model.geom_bodyid[geom]
  local = np.einsum("nji,nj->ni", data.xmat[body].reshape(-1, 3, 3), world - data.xpos[body])
  arm = _subtree(model, model.body(ROBOT_ROOT).id)
  category = np.where(np.isin(body, list(arm)), 1, np.where(body > 0, 2, 0))
  pad = lambda a, v: np.concatenate([a, np.full((padding,) + a.shape[1:], v, a.dtype)])
  return SurfacePoints.create(pad(body, 0), pad(local, 0.0), pad(geom, -1), pad(category, -1))


def reference_flow(model, points, camera, qpos, ray_geoms, tol=TOL):
  """C API + numpy float64: FK, Eq. (kinematic_projection), and mj_ray occlusion. Also the hit margin."""
  ref_model = copy.deepcopy(model)
  keep = np.isin(np.arange(model.ngeom), ray_geoms)
  ref_model.geom_group[:] = np.where(keep, 0, 1)  # cast only against ray_geoms
  data = mujoco.MjData(ref_model)
  cid = camera_lib.camera_id(model, camera)
  K = camera_lib.intrinsics_from_mujoco(model, cid, W, H)
  body = np.maximum(np.asarray(points.body_id), 0)
  local = np.asarray(points.local, np.float64)
  valid = np.asarray(points.category) >= 0
  tracks, visible, margin = [], [], []
  for q in qpos:
    data.qpos[:] = q
    mujoco.mj_kinematics(ref_model, data)
    mujoco.mj_comPos(ref_model, data)
    mujoco.mj_camlight(ref_model, data)
    world = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat[body].reshape(-1, 3, 3), local)
    R_wc = data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    p_cam = (world - data.cam_xpos[cid]) @ R_wc
    uv = (K[:2, :2] @ (p_cam[:, :2] / p_cam[:, 2:]).T).T + K[:2, 2]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    free, gap = np.ones(len(world), bool), np.full(len(world), np.inf)
    for n, point in enumerate(world):
      vec = point - data.cam_xpos[cid]
      hit = mujoco.mj_ray(ref_model, data, data.cam_xpos[cid], vec, np.array([1, 0, 0, 0, 0, 0], np.uint8), 1, -1,
                          np.zeros(1, np.int32))
      if hit >= 0:
        gap[n] = hit * np.linalg.norm(vec) - (np.linalg.norm(vec) - tol)
        free[n] = gap[n] >= 0
    tracks.append(uv)
    visible.append(valid & (p_cam[:, 2] > 0) & inside & free)
    margin.append(np.abs(gap))
  return np.array(tracks), np.array(visible), np.array(margin)


def ee_commands(rng, spec, count):
  """Small per-frame deltas (<= 6 mm, <= 0.03 rad) and a gripper away from the fingers' contact."""
  cmd = np.zeros((count, T, spec.width))
  cmd[..., :3] = rng.uniform(-0.006, 0.006, (count, T, 3))
  cmd[..., 3:6] = rng.uniform(-0.03, 0.03, (count, T, 3))
  cmd[..., 6] = rng.uniform(0.015, 0.04, (count, T))
  return cmd


@pytest.fixture(scope="module")
def flow_setup():
  """The one command -> flow function most tests share: ee_delta with rotation, B = 2 candidates, T = 4,
  the wrist camera (it moves with the hand, so extrinsics are per frame), points rendered at frame 0,
  with half of the table points sunk 10 cm below the table top (in view, depth > 0, but occluded)."""
  model, data = arm_scene(num_blocks=2)
  spec = command.CommandSpec.create(model, "ee_delta", rotation=True, substeps=SUBSTEPS)
  points = rendered_points(model, data, "wrist", 36, seed=3)
  sunk = np.asarray(points.geom_id) == model.geom("table").id
  sunk[np.flatnonzero(sunk)[::2]] = False
  points = points.replace(local=points.local.at[:, 2].add(jnp.where(jnp.asarray(sunk), -0.1, 0.0)))
  ray_geoms = [g for g in range(model.ngeom) if g != model.geom("floor").id]
  fn = command.make_command_to_flow(model, points, "wrist", W, H, spec, ray_geoms=ray_geoms)
  commands = ee_commands(np.random.default_rng(0), spec, B)
  out = [np.asarray(x) for x in fn(data, commands)]
  return dict(model=model, data=data, spec=spec, points=points, sunk=sunk, fn=fn, commands=commands, out=out,
              ray_geoms=ray_geoms)


@pytest.fixture(scope="module")
def joint_setup():
  """The arm alone with contacts off: nothing touches at these poses, and it halves MJX's compile time."""
  model, data = arm_scene(num_blocks=0)
  model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
  spec = command.CommandSpec.create(model, "joint")
  mjx_model = mjx.put_model(model)
  run = jax.jit(lambda d0, c: command.rollout(mjx_model, d0, c, spec))
  return model, data, spec, mjx_model, run


# ----------------------------------------------------------------------------- controller spec

def test_spec_resolves_the_arm_scene():
  model, _ = arm_scene(num_blocks=1)
  joint = command.CommandSpec.create(model, "joint")
  assert joint.width == model.nu == 8
  assert joint.substeps == round(1.0 / (16 * model.opt.timestep)) == 25
  ee = command.CommandSpec.create(model, "ee_delta")
  names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in ee.arm_actuators]
  assert names == [f"a{i}" for i in range(1, 8)]  # resolved from actuator_trnid; the fingers drop out
  assert [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.dof_jntid[d]) for d in ee.arm_dof_adr] == [
      f"j{i}" for i in range(1, 8)]
  assert ee.gripper_actuator == model.actuator("gripper").id
  assert ee.width == 4 and command.CommandSpec.create(model, "ee_delta", rotation=True).width == 7
  assert command.CommandSpec.create(model, "ee_delta", gripper=None).width == 3
  assert ee.arm_lower[3] == pytest.approx(model.jnt_range[model.joint("j4").id, 0])
  hash(ee)  # static: usable as a jit closure constant


def test_spec_bad_input():
  model, _ = arm_scene(num_blocks=0)
  with pytest.raises(ValueError, match=r"site: expected one of the model's sites \['ee'\], got 'tcp'"):
    command.CommandSpec.create(model, "ee_delta", site="tcp")
  with pytest.raises(ValueError, match="gripper: expected one of the model's actuators"):
    command.CommandSpec.create(model, "ee_delta", gripper="claw")
  with pytest.raises(ValueError, match=r"mode: expected one of \('joint', 'ee_delta'\), got 'torque'"):
    command.CommandSpec.create(model, "torque")
  with pytest.raises(ValueError, match="fps: expected a whole number of timesteps"):
    command.CommandSpec.create(model, "joint", fps=15.0)  # 26.67 steps per frame
  with pytest.raises(ValueError, match="substeps: expected >= 1, got 0"):
    command.CommandSpec.create(model, "joint", substeps=0)
  with pytest.raises(ValueError, match="damping: expected > 0"):
    command.CommandSpec.create(model, "ee_delta", damping=0.0)


def test_commands_bad_input(flow_setup):
  spec, fn, data = flow_setup["spec"], flow_setup["fn"], flow_setup["data"]
  good = flow_setup["commands"]
  with pytest.raises(ValueError, match=r"commands: expected width 7 for mode 'ee_delta' .*, got width 4"):
    fn(data, good[..., :4])
  joint = command.CommandSpec.create(flow_setup["model"], "joint")
  with pytest.raises(ValueError, match=r"commands: expected width 8 for mode 'joint' .*, got width 7"):
    command.check_commands(good[0], joint, batched=False)
  bad = good.copy()
  bad[1, 2, 0] = np.nan
  with pytest.raises(ValueError, match=r"commands: expected finite values, got nan at index \(1, 2, 0\)"):
    fn(data, bad)
  with pytest.raises(ValueError, match=r"commands: expected shape \[B, T, width\], got \(4, 7\)"):
    fn(data, good[0])
  with pytest.raises(ValueError, match=r"commands: expected shape \[T, width\], got \(2, 4, 7\)"):
    command.command_flow(fn, data, good)
  with pytest.raises(ValueError, match="T >= 1"):
    fn(data, good[:, :0])
  with pytest.raises(ValueError, match=r"qpos0: expected finite values of shape \[nq=23\], got \(9,\)"):
    fn(np.zeros(9), good)
  with pytest.raises(ValueError, match="visibility: expected 'ray' or 'none', got 'depth'"):
    command.make_states_to_flow(flow_setup["model"], flow_setup["points"], "front", W, H, visibility="depth")
  with pytest.raises(ValueError, match="ray_geoms: expected geom names or ids"):
    command.make_states_to_flow(flow_setup["model"], flow_setup["points"], "front", W, H, ray_geoms=["wall"])
  with pytest.raises(ValueError, match="camera: expected one of the model's cameras"):
    command.make_states_to_flow(flow_setup["model"], flow_setup["points"], "top", W, H)


# ----------------------------------------------------------------------------- rollout vs the C API

def test_joint_rollout_matches_c_api_and_converges(joint_setup):
  model, data, spec, mjx_model, run = joint_setup
  rng = np.random.default_rng(1)
  target = data.ctrl.copy()
  target[:7] += rng.uniform(-0.08, 0.08, 7)  # kp * 0.08 = 32 N: below the 80 N force limit (no clipping)
  target[7] = 0.025
  frames = 6
  commands = np.tile(target, (frames, 1))
  qpos = np.asarray(run(mjx.put_data(model, data), jnp.asarray(commands, jnp.float32)))
  reference = command.rollout_cpu(model, data, commands, spec)
  # float32 MJX vs float64 C on the same integrator: rounding (~1e-7) compounds over 150 steps of a
  # well-damped servo, measured ~3e-7 rad; 2e-5 leaves margin, while an off-by-one frame or substep
  # in the command timing shows up at >= 1e-3 rad.
  np.testing.assert_allclose(qpos, reference, atol=2e-5)
  assert qpos.shape == (frames + 1, model.nq)
  np.testing.assert_array_equal(qpos[0], data.qpos.astype(np.float32))
  error = np.abs(reference[:, :7] - target[:7]).max(axis=1)
  assert np.all(np.diff(error[1:]) < 0) and error[-1] < 0.25 * error[0]  # converges towards the targets
  long = command.rollout_cpu(model, data, np.tile(target, (24, 1)), spec)
  assert np.abs(long[-1, :7] - target[:7]).max() < 0.01 * np.abs(target[:7] - data.qpos[:7]).max()
  fingers = long[-1, 7:9]
  np.testing.assert_allclose(fingers, 0.025, atol=1e-3)  # the gripper servo and the finger coupling


def test_ee_rollout_matches_c_api(flow_setup):
  model, data, spec = flow_setup["model"], flow_setup["data"], flow_setup["spec"]
  qpos = flow_setup["out"][2]
  for b in range(B):
    reference = command.rollout_cpu(model, data, flow_setup["commands"][b], spec)
    # The arm touches nothing, so its joints agree as closely as the arm alone; the blocks rest on the
    # table, where MJX's and C's contact solvers differ slightly (sub-millimetre).
    np.testing.assert_allclose(qpos[b, :, :9], reference[:, :9], atol=1e-4)
    np.testing.assert_allclose(qpos[b, :, 9:], reference[:, 9:], atol=2e-3)
    assert np.abs(reference[-1, :7] - reference[0, :7]).max() > 1e-2  # the command moved the arm


# ----------------------------------------------------------------------------- controller behaviour (C API)

def _ee_pose(model, qpos):
  data = mujoco.MjData(model)
  pos, mat = [], []
  for q in qpos:
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    pos.append(data.site_xpos[0].copy())
    mat.append(data.site_xmat[0].reshape(3, 3).copy())
  return np.array(pos), np.array(mat)


@pytest.mark.parametrize("rotation", [False, True])
def test_ee_delta_follows_small_deltas(rotation):
  from scipy.spatial.transform import Rotation

  model, data = arm_scene(num_blocks=0)
  spec = command.CommandSpec.create(model, "ee_delta", rotation=rotation)
  rng = np.random.default_rng(2 + rotation)
  move, hold = 10, 8
  step = rng.normal(size=3)
  step *= 0.005 / np.linalg.norm(step)  # 5 mm per frame = 8 cm/s at 16 fps
  turn = rng.normal(size=3)
  turn *= 0.02 / np.linalg.norm(turn)
  commands = np.zeros((move + hold, spec.width))
  commands[:move, :3] = step
  if rotation:
    commands[:move, 3:6] = turn
  commands[:, -1] = 0.04
  pos, mat = _ee_pose(model, command.rollout_cpu(model, data, commands, spec))
  per_frame = np.diff(pos, axis=0)[:move] @ step / (step @ step)
  # The position servos lag about 1.5 frames; past that each frame follows its delta within 20%.
  assert np.all(np.abs(per_frame[4:] - 1.0) < 0.2), per_frame
  np.testing.assert_allclose(pos[-1] - pos[0], move * step, atol=0.02 * move * 0.005)  # closed loop: no drift
  if rotation:
    achieved = Rotation.from_matrix(mat[-1] @ mat[0].T).as_rotvec()
    np.testing.assert_allclose(achieved, move * turn, atol=0.03 * move * 0.02)
  # Open loop (the delta alone each frame) moves the right way but loses the lag every frame.
  open_spec = command.CommandSpec.create(model, "ee_delta", rotation=rotation, closed_loop=False)
  open_pos, _ = _ee_pose(model, command.rollout_cpu(model, data, commands, open_spec))
  travel = open_pos[-1] - open_pos[0]
  assert travel @ step / (np.linalg.norm(travel) * np.linalg.norm(step)) > 0.98
  assert 0.2 < np.linalg.norm(travel) / (move * 0.005) < 0.9


def test_gripper_opens_and_closes():
  model, data = arm_scene(num_blocks=0)
  spec = command.CommandSpec.create(model, "ee_delta")
  commands = np.zeros((16, spec.width))
  commands[:8, 3] = 0.0  # close
  commands[8:, 3] = 0.04  # open
  qpos = command.rollout_cpu(model, data, commands, spec)
  fingers = qpos[:, 7:9]
  assert np.all(fingers[8] < 0.004), fingers[8]
  assert np.all(fingers[-1] > 0.036), fingers[-1]
  pos, _ = _ee_pose(model, qpos)
  assert np.abs(pos - pos[0]).max() < 2e-3  # zero deltas: the hand stays put while the fingers move


# ----------------------------------------------------------------------------- command -> flow

def test_flow_equals_recorded_route_on_the_rollout(flow_setup):
  tracks, visible, qpos = flow_setup["out"]
  points = flow_setup["points"]
  assert tracks.shape == (B, T + 1, points.category.shape[0], 2) and tracks.dtype == np.float32
  assert visible.shape == (B, T + 1, points.category.shape[0]) and visible.dtype == np.bool_
  for b in range(B):
    ref_tracks, ref_visible, margin = reference_flow(flow_setup["model"], points, "wrist", qpos[b],
                                                     flow_setup["ray_geoms"])
    valid = np.asarray(points.category) >= 0
    # float32 FK + projection vs float64: ~1e-5 px at these distances; 2e-3 px still catches any frame
    # or body mix-up (those move points by pixels).
    np.testing.assert_allclose(tracks[b][:, valid], ref_tracks[:, valid], atol=2e-3)
    clear = margin > 1e-3  # hits within 1 mm of the tolerance may round either way in float32
    np.testing.assert_array_equal(visible[b][clear], ref_visible[clear])
    assert not visible[b][:, ~valid].any()  # padding is never visible
    # The team's recorded route (C API backend, ray visibility against every geom: the floor, the one
    # geom left out here, lies below the table top) on the states the command produced.
    recorded = kinematic.recorded_flow(flow_setup["model"], qpos[b], points, "wrist", W, H, backend="cpu",
                                       depth="ray", tol=TOL)
    np.testing.assert_allclose(tracks[b][:, valid], np.asarray(recorded.tracks)[:, valid], atol=2e-3)
    np.testing.assert_array_equal(visible[b][clear], np.asarray(recorded.visible)[clear])
  assert np.abs(tracks[:, -1] - tracks[:, 0])[..., valid, :].max() > 1.0  # the camera moved with the hand


def test_rays_hide_points_behind_the_table(flow_setup):
  """The sunk points are in the image with depth > 0: the ray test alone hides them."""
  tracks, visible, _ = flow_setup["out"]
  sunk = flow_setup["sunk"]
  assert sunk.sum() >= 3 and not visible[..., sunk].any()
  _, unoccluded, _ = reference_flow(flow_setup["model"], flow_setup["points"], "wrist", flow_setup["out"][2][0],
                                    ray_geoms=[])  # no geom to hit: depth > 0 & inside the image alone
  assert unoccluded[:, sunk].sum() >= 3 * (T + 1)
  # Some table points the renderer showed lie behind the camera mount 2 cm from the lens, inside the
  # renderer's near clip plane but not hidden from a ray: the ray test is the physical one.
  surface = (np.asarray(flow_setup["points"].geom_id) == flow_setup["model"].geom("table").id) & ~sunk
  assert visible[:, 0, surface].sum() >= 2 * 5


def test_causal_in_the_commands(flow_setup):
  """Candidate 1 = candidate 0 with commands[k:] changed: frames <= k are identical, frame k + 1 moves."""
  fn, data = flow_setup["fn"], flow_setup["data"]
  k = 1
  base = flow_setup["commands"][0]
  changed = base.copy()
  changed[k:] = ee_commands(np.random.default_rng(7), flow_setup["spec"], 1)[0, k:]
  tracks, visible, qpos = (np.asarray(x) for x in fn(data, np.stack([base, changed])))
  for a in (tracks, visible, qpos):
    np.testing.assert_array_equal(a[0, :k + 1], a[1, :k + 1])
  assert np.abs(qpos[0, k + 1] - qpos[1, k + 1]).max() > 1e-4
  valid = np.asarray(flow_setup["points"].category) >= 0
  assert np.abs(tracks[0, k + 1, valid] - tracks[1, k + 1, valid]).max() > 0.05


def test_batch_equals_single_candidates_without_retracing(flow_setup):
  """Each row of a batch equals the candidate run alone (here: next to a copy of itself), one trace."""
  fn, data, commands = flow_setup["fn"], flow_setup["data"], flow_setup["commands"]
  batch = flow_setup["out"]
  alone = [np.asarray(x) for x in fn(data, np.stack([commands[1], commands[1]]))]
  for got, want in zip(alone, batch):
    np.testing.assert_allclose(got[0], want[1], atol=1e-6)
    np.testing.assert_array_equal(got[0], got[1])
  swapped = [np.asarray(x) for x in fn(data, commands[::-1])]
  for got, want in zip(swapped, batch):
    np.testing.assert_allclose(got, want[::-1], atol=1e-6)
  assert fn.traces == 1  # new command values (and the same shapes) reuse the one compiled function
  assert fn.jitted._cache_size() == 1


def test_command_flow_builds_a_validated_action_flow(flow_setup):
  """`command_flow` for one candidate; the compiled batch call is stubbed with the fixture's first row
  (a real B = 1 call would compile a second function: ~40 s of MJX on CPU)."""
  fn = copy.copy(flow_setup["fn"])
  fn.jitted = lambda data0, commands: tuple(jnp.asarray(x[:1]) for x in flow_setup["out"])
  flow = command.command_flow(fn, flow_setup["data"], flow_setup["commands"][0])
  tracks, visible, _ = flow_setup["out"]
  assert (flow.width, flow.height, flow.num_frames) == (W, H, T + 1)
  np.testing.assert_array_equal(np.asarray(flow.tracks), tracks[0])
  np.testing.assert_array_equal(np.asarray(flow.visible), visible[0])
  np.testing.assert_array_equal(np.asarray(flow.category), np.asarray(flow_setup["points"].category))
  with pytest.raises(ValueError, match=r"commands: expected width 7 for mode 'ee_delta'.*, got width 8"):
    command.command_flow(fn, flow_setup["data"], np.zeros((T, 8)))

