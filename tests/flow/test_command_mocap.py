"""End-effector deltas on a mocap-driven embodiment (paper §2.1 deployment; a UMI-style handheld gripper).

The scene is the tiny corpus' handheld gripper (episode 3 of seed 0: a free gripper body welded to the
mocap body `umi_target`, three blocks). References: the MuJoCo C API (`mj_step` with the same mocap targets,
`flow.command_cpu.rollout_cpu`) for the MJX rollout, and scipy float64 rotations for the mocap poses the
C API twin sets. ONE jitted MJX rollout (module fixture) is shared; contacts are off, since nothing
touches the gripper in the air and it halves MJX's compile time.
"""

from __future__ import annotations

import copy

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from scipy.spatial.transform import Rotation

from hydra0_jax.data.synth import generate as synth
from hydra0_jax.flow import command

T, SUBSTEPS = 4, 8
GRIP = 0.012  # the finger opening commanded (m): open is 0.04, closed 0


def _wxyz(quat):
  return Rotation.from_quat(np.asarray(quat)[[1, 2, 3, 0]])


@pytest.fixture(scope="module")
def handheld():
  _, name, _, emb, _, model, data = synth.episode_scene("tiny", 0, 3)
  assert name == "handheld" and emb.effectors[0].mocap_body == "umi_target"
  model = copy.deepcopy(model)
  model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
  mujoco.mj_forward(model, data)
  spec = command.CommandSpec.create(model, "ee_delta", site="umi_ee", gripper="umi_gripper", rotation=True,
                                    substeps=SUBSTEPS)
  rng = np.random.default_rng(0)
  commands = np.concatenate([rng.uniform(-0.01, 0.01, (T, 3)), rng.uniform(-0.04, 0.04, (T, 3)),
                             np.full((T, 1), GRIP)], axis=1)
  mjx_model = mjx.put_model(model)
  run = jax.jit(lambda d0, c: command.rollout(mjx_model, d0, c, spec))
  qpos = np.asarray(run(mjx.put_data(model, data), commands.astype(np.float32)), np.float64)
  return dict(model=model, data=data, spec=spec, commands=commands, qpos=qpos)


def test_spec_resolves_the_welded_mocap_body(handheld):
  model, spec = handheld["model"], handheld["spec"]
  assert spec.driver == "mocap" and spec.arm_actuators == ()
  assert spec.mocap_body == model.body("umi_target").id and spec.mocap_id == model.body_mocapid[spec.mocap_body]
  assert spec.gripper_actuator == model.actuator("umi_gripper").id and spec.width == 7
  assert command.CommandSpec.create(model, "ee_delta", site="umi_ee", gripper="umi_gripper").width == 4
  with pytest.raises(ValueError, match=r"mode: expected 'ee_delta' for site 'umi_ee', which the mocap body "
                                       r"'umi_target' moves .*use mode 'ee_delta'"):
    command.CommandSpec.create(model, "joint", site="umi_ee")
  # A site neither an arm nor a weld moves: the table's, if it has one; else a model whose weld is off.
  unwelded = copy.deepcopy(model)
  unwelded.eq_active0[:] = 0
  with pytest.raises(ValueError, match=r"site 'umi_ee': expected joint actuators on its kinematic chain or a "
                                       r"mocap body welded to it, got neither"):
    command.CommandSpec.create(unwelded, "ee_delta", site="umi_ee", gripper="umi_gripper")


def test_mjx_rollout_matches_c_api_mj_step(handheld):
  model, data, spec = handheld["model"], handheld["data"], handheld["spec"]
  poses = []
  reference = command.rollout_cpu(model, data, handheld["commands"], spec, mocap_out=poses)
  got = handheld["qpos"]
  assert got.shape == reference.shape == (T + 1, model.nq)
  moved = np.abs(reference[-1] - reference[0]).max()
  assert moved > 0.02  # the gripper did move: a frozen rollout cannot pass the comparison below
  np.testing.assert_allclose(got, reference, atol=2e-4 * max(1.0, moved))  # float32 MJX against float64 C
  # The mocap poses the C twin set, against scipy in float64: the site's reference pose (its first pose,
  # plus the integrated world-frame deltas, rotations about the site) with the site's offset in the mocap frame.
  mujoco.mj_kinematics(model, data)
  i, site = spec.mocap_id, spec.site_id
  start = _wxyz(data.mocap_quat[i])
  offset = start.inv().apply(data.site_xpos[site] - data.mocap_pos[i])
  assert len(poses) == T * SUBSTEPS
  turn, ref = start, data.site_xpos[site].copy()
  for t, row in enumerate(handheld["commands"]):
    ref, turn = ref + row[:3], Rotation.from_rotvec(row[3:6]) * turn
    pos, quat = poses[(t + 1) * SUBSTEPS - 1]
    np.testing.assert_allclose(pos[i], ref - turn.apply(offset), atol=1e-12)
    assert (_wxyz(quat[i]) * turn.inv()).magnitude() < 1e-9


def test_site_follows_the_commanded_pose_and_the_fingers_the_gripper(handheld):
  model, data, spec, qpos = handheld["model"], handheld["data"], handheld["spec"], handheld["qpos"]
  mujoco.mj_kinematics(model, data)
  ref, turn = data.site_xpos[spec.site_id].copy(), Rotation.from_matrix(data.site_xmat[spec.site_id].reshape(3, 3))
  state = mujoco.MjData(model)
  for t, row in enumerate(handheld["commands"]):
    ref, turn = ref + row[:3], Rotation.from_rotvec(row[3:6]) * turn
    state.qpos[:] = qpos[t + 1]
    mujoco.mj_kinematics(model, state)
    # The weld drags the body after its target (solref 0.01 s): millimetres and a few milliradians behind.
    lag = np.linalg.norm(state.site_xpos[spec.site_id] - ref)
    lag_rad = (Rotation.from_matrix(state.site_xmat[spec.site_id].reshape(3, 3)) * turn.inv()).magnitude()
    assert lag < 0.01 and lag_rad < 0.05, (t, lag, lag_rad)
  fingers = [model.jnt_qposadr[model.joint(f"umi_finger_{side}_joint").id] for side in ("left", "right")]
  gap = np.abs(qpos[:, fingers] - GRIP)  # [T + 1, 2]: each finger closes on the commanded opening, frame by frame
  assert np.all(gap[0] > 0.02) and np.all(np.diff(gap, axis=0) < 0) and np.all(gap[-1] < 0.7 * gap[0])


def test_zero_command_holds_the_recorded_pose(handheld):
  """A zero delta keeps the mocap target where it was (C API): the gripper hangs where the state put it."""
  model, data, spec = handheld["model"], handheld["data"], handheld["spec"]
  hold = np.zeros((T, spec.width))
  hold[:, -1] = data.ctrl[spec.gripper_actuator]
  poses = []
  qpos = command.rollout_cpu(model, data, hold, spec, mocap_out=poses)
  for pos, quat in poses:
    np.testing.assert_allclose(pos, data.mocap_pos, atol=1e-12)
    np.testing.assert_allclose(quat, data.mocap_quat, atol=1e-12)
  hand = slice(0, model.jnt_qposadr[model.joint("umi_finger_right_joint").id] + 1)  # free joint + fingers
  assert model.jnt_qposadr[model.joint("umi_free").id] == 0
  np.testing.assert_allclose(qpos[-1, hand], qpos[0, hand], atol=2e-3)  # (the blocks fall: contacts are off)
