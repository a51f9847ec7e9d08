"""flow/surface.py: samples lie on their geoms (numpy float64 signed distances), area weighting within
statistical bounds, body-frame correctness through MuJoCo's geom_xpos/geom_xmat, and depth-grid points."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hydra0_jax.data.synth.arm import arm_scene
from hydra0_jax.flow import camera, surface, visibility

# One body at a tilted pose carrying every sampled geom type, each with its own offset and rotation;
# the mesh has a collapsed and a collinear face that must receive no samples; a plane is skipped.
SHAPES_XML = """<mujoco>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.12 0  0 0 0.08  0.1 0 0  0.1 0 0  0.05 0 0"
          face="0 2 1  0 1 3  0 3 2  1 2 3  1 4 5  0 6 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="root" pos="0.1 -0.2 0.5" euler="0.3 -0.4 0.8">
      <freejoint/>
      <geom name="sphere" type="sphere" size="0.05" pos="0.1 0 0"/>
      <geom name="capsule" type="capsule" size="0.03 0.06" pos="0 0.1 0" euler="0.5 0 0.2"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.09 0.04 0.02" pos="0 0 0.1" euler="0 0.7 0.1"/>
      <geom name="cylinder" type="cylinder" size="0.04 0.05" pos="-0.1 0 0" euler="0.2 0.3 0"/>
      <geom name="box" type="box" size="0.03 0.05 0.07" pos="0 -0.1 0" euler="0.1 0.2 0.3"/>
      <body name="child" pos="0 0 -0.15" euler="0.6 0 0">
        <joint name="hinge" axis="1 0 0"/>
        <geom name="mesh" type="mesh" mesh="tet" pos="0.01 0.02 0.03" euler="0.3 0 0.4" group="3"/>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def _shapes():
  model = mujoco.MjModel.from_xml_string(SHAPES_XML)
  data = mujoco.MjData(model)
  data.qpos[-1] = 0.4
  mujoco.mj_forward(model, data)
  return model, data


def _in_geom_frame(model, data, points: surface.SurfacePoints) -> np.ndarray:
  """Body-frame samples -> world (body pose) -> geom frame (MuJoCo's geom_xpos/geom_xmat), float64."""
  body, geom = np.asarray(points.body_id), np.asarray(points.geom_id)
  local = np.asarray(points.local, np.float64)
  world = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat.reshape(-1, 3, 3)[body], local)
  return np.einsum("nji,nj->ni", data.geom_xmat.reshape(-1, 3, 3)[geom], world - data.geom_xpos[geom])


