"""flow/visibility.py against a numpy loop (depth test) and MuJoCo's C API (`mj_ray`) and renderer."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hydra0_jax.data.synth.arm import arm_scene
from hydra0_jax.flow import camera, surface, visibility

_cast_rays = jax.jit(jax.vmap(visibility.cast_ray, in_axes=(None, None, 0, 0)))
_ray_visible = jax.jit(visibility.ray_visible)


def _depth_test_reference(uv, depth, buffer, tol, window):
  height, width = buffer.shape[-2:]
  out = np.zeros(depth.shape, bool)
  for t in range(depth.shape[0]):
    for n in range(depth.shape[1]):
      u, v = uv[t, n]
      if not (depth[t, n] > 0 and 0 <= u < width and 0 <= v < height):
        continue
      i, j = int(np.floor(v)), int(np.floor(u))
      r = window // 2
      for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
          if 0 <= i + di < height and 0 <= j + dj < width and abs(depth[t, n] - buffer[t, i + di, j + dj]) <= tol:
            out[t, n] = True
  return out


@pytest.mark.parametrize("window", [1, 3, 5])
def test_depth_test_matches_numpy_loop(window):
  rng = np.random.default_rng(window)
  frames, count, height, width, tol = 2, 300, 7, 9, 0.012
  buffer = rng.uniform(0.5, 2.0, (frames, height, width)).astype(np.float32)
  uv = np.stack([rng.uniform(-2, width + 2, (frames, count)), rng.uniform(-2, height + 2, (frames, count))], -1)
  # Exact borders: u = 0 and v = 0 are inside, u = W and v = H are outside.
  uv[:, :4] = [[0.0, 0.0], [width, 1.0], [1.0, height], [width - 1e-3, height - 1e-3]]
  # Depths near a buffer value in the neighbourhood, so that tol and the window decide.
  reach = window // 2 + 1  # one ring beyond the window, and often the centre pixel itself
  shift = lambda: rng.integers(-reach, reach + 1, (frames, count)) * (rng.random((frames, count)) < 0.5)
  ii = np.clip(np.floor(uv[..., 1]).astype(int) + shift(), 0, height - 1)
  jj = np.clip(np.floor(uv[..., 0]).astype(int) + shift(), 0, width - 1)
  depth = buffer[np.arange(frames)[:, None], ii, jj] + rng.uniform(-2 * tol, 2 * tol, (frames, count))
  depth[:, 4:20] *= -1  # behind the camera
  depth = depth.astype(np.float32)
  expected = _depth_test_reference(uv, depth, buffer, tol, window)
  assert 0.05 < expected.mean() < 0.95
  got = jax.jit(visibility.depth_test, static_argnames="window")(uv, depth, buffer, tol=tol, window=window)
  np.testing.assert_array_equal(np.asarray(got), expected)
  single = visibility.depth_test(uv[1], depth[1], buffer[1], tol=tol, window=window)
  np.testing.assert_array_equal(np.asarray(single), expected[1])
  with pytest.raises(ValueError, match="window"):
    visibility.depth_test(uv, depth, buffer, window=2)


def _pixel_rays(model, data, cam, width, height):
  """World unit directions through every pixel centre, and the z-depth per unit of ray length."""
  K, T_CW = camera.from_mujoco(model, data, cam, width, height)
  jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  rays_cam = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], -1)
  z_per_length = 1.0 / np.linalg.norm(rays_cam, axis=-1)
  rays_world = rays_cam @ T_CW[:3, :3]  # R_CW^T applied to each row
  return rays_world * z_per_length[..., None], z_per_length


def test_render_depth_and_segmentation_match_mj_ray():
  model, data = arm_scene()
  width, height, cam = 48, 36, "front"
  depth = visibility.render_depth(model, data, cam, width, height)
  seg = visibility.render_segmentation(model, data, cam, width, height)
  assert depth.shape == (height, width) and seg.shape == (height, width)
  rays, z_per_length = _pixel_rays(model, data, cam, width, height)
  origin = data.cam_xpos[camera.camera_id(model, cam)]
  hit_dist, hit_geom = np.zeros((height, width)), np.zeros((height, width), int)
  for i in range(height):
    for j in range(width):
      geom = np.zeros(1, np.int32)
      hit_dist[i, j] = mujoco.mj_ray(model, data, origin, rays[i, j], None, 1, -1, geom)
      hit_geom[i, j] = geom[0]
  assert (seg == hit_geom).mean() > 0.97  # they differ only where a pixel centre grazes a silhouette
  same = (seg == hit_geom) & (hit_geom >= 0)
  # The renderer draws curved primitives tessellated, so depth differs from the analytic ray by ~mm there.
  error = np.abs(depth[same] - (hit_dist * z_per_length)[same])
  assert np.median(error) < 1e-4 and np.quantile(error, 0.99) < 2e-3 and error.max() < 1e-2
  # The qpos[T, nq] form renders the same states.
  qpos = np.stack([data.qpos, data.qpos])
  np.testing.assert_allclose(visibility.render_depth(model, qpos, cam, width, height)[1], depth, atol=1e-6)
  with pytest.raises(ValueError, match=r"qpos: expected shape \[T, nq"):
    visibility.render_depth(model, data.qpos, cam, width, height)
  with pytest.raises(ValueError, match="front"):
    visibility.render_segmentation(model, data, "nope", width, height)


def _random_rays(rng, count):
  origins = rng.uniform([-0.5, -1.0, 0.0], [1.5, 1.0, 1.2], (count, 3))
  targets = rng.uniform([0.0, -0.2, 0.0], [0.5, 0.2, 0.8], (count, 3))
  vec = targets - origins
  return origins, vec / np.linalg.norm(vec, axis=-1, keepdims=True)


def _mj_rays(model, data, origins, vecs):
  dist, geom = np.zeros(len(origins)), np.zeros(len(origins), int)
  for k, (o, v) in enumerate(zip(origins, vecs)):
    g = np.zeros(1, np.int32)
    dist[k] = mujoco.mj_ray(model, data, o, v, None, 1, -1, g)
    geom[k] = g[0]
  return dist, geom


def test_cast_ray_matches_mj_ray_on_every_geom_type():
  model, data = arm_scene()
  data.qpos[:7] += np.random.default_rng(5).normal(scale=0.3, size=7)
  mujoco.mj_forward(model, data)
  origins, vecs = _random_rays(np.random.default_rng(6), 256)
  dist, geom = _cast_rays(mjx.put_model(model), mjx.put_data(model, data), origins, vecs)
  ref_dist, ref_geom = _mj_rays(model, data, origins, vecs)
  # The rays must exercise cylinders (absent from mjx.ray), the mesh, planes and the other primitives.
  assert set(np.unique(model.geom_type[ref_geom[ref_geom >= 0]])) >= {0, 2, 3, 4, 5, 6}
  np.testing.assert_array_equal(np.asarray(geom), ref_geom)
  np.testing.assert_allclose(np.asarray(dist), ref_dist, atol=1e-4)


def test_ray_visible_matches_mj_ray_per_point_and_the_depth_test():
  model, data = arm_scene()
  width, height, cam, tol = 160, 120, "front", 0.012
  samples = surface.sample_surface(model, surface.geoms_of_bodies(model, surface.body_subtree(model, "arm_base")),
                                   384, seed=7)
  local = np.asarray(samples.local, np.float64)
  body = np.asarray(samples.body_id)
  points = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat.reshape(-1, 3, 3)[body], local)
  points[-64:] = np.random.default_rng(8).uniform([0.0, -0.3, 0.0], [0.6, 0.3, 0.9], (64, 3))  # free space too
  cam_pos = data.cam_xpos[camera.camera_id(model, cam)]
  mx, dx = mjx.put_model(model), mjx.put_data(model, data)
  got = np.asarray(_ray_visible(mx, dx, cam_pos, points, tol=tol))
  # Reference: mj_ray per point from the camera centre.
  offset = points - cam_pos
  length = np.linalg.norm(offset, axis=-1)
  hit, hit_geom = _mj_rays(model, data, np.tile(cam_pos, (len(points), 1)), offset / length[:, None])
  expected = (hit < 0) | (hit >= length - tol)
  tie = np.abs(hit - (length - tol)) < 1e-4
  assert 0.2 < expected.mean() < 0.95
  np.testing.assert_array_equal(got[~tie], expected[~tie])
  cpu = visibility.ray_visible_cpu(model, data, cam_pos, points, tol=tol)
  np.testing.assert_array_equal(cpu[~tie], expected[~tie])
  own_body = visibility.ray_visible_cpu(model, data, cam_pos, points, point_body=body, tol=tol)
  hit_own_body = (model.geom_bodyid[hit_geom] == body) & (hit_geom >= 0)
  np.testing.assert_array_equal(own_body[~tie], (expected | hit_own_body)[~tie])
  # Against the rendered depth test (the paper's rule) on the surface samples in view.
  K, T_CW = camera.from_mujoco(model, data, cam, width, height)
  uv, depth = camera.project(K, T_CW, points[:-64])
  rendered = np.asarray(visibility.depth_test(uv, depth, visibility.render_depth(model, data, cam, width, height)))
  agreement = (rendered == got[:-64]).mean()
  print(f"ray vs rendered depth-test agreement at {width}x{height}: {agreement:.3f}")
  assert agreement > 0.85  # they differ at silhouettes, where the 3x3 window admits grazing points


def test_ray_visible_frames_matches_cpu_per_frame():
  model, data = arm_scene()
  rng = np.random.default_rng(9)
  cam = camera.camera_id(model, "wrist")
  samples = surface.sample_surface(model, surface.geoms_of_bodies(model, surface.body_subtree(model, "arm_base")),
                                   384, seed=10)
  frames, points, cams, expected = [], [], [], []
  for _ in range(3):
    data.qpos[:7] = model.key_qpos[0, :7] + rng.normal(scale=0.4, size=7)
    mujoco.mj_forward(model, data)
    body = np.asarray(samples.body_id)
    local = np.asarray(samples.local, float)
    world = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat.reshape(-1, 3, 3)[body], local)
    frames.append(mjx.put_data(model, data))
    points.append(world)
    cams.append(data.cam_xpos[cam].copy())
    expected.append(visibility.ray_visible_cpu(model, data, cams[-1], world))
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *frames)
  got = jax.jit(visibility.ray_visible_frames)(mjx.put_model(model), stacked, np.stack(cams), np.stack(points))
  agree = np.asarray(got) == np.stack(expected)
  assert agree.mean() > 0.995  # float32 vs float64 may flip a point sitting exactly at the tolerance


def test_model_without_materials_and_degenerate_mesh_faces():
  # Face 4 collapses to one point (all vertices at (1, 0, 0)); face 5 is collinear. No materials at all.
  xml = """<mujoco><asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1  1 0 0  1 0 0  0.5 0 0"
             face="0 2 1  0 1 3  0 3 2  1 2 3  1 4 5  0 6 1"/></asset>
    <worldbody>
      <geom type="mesh" mesh="tet" pos="0 0 0.5"/>
      <geom type="cylinder" size="0.1 0.2" pos="1 1 0"/>
      <body pos="0 -1 0.3"><freejoint/><geom type="capsule" size="0.1 0.2" euler="0.3 0.2 0"/></body>
    </worldbody></mujoco>"""
  model = mujoco.MjModel.from_xml_string(xml)
  data = mujoco.MjData(model)
  mujoco.mj_forward(model, data)
  assert model.nmat == 0
  found = visibility.degenerate_mesh_faces(model)
  assert list(found) == [0] and sorted(found[0].tolist()) == [4, 5]
  mx, dx = mjx.put_model(model), mjx.put_data(model, data)
  prepared = visibility.prepare_ray_model(mx)
  assert prepared.mat_rgba.shape[0] == 1 and prepared.nmeshface == model.nmeshface - 2
  assert visibility.degenerate_mesh_faces(prepared) == {}
  origins, vecs = _random_rays(np.random.default_rng(11), 64)
  origins = np.concatenate([origins, [[3.0, 3.0, 3.0]]])  # one ray that misses everything
  vecs = np.concatenate([vecs, [[0.0, 0.0, 1.0]]])
  dist, geom = _cast_rays(mx, dx, origins, vecs)
  ref_dist, ref_geom = _mj_rays(model, data, origins, vecs)
  assert (ref_geom >= 0).sum() > 10
  np.testing.assert_array_equal(np.asarray(geom), ref_geom)
  np.testing.assert_allclose(np.asarray(dist), ref_dist, atol=1e-4)
