"""flow/camera.py against MuJoCo's renderer (segmentation centroids) and numpy float64 projection."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hydra0_jax.data.synth.arm import arm_scene, arm_scene_xml
from hydra0_jax.flow import camera

PROBE_GROUP = 5  # the probe sphere is the only geom in this group, so nothing occludes it in the mask

CAMERA_XML = f"""<mujoco>
  <visual><global offwidth="320" offheight="240"/></visual>
  <worldbody>
    <camera name="fovy_cam" pos="0.1 -0.2 0.3" xyaxes="0.96 0.28 0 -0.1 0.34 0.93" fovy="55"/>
    <camera name="sensor_cam" pos="-0.1 0.1 0.2" xyaxes="1 0 0 0 0.9 0.44" focal="0.004 0.0045"
            sensorsize="0.0064 0.0048" resolution="160 120" principal="0.0007 -0.0004"/>
    <body name="probe" mocap="true"><geom type="sphere" size="0.03" group="{PROBE_GROUP}"/></body>
  </worldbody>
</mujoco>"""


def _probe_centroid(model, data, cam, width, height):
  """Segmentation centroid of the probe in continuous pixels (pixel (i, j) centred at (j + .5, i + .5))."""
  option = mujoco.MjvOption()
  option.geomgroup[:] = 0
  option.geomgroup[PROBE_GROUP] = 1
  renderer = mujoco.Renderer(model, height, width)
  try:
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=cam, scene_option=option)
    seg = renderer.render()
  finally:
    renderer.close()
  rows, cols = np.nonzero(seg[..., 0] >= 0)
  assert rows.size > 20, "probe should cover a blob of pixels"
  assert rows.min() > 0 and cols.min() > 0 and rows.max() < height - 1 and cols.max() < width - 1
  return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def _place_probe(model, data, cam, point_cam):
  """Puts the mocap probe at an OpenCV camera-frame point of camera `cam`; returns its world position."""
  cid = camera.camera_id(model, cam)
  R_wc = data.cam_xmat[cid].reshape(3, 3) @ camera.MUJOCO_TO_OPENCV
  world = data.cam_xpos[cid] + R_wc @ point_cam
  data.mocap_pos[0] = world
  mujoco.mj_forward(model, data)
  return world


@pytest.mark.parametrize("cam,size", [("fovy_cam", (160, 120)), ("sensor_cam", (180, 120))])
def test_projection_matches_rendered_centroid(cam, size):
  width, height = size
  model = mujoco.MjModel.from_xml_string(CAMERA_XML)
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  rng = np.random.default_rng(0)
  K = camera.intrinsics_from_mujoco(model, cam, width, height)
  if cam == "sensor_cam":
    # A principal offset moves the image centre off (W/2, H/2): the sign is what this test pins down.
    assert abs(K[0, 2] - width / 2) > 5 and abs(K[1, 2] - height / 2) > 5
  for _ in range(4):
    z = rng.uniform(0.5, 0.9)
    point = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z])
    world = _place_probe(model, data, cam, point)
    K, T_CW = camera.from_mujoco(model, data, cam, width, height)
    uv, depth = camera.project(K, T_CW, world)
    np.testing.assert_allclose(float(depth), z, atol=1e-5)
    np.testing.assert_allclose(np.asarray(uv), _probe_centroid(model, data, cam, width, height), atol=0.5)


def test_wrist_camera_follows_the_arm():
  xml = arm_scene_xml(2).replace(
      "</worldbody>",
      f'<body name="probe" mocap="true"><geom type="sphere" size="0.02" group="{PROBE_GROUP}"/></body></worldbody>')
  model = mujoco.MjModel.from_xml_string(xml)
  data = mujoco.MjData(model)
  mujoco.mj_resetDataKeyframe(model, data, 0)
  rng = np.random.default_rng(1)
  width, height = 128, 96
  for _ in range(2):
    data.qpos[:7] = model.key_qpos[0, :7] + rng.normal(scale=0.4, size=7)
    mujoco.mj_forward(model, data)
    point = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), 0.25])
    world = _place_probe(model, data, "wrist", point)
    K, T_CW = camera.from_mujoco(model, data, "wrist", width, height)
    uv, _ = camera.project(K, T_CW, world)
    np.testing.assert_allclose(np.asarray(uv), _probe_centroid(model, data, "wrist", width, height), atol=0.5)


def test_intrinsics_from_fovy_and_errors():
  rng = np.random.default_rng(2)
  for _ in range(5):
    fovy, width, height = rng.uniform(20, 120), int(rng.integers(16, 1000)), int(rng.integers(16, 1000))
    K = camera.intrinsics_from_fovy(fovy, width, height)
    # At the top edge (v = 0) a ray makes half the vertical field of view with the optical axis.
    np.testing.assert_allclose(np.degrees(np.arctan2(K[1, 2], K[1, 1])), fovy / 2, rtol=1e-12)
    np.testing.assert_allclose([K[0, 0], K[0, 2], K[1, 2]], [K[1, 1], width / 2, height / 2])
  with pytest.raises(ValueError, match="fovy"):
    camera.intrinsics_from_fovy(180.0, 64, 48)
  with pytest.raises(ValueError, match="fx"):
    camera.intrinsics_from_calibration(-1.0, 1.0, 0.0, 0.0)


def _random_rotation(rng):
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  return q if np.linalg.det(q) > 0 else -q


def test_project_unproject_against_numpy():
  rng = np.random.default_rng(3)
  frames, count = 3, 50
  K = camera.intrinsics_from_calibration(300.0, 280.0, 160.5, 118.25)
  T_CW = np.tile(np.eye(4), (frames, 1, 1))
  for t in range(frames):
    T_CW[t, :3, :3], T_CW[t, :3, 3] = _random_rotation(rng), rng.normal(size=3)
  world = rng.normal(size=(frames, count, 3)) * 2
  # numpy float64 reference from the pinhole equations.
  p_cam = np.einsum("tij,tnj->tni", T_CW[:, :3, :3], world) + T_CW[:, None, :3, 3]
  uv_ref = np.stack([K[0, 0] * p_cam[..., 0] / p_cam[..., 2] + K[0, 2],
                     K[1, 1] * p_cam[..., 1] / p_cam[..., 2] + K[1, 2]], -1)
  uv, depth = camera.project(K, T_CW[:, None], world)
  np.testing.assert_allclose(np.asarray(depth), p_cam[..., 2], atol=1e-5)
  front = np.abs(p_cam[..., 2]) > 0.2
  np.testing.assert_allclose(np.asarray(uv)[front], uv_ref[front], rtol=1e-4, atol=1e-2)
  back = camera.unproject(K, T_CW[:, None], uv_ref, p_cam[..., 2])
  np.testing.assert_allclose(np.asarray(back)[front], world[front], atol=1e-4)


def test_extrinsics_sequence_matches_per_frame_from_mujoco():
  model, data = arm_scene()
  rng = np.random.default_rng(4)
  qpos = np.tile(data.qpos, (4, 1))
  qpos[:, :7] += rng.normal(scale=0.5, size=(4, 7))
  sequence = camera.extrinsics_sequence(model, "wrist", qpos)
  for t in range(4):
    data.qpos[:] = qpos[t]
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(sequence[t], camera.from_mujoco(model, data, "wrist", 64, 48)[1], atol=1e-12)
  assert np.abs(sequence[0] - sequence[1]).max() > 1e-3  # the wrist camera actually moved


def test_bad_camera_lists_the_cameras():
  model, _ = arm_scene()
  with pytest.raises(ValueError, match=r"front.*side.*wrist"):
    camera.camera_id(model, "nope")
  with pytest.raises(ValueError, match="id in"):
    camera.camera_id(model, 7)