def _surface_distance(model, geom: int, p: np.ndarray) -> np.ndarray:
  """|signed distance| of geom-frame points to the geom's surface, from each primitive's equation."""
  kind, size = model.geom_type[geom], model.geom_size[geom]
  T = mujoco.mjtGeom
  if kind == T.mjGEOM_SPHERE:
    return np.abs(np.linalg.norm(p, axis=-1) - size[0])
  if kind == T.mjGEOM_CAPSULE:
    axis_point = np.stack([0 * p[:, 0], 0 * p[:, 0], np.clip(p[:, 2], -size[1], size[1])], -1)
    return np.abs(np.linalg.norm(p - axis_point, axis=-1) - size[0])
  if kind == T.mjGEOM_ELLIPSOID:
    # Level-set residual |x/a|^2 + ... - 1, scaled to a length by the gradient norm.
    level = np.sum((p / size)**2, -1) - 1
    return np.abs(level) / np.linalg.norm(2 * p / size**2, axis=-1)
  if kind == T.mjGEOM_CYLINDER:
    radial, height = np.linalg.norm(p[:, :2], axis=-1) - size[0], np.abs(p[:, 2]) - size[1]
    return np.abs(np.where((radial <= 0) & (height <= 0), np.maximum(radial, height),
                           np.linalg.norm(np.stack([np.maximum(radial, 0), np.maximum(height, 0)], -1), axis=-1)))
  if kind == T.mjGEOM_BOX:
    q = np.abs(p) - size
    return np.abs(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
  if kind == T.mjGEOM_MESH:
    return _triangle_set_distance(visibility.mesh_triangles(model, model.geom_dataid[geom]), p)
  raise AssertionError(f"no reference for geom type {kind}")


def _triangle_set_distance(triangles, p):
  """Distance to the nearest non-degenerate triangle for points that project inside one (else inf)."""
  a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
  normal = np.cross(b - a, c - a)
  keep = np.linalg.norm(normal, axis=-1) > 1e-12
  a, b, c, normal = a[keep], b[keep], c[keep], normal[keep]
  normal = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
  d = p[:, None] - a[None]  # [P, F, 3]
  plane = np.einsum("pfk,fk->pf", d, normal)
  e1, e2 = b - a, c - a
  gram = np.stack([np.einsum("fk,fk->f", e1, e1), np.einsum("fk,fk->f", e1, e2), np.einsum("fk,fk->f", e2, e2)], -1)
  r1, r2 = np.einsum("pfk,fk->pf", d, e1), np.einsum("pfk,fk->pf", d, e2)
  det = gram[:, 0] * gram[:, 2] - gram[:, 1]**2
  s = (gram[:, 2] * r1 - gram[:, 1] * r2) / det
  t = (gram[:, 0] * r2 - gram[:, 1] * r1) / det
  inside = (s >= -1e-6) & (t >= -1e-6) & (s + t <= 1 + 1e-6)
  return np.where(inside, np.abs(plane), np.inf).min(axis=1)


def _reference_area(model, geom):
  kind, size = model.geom_type[geom], model.geom_size[geom]
  T = mujoco.mjtGeom
  if kind == T.mjGEOM_SPHERE:
    return 4 * np.pi * size[0]**2
  if kind == T.mjGEOM_CAPSULE:
    return 4 * np.pi * size[0]**2 + 2 * np.pi * size[0] * 2 * size[1]
  if kind == T.mjGEOM_CYLINDER:
    return 2 * np.pi * size[0]**2 + 2 * np.pi * size[0] * 2 * size[1]
  if kind == T.mjGEOM_BOX:
    a, b, c = 2 * size
    return 2 * (a * b + b * c + a * c)
  if kind == T.mjGEOM_ELLIPSOID:
    return _ellipsoid_area(size)
  if kind == T.mjGEOM_MESH:
    tri = visibility.mesh_triangles(model, model.geom_dataid[geom])
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1).sum()
  raise AssertionError(kind)


def _ellipsoid_area(size, z_band=None, n=500):
  """Midpoint-rule integral of |dX/dtheta x dX/dphi| of the (theta, phi) parametrisation, optionally
  restricted to |z| / c > z_band."""
  theta = (np.arange(n) + 0.5) * np.pi / n
  phi = (np.arange(2 * n) + 0.5) * np.pi / n
  th, ph = np.meshgrid(theta, phi, indexing="ij")
  a, b, c = size
  d_theta = np.stack([a * np.cos(th) * np.cos(ph), b * np.cos(th) * np.sin(ph), -c * np.sin(th)], -1)
  d_phi = np.stack([-a * np.sin(th) * np.sin(ph), b * np.sin(th) * np.cos(ph), 0 * th], -1)
  element = np.linalg.norm(np.cross(d_theta, d_phi), axis=-1) * (np.pi / n)**2
  if z_band is not None:
    element = element * (np.abs(np.cos(th)) > z_band)
  return element.sum()


def test_samples_lie_on_their_geoms_in_the_right_body_frame():
  model, data = _shapes()
  geoms = surface.geoms_of_bodies(model, np.arange(model.nbody))
  points = surface.sample_surface(model, geoms, 3000, seed=0, category=2)
  assert points.num_points == 3000 and set(np.asarray(points.category).tolist()) == {2}
  geom = np.asarray(points.geom_id)
  np.testing.assert_array_equal(np.asarray(points.body_id), model.geom_bodyid[geom])
  assert model.geom_type[0] == mujoco.mjtGeom.mjGEOM_PLANE and 0 not in geom  # the plane is skipped
  in_frame = _in_geom_frame(model, data, points)
  for g in np.unique(geom):
    distance = _surface_distance(model, g, in_frame[geom == g])
    assert distance.max() < 2e-6, (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g), distance.max())


def test_area_weighting_across_and_within_geoms():
  model, data = _shapes()
  geoms = surface.geoms_of_bodies(model, np.arange(model.nbody))
  count = 40000
  points = surface.sample_surface(model, geoms, count, seed=1)
  geom = np.asarray(points.geom_id)
  areas = np.array([_reference_area(model, g) for g in geoms if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE])
  sampled = [g for g in geoms if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE]

  def binomial_close(hits, trials, p):
    assert abs(hits - trials * p) < 5 * np.sqrt(trials * p * (1 - p)) + 1, (hits, trials * p)

  for g, area in zip(sampled, areas):
    binomial_close((geom == g).sum(), count, area / areas.sum())
  in_frame = _in_geom_frame(model, data, points)
  by_name = lambda name: in_frame[geom == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)]
  # Box: each face pair receives its share of the area.
  box = by_name("box")
  size = model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "box")]
  face_axis = np.argmax(np.abs(box) / size, axis=-1)
  face_areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
  for axis in range(3):
    binomial_close((face_axis == axis).sum(), len(box), face_areas[axis] / face_areas.sum())
  # Capsule and cylinder: side versus ends.
  for name, ends in (("capsule", 4.0), ("cylinder", 2.0)):
    pts = by_name(name)
    r, h = model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)][:2]
    on_side = (np.abs(pts[:, 2]) < h - 1e-9) & (np.abs(np.linalg.norm(pts[:, :2], axis=-1) - r) < 1e-6)
    binomial_close(on_side.sum(), len(pts), 4 * np.pi * r * h / (4 * np.pi * r * h + ends * np.pi * r**2))
    if name == "cylinder":  # uniform on the flat ends: a quarter of their points lie within r/2
      caps = pts[~on_side]
      binomial_close((np.linalg.norm(caps[:, :2], axis=-1) < r / 2).sum(), len(caps), 0.25)
  # Mesh: uniform inside each triangle, so barycentric weight > 1/2 on a vertex has probability 1/4.
  mesh_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "mesh")
  tri = visibility.mesh_triangles(model, model.geom_dataid[mesh_id])[3]  # face (1, 2, 3)
  mesh_pts = by_name("mesh")
  normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
  on_face = np.abs((mesh_pts - tri[0]) @ normal) / np.linalg.norm(normal) < 1e-6
  face_pts = mesh_pts[on_face]
  weight0 = np.linalg.norm(np.cross(tri[1] - face_pts, tri[2] - face_pts), axis=-1) / np.linalg.norm(normal)
  binomial_close((weight0 > 0.5).sum(), on_face.sum(), 0.25)
  # Ellipsoid: the caps |z| > c/2 get their true area share (plain stretching of a sphere would not).
  ellipsoid = by_name("ellipsoid")
  esize = model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ellipsoid")]
  binomial_close((np.abs(ellipsoid[:, 2]) > esize[2] / 2).sum(), len(ellipsoid),
                 _ellipsoid_area(esize, z_band=0.5) / _ellipsoid_area(esize))


def test_body_subtree_and_geom_selection():
  model, _ = arm_scene()
  names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(model.nbody)]

  def ancestors(b):
    chain = [b]
    while chain[-1] != 0:
      chain.append(model.body_parentid[chain[-1]])
    return chain

  link5 = names.index("link5")
  np.testing.assert_array_equal(surface.body_subtree(model, "link5"),
                                [b for b in range(model.nbody) if link5 in ancestors(b)])
  both = surface.body_subtree(model, ["block0", "finger_left"])
  assert sorted(names[b] for b in both) == ["block0", "finger_left"]
  with pytest.raises(ValueError, match=r"missing \['nope', 'gone'\].*arm_base"):
    surface.body_subtree(model, ["nope", "link2", "gone"])
  shapes, _ = _shapes()
  everything = np.arange(shapes.nbody)
  assert surface.geoms_of_bodies(shapes, everything).size == shapes.ngeom
  np.testing.assert_array_equal(surface.geoms_of_bodies(shapes, everything, groups=[3]),
                                [mujoco.mj_name2id(shapes, mujoco.mjtObj.mjOBJ_GEOM, "mesh")])


def test_sample_surface_errors_and_determinism():
  model, _ = _shapes()
  with pytest.raises(ValueError, match="plane/hfield/sdf"):
    surface.sample_surface(model, [0], 10)
  with pytest.raises(ValueError, match=r"geom_ids: expected ids in \[0, 7\)"):
    surface.sample_surface(model, [99], 10)
  with pytest.raises(ValueError, match="category"):
    surface.sample_surface(model, [1], 10, category=5)
  a = surface.sample_surface(model, [1, 2], 50, seed=3)
  b = surface.sample_surface(model, [1, 2], 50, rng=np.random.default_rng(3))
  np.testing.assert_array_equal(np.asarray(a.local), np.asarray(b.local))


def test_sample_visible_points_padding_and_missing_robot():
  model, data = arm_scene()
  points = surface.sample_visible_points(model, data, "front", 64, 48, "arm_base", 32, seed=0, oversample=4)
  assert np.asarray(points.valid).all()
  # A depth buffer that nothing agrees with: every slot is padding, no error.
  none = surface.sample_visible_points(model, data, "front", 64, 48, "arm_base", 32, depth_buffer=np.zeros((48, 64)))
  assert not np.asarray(none.valid).any() and (np.asarray(none.geom_id) == -1).all()
  # Only the small fingers from the wrist camera: fewer survivors than slots, the rest padding.
  few = surface.sample_visible_points(model, data, "wrist", 64, 48, "arm_base", 64, seed=1, oversample=1)
  valid = np.asarray(few.valid)
  assert 0 < valid.sum() < 64 and valid[:valid.sum()].all()  # survivors first
  with pytest.raises(ValueError, match="depth_buffer: expected shape"):
    surface.sample_visible_points(model, data, "front", 64, 48, "arm_base", 8, depth_buffer=np.zeros((64, 48)))
  shapes, shapes_data = _shapes()
  with pytest.raises(ValueError, match=r"missing \['arm_base'\].*root"):
    surface.sample_visible_points(shapes, shapes_data, 0, 64, 48, "arm_base", 8)


def test_points_from_depth_attach_pixels_to_bodies():
  model, data = arm_scene()
  width, height, cam = 64, 48, "front"
  depth = visibility.render_depth(model, data, cam, width, height)
  renderer = mujoco.Renderer(model, height, width)
  try:
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=cam)
    raw = renderer.render().copy()
  finally:
    renderer.close()
  jj, ii = np.meshgrid(np.arange(width), np.arange(height))
  query = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], -1)
  query = np.concatenate([query, [[-3.0, 4.0], [width + 1.0, 2.0]]])  # two off the image
  points = surface.points_from_depth(model, data, cam, width, height, query, depth, raw, roots="arm_base",
                                     body_category={"block0": 2, "block1": 2})
  geom_map = visibility.render_segmentation(model, data, cam, width, height)
  same = surface.points_from_depth(model, data, cam, width, height, query, depth, geom_map, roots="arm_base",
                                   body_category={"block0": 2, "block1": 2})
  np.testing.assert_array_equal(np.asarray(points.local), np.asarray(same.local))
  seg = np.concatenate([geom_map.ravel(), [-1, -1]])
  valid = np.asarray(points.valid)
  np.testing.assert_array_equal(valid, seg >= 0)
  body = np.asarray(points.body_id)[valid]
  np.testing.assert_array_equal(body, model.geom_bodyid[seg[valid]])
  robot = surface.body_subtree(model, "arm_base")
  blocks = surface.body_subtree(model, ["block0", "block1"])
  expected = np.where(np.isin(body, robot), 1, np.where(np.isin(body, blocks), 2, 0))
  np.testing.assert_array_equal(np.asarray(points.category)[valid], expected)
  assert set(expected.tolist()) == {0, 1, 2}
  # Moving each point with its body's pose reprojects onto its query pixel, on its geom's surface.
  local = np.asarray(points.local, float)[valid]
  world = data.xpos[body] + np.einsum("nij,nj->ni", data.xmat.reshape(-1, 3, 3)[body], local)
  K, T_CW = camera.from_mujoco(model, data, cam, width, height)
  uv, _ = camera.project(K, T_CW, world)
  np.testing.assert_allclose(np.asarray(uv), query[valid], atol=2e-3)
  on_robot = np.isin(seg[valid], surface.geoms_of_bodies(model, robot))
  geom_frame = np.einsum("nji,nj->ni", data.geom_xmat.reshape(-1, 3, 3)[seg[valid]], world - data.geom_xpos[seg[valid]])
  distance = np.array([_surface_distance(model, g, p[None])[0]
                       for g, p in zip(seg[valid][on_robot], geom_frame[on_robot])])
  assert np.median(distance) < 1e-3 and np.quantile(distance, 0.95) < 5e-3  # tessellated render depth
  with pytest.raises(ValueError, match=r"query_uv: expected finite pixels"):
    surface.points_from_depth(model, data, cam, width, height, query[:, :1], depth, raw)
  with pytest.raises(ValueError, match=r"segmentation_geom: expected shape"):
    surface.points_from_depth(model, data, cam, width, height, query, depth, raw[:-1])
