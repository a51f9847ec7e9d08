"""Video-only route: tracker-file import (CoTracker / AllTracker / native), time and size resampling,
mask labelling, against numpy / scipy / OpenCV references (the fallback tracker: test_tracker.py)."""

from __future__ import annotations

import os

import cv2
import jax
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from hydra0_jax.flow import video as vd
from hydra0_jax.flow.tracks import ActionFlow


def _random_flow(rng, t=9, n=11, width=64, height=48, padding=True):
  uv = rng.uniform(0, [width, height], size=(t, n, 2)).astype(np.float32)
  vis = rng.random((t, n)) > 0.3
  cat = rng.integers(-1 if padding else 0, 3, size=n).astype(np.int8)
  return ActionFlow.create(uv, vis, cat, width=width, height=height)


# ---------------------------------------------------------------------------------------- CoTracker


def _cotracker_arrays(rng, t=7, n=13, width=80, height=60):
  ours = rng.uniform(0, [width, height], size=(t, n, 2))
  vis = rng.random((t, n))
  conf = rng.random((t, n))
  return ours, (ours - 0.5).astype(np.float32), vis.astype(np.float32), conf.astype(np.float32)


@pytest.mark.parametrize("batch", [False, True])
def test_cotracker_shift_and_vis_conf_threshold(tmp_path, batch):
  rng = np.random.default_rng(0)
  ours, tracks, vis, conf = _cotracker_arrays(rng)
  add = (lambda a: a[None]) if batch else (lambda a: a)
  path = tmp_path / "co.npz"
  np.savez(path, pred_tracks=add(tracks), pred_visibility=add(vis), confidence=add(conf))
  flow = vd.load_tracks(path, width=80, height=60)
  assert (flow.width, flow.height, flow.num_frames, flow.num_points) == (80, 60, 7, 13)
  np.testing.assert_allclose(np.asarray(flow.tracks), ours, atol=1e-4)  # integer centres -> +0.5
  product = vis.astype(np.float64) * conf
  np.testing.assert_array_equal(np.asarray(flow.visible), product > 0.6)
  assert not np.asarray(flow.category).any()
  stricter = vd.load_tracks(path, layout="cotracker", width=80, height=60, threshold=0.3)
  np.testing.assert_array_equal(np.asarray(stricter.visible), product > 0.3)


def test_cotracker_vis_only_bool_and_npy_pair(tmp_path):
  rng = np.random.default_rng(1)
  ours, tracks, vis, _ = _cotracker_arrays(rng)
  np.savez(tmp_path / "p.npz", tracks=tracks, visibility=vis, width=80, height=60)
  flow = vd.load_tracks(tmp_path / "p.npz")  # size from the file, 0.9 on sigmoid(vis) alone
  np.testing.assert_array_equal(np.asarray(flow.visible), vis > 0.9)
  # Wan-Move's layout: [1, T, N, 2] tracks and [1, T, N] bool visibility in two .npy files.
  np.save(tmp_path / "tracks.npy", tracks[None])
  np.save(tmp_path / "vis.npy", (vis > 0.5)[None])
  flow = vd.load_tracks(tmp_path / "tracks.npy", visibility_path=tmp_path / "vis.npy", width=80, height=60)
  np.testing.assert_allclose(np.asarray(flow.tracks), ours, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(flow.visible), vis > 0.5)
  np.savez(tmp_path / "trailing.npz", tracks=tracks, visibility=(vis > 0.5)[..., None])  # B T N 1 style
  flow = vd.load_tracks(tmp_path / "trailing.npz", width=80, height=60)
  np.testing.assert_array_equal(np.asarray(flow.visible), vis > 0.5)


def test_cotracker_bad_inputs_name_file_and_field(tmp_path):
  rng = np.random.default_rng(2)
  _, tracks, vis, conf = _cotracker_arrays(rng)
  bad = tracks.copy()
  bad[3, 4, 1] = np.nan
  np.savez(tmp_path / "nan.npz", tracks=bad, visibility=vis)
  with pytest.raises(ValueError, match=r"nan\.npz:tracks: expected finite"):
    vd.load_tracks(tmp_path / "nan.npz", width=80, height=60)
  conf_bad = conf.copy()
  conf_bad[0, 0] = np.inf
  np.savez(tmp_path / "inf.npz", tracks=tracks, visibility=vis, confidence=conf_bad)
  with pytest.raises(ValueError, match=r"inf\.npz:confidence: expected finite"):
    vd.load_tracks(tmp_path / "inf.npz", width=80, height=60)
  cases = {
      "shape.npz": (dict(tracks=tracks[..., :1], visibility=vis), r"shape\.npz:tracks: expected shape"),
      "vis.npz": (dict(tracks=tracks, visibility=vis[:, :5]), r"vis\.npz:visibility: expected shape"),
      "logits.npz": (dict(tracks=tracks, visibility=vis * 4 - 2), r"logits\.npz:visibility: expected prob"),
      "noviz.npz": (dict(tracks=tracks), r"noviz\.npz: missing field 'visibility'"),
      "batch2.npz": (dict(tracks=np.stack([tracks, tracks]), visibility=vis), r"batch2\.npz:tracks"),
  }
  for name, (arrays, pattern) in cases.items():
    np.savez(tmp_path / name, **arrays)
    with pytest.raises(ValueError, match=pattern):
      vd.load_tracks(tmp_path / name, width=80, height=60)
  np.savez(tmp_path / "ok.npz", tracks=tracks, visibility=vis)
  with pytest.raises(ValueError, match="width/height"):
    vd.load_tracks(tmp_path / "ok.npz")
  np.save(tmp_path / "obj.npy", np.array([tracks, None], dtype=object), allow_pickle=True)
  with pytest.raises(ValueError, match="no pickle"):
    vd.load_tracks(tmp_path / "obj.npy", width=80, height=60)
  with pytest.raises(ValueError, match="layout"):
    vd.load_tracks(tmp_path / "ok.npz", layout="tapnet", width=80, height=60)


# --------------------------------------------------------------------------------------- AllTracker


def _affine_maps(rng, t, height, width):
  """Dense AllTracker-style maps for x_t = A_t x + b_t in integer-centred pixels, plus A_t, b_t."""
  y, x = np.mgrid[0:height, 0:width].astype(np.float64)
  mats = [np.eye(2)] + [np.eye(2) + rng.normal(0, 0.03, (2, 2)) for _ in range(t - 1)]
  offs = [np.zeros(2)] + [rng.normal(0, 2.0, 2) for _ in range(t - 1)]
  flows = np.stack([np.stack([a[0, 0] * x + a[0, 1] * y + b[0] - x, a[1, 0] * x + a[1, 1] * y + b[1] - y])
                    for a, b in zip(mats, offs)])
  return flows.astype(np.float32), mats, offs


def test_alltracker_affine_field_bilinear_and_nearest(tmp_path):
  rng = np.random.default_rng(3)
  t, height, width, rows, cols = 5, 30, 44, 7, 9
  flows, mats, offs = _affine_maps(rng, t, height, width)
  visconf = rng.random((t, 2, height, width)).astype(np.float32)
  np.savez(tmp_path / "all.npz", flows_e=flows[None], visconf_maps_e=visconf[None])
  flow = vd.load_tracks(tmp_path / "all.npz", grid=(rows, cols))
  assert (flow.width, flow.height, flow.num_points) == (width, height, rows * cols)
  # Grid of cell centres in our pixels, row-major; the analytic track maps them through the affine
  # motion in the tracker's integer-centred frame: ours = A (g - 0.5) + b + 0.5.
  gv, gu = np.meshgrid((np.arange(rows) + 0.5) * height / rows, (np.arange(cols) + 0.5) * width / cols,
                       indexing="ij")
  grid = np.stack([gu.ravel(), gv.ravel()], -1)
  expected = np.stack([(grid - 0.5) @ a.T + b + 0.5 for a, b in zip(mats, offs)])
  np.testing.assert_allclose(np.asarray(flow.tracks), expected, atol=2e-3)  # bilinear is exact on affine
  product = visconf[:, 0].astype(np.float64) * visconf[:, 1]
  coords = np.stack([grid[:, 1] - 0.5, grid[:, 0] - 0.5])
  sampled = np.stack([map_coordinates(p, coords, order=1, mode="nearest") for p in product])
  decided = np.abs(sampled - 0.6) > 1e-5
  np.testing.assert_array_equal(np.asarray(flow.visible)[decided], (sampled > 0.6)[decided])
  # Nearest: the displacement of the pixel that contains the cell centre, added to the cell centre.
  near = vd.load_tracks(tmp_path / "all.npz", layout="alltracker", grid=(rows, cols), sampling="nearest")
  col, row = np.floor(grid[:, 0]).astype(int), np.floor(grid[:, 1]).astype(int)
  expected = grid[None] + np.transpose(flows[:, :, row, col], (0, 2, 1))
  np.testing.assert_allclose(np.asarray(near.tracks), expected, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(near.visible), product[:, row, col] > 0.6)


def test_alltracker_full_grid_hits_pixel_centres_and_bad_inputs(tmp_path):
  rng = np.random.default_rng(4)
  flows, _, _ = _affine_maps(rng, 3, 12, 16)
  visconf = np.ones((3, 2, 12, 16), np.float32)
  np.savez(tmp_path / "a.npz", flows=flows, visconf=visconf)
  flow = vd.load_tracks(tmp_path / "a.npz", grid=(12, 16), width=16, height=12)
  y, x = np.mgrid[0:12, 0:16]
  expected = np.stack([x + 0.5, y + 0.5], -1).reshape(1, -1, 2) + flows.reshape(3, 2, -1).transpose(0, 2, 1)
  np.testing.assert_allclose(np.asarray(flow.tracks), expected, atol=1e-4)
  assert np.asarray(flow.visible).all()
  with pytest.raises(ValueError, match=r"a\.npz: width: expected 16"):
    vd.load_tracks(tmp_path / "a.npz", width=32)
  bad = flows.copy()
  bad[1, 0, 2, 3] = np.inf
  np.savez(tmp_path / "inf.npz", flows=bad, visconf=visconf)
  with pytest.raises(ValueError, match=r"inf\.npz:flows: expected finite"):
    vd.load_tracks(tmp_path / "inf.npz")
  np.savez(tmp_path / "shape.npz", flows=flows[:, :1], visconf=visconf[:, :1])
  with pytest.raises(ValueError, match=r"shape\.npz:flows: expected shape \[T, 2, H, W\]"):
    vd.load_tracks(tmp_path / "shape.npz")
  np.savez(tmp_path / "mismatch.npz", flows=flows, visconf=visconf[:2])
  with pytest.raises(ValueError, match=r"mismatch\.npz:visconf: expected the shape of flows"):
    vd.load_tracks(tmp_path / "mismatch.npz")
  with pytest.raises(ValueError, match="sampling"):
    vd.load_tracks(tmp_path / "a.npz", sampling="bicubic")


# -------------------------------------------------------------------------------------- native I/O


def test_native_round_trip_is_atomic(tmp_path, monkeypatch):
  rng = np.random.default_rng(5)
  flow = _random_flow(rng)
  path = tmp_path / "flow.npz"
  vd.save_tracks(path, flow)
  back = vd.load_tracks(path)
  for field in ("tracks", "visible", "category"):
    np.testing.assert_array_equal(np.asarray(getattr(back, field)), np.asarray(getattr(flow, field)))
  assert (back.width, back.height) == (flow.width, flow.height)
  with pytest.raises(ValueError, match="width: expected 64"):
    vd.load_tracks(path, width=65)
  # A failed write leaves the previous file intact and no temporary file behind.
  def broken(*args, **kwargs):
    raise OSError("disk full")
  monkeypatch.setattr(np, "savez", broken)
  with pytest.raises(OSError, match="disk full"):
    vd.save_tracks(path, _random_flow(np.random.default_rng(6)))
  monkeypatch.undo()
  assert os.listdir(tmp_path) == ["flow.npz"]
  np.testing.assert_array_equal(np.asarray(vd.load_tracks(path).tracks), np.asarray(flow.tracks))


# ------------------------------------------------------------------------------------ resampling


def _resample_reference(tracks, visible, src_fps, dst_fps, num_frames):
  """Float64 loop straight from the definition: target time j / dst, neighbours by source times."""
  src_times = np.arange(len(tracks)) / src_fps
  out_t, out_v = [], []
  for j in range(num_frames):
    time = j / dst_fps
    exact = np.flatnonzero(np.abs(src_times - time) < 1e-9)
    if exact.size:
      out_t.append(tracks[exact[0]])
      out_v.append(visible[exact[0]])
      continue
    i = np.flatnonzero(src_times < time).max()
    w = (time - src_times[i]) / (src_times[i + 1] - src_times[i])
    out_t.append((1 - w) * tracks[i] + w * tracks[i + 1])
    out_v.append(visible[i] & visible[i + 1])
  return np.stack(out_t), np.stack(out_v)


@pytest.mark.parametrize("src_fps,dst_fps,t", [(30, 16, 81), (24, 16, 25), (15, 16, 20), (16, 30, 9)])
def test_resample_time_matches_reference(src_fps, dst_fps, t):
  rng = np.random.default_rng(7)
  flow = _random_flow(rng, t=t)
  out = vd.resample_time(flow, src_fps, dst_fps)
  expected_frames = int(np.floor((t - 1) * dst_fps / src_fps + 1e-9)) + 1
  assert out.num_frames == expected_frames
  ref_t, ref_v = _resample_reference(np.asarray(flow.tracks, np.float64), np.asarray(flow.visible),
                                     src_fps, dst_fps, expected_frames)
  np.testing.assert_allclose(np.asarray(out.tracks), ref_t, atol=1e-4)
  np.testing.assert_array_equal(np.asarray(out.visible), ref_v)
  np.testing.assert_array_equal(np.asarray(out.category), np.asarray(flow.category))
  jitted = jax.jit(lambda f: vd.resample_time(f, src_fps, dst_fps))(flow)
  np.testing.assert_allclose(np.asarray(jitted.tracks), np.asarray(out.tracks), atol=1e-5)
  short = vd.resample_time(flow, src_fps, dst_fps, num_frames=3)
  np.testing.assert_allclose(np.asarray(short.tracks), ref_t[:3], atol=1e-4)
  with pytest.raises(ValueError, match=f"num_frames expected 1..{expected_frames}"):
    vd.resample_time(flow, src_fps, dst_fps, num_frames=expected_frames + 1)
  with pytest.raises(ValueError, match="dst_fps"):
    vd.resample_time(flow, src_fps, 0.0)


def test_resize_round_trip_and_pixel_centres():
  rng = np.random.default_rng(8)
  flow = _random_flow(rng)
  back = vd.resize(vd.resize(flow, 83, 29), flow.width, flow.height)
  np.testing.assert_allclose(np.asarray(back.tracks), np.asarray(flow.tracks), atol=1e-4)
  assert (vd.resize(flow, 83, 29).width, vd.resize(flow, 83, 29).height) == (83, 29)
  h, w = 6, 8
  rows, cols = np.mgrid[0:h, 0:w]
  centres = np.stack([cols + 0.5, rows + 0.5], -1).reshape(1, -1, 2).astype(np.float32)
  grid = ActionFlow.create(centres, np.ones((1, h * w), bool), np.zeros(h * w, np.int8), width=w, height=h)
  # 3x: the centre of pixel (i, j) lands on the centre of pixel (3i + 1, 3j + 1): (j + 0.5) 3 = 3j + 1.5.
  np.testing.assert_allclose(np.asarray(vd.resize(grid, 3 * w, 3 * h).tracks)[0],
                             np.stack([3 * cols + 1.5, 3 * rows + 1.5], -1).reshape(-1, 2), atol=1e-5)
  # 2x: it lands on 2j + 1, the shared corner (= centre) of the 2x2 block {2i, 2i+1} x {2j, 2j+1}, which
  # is where OpenCV's half-pixel bilinear upscaling puts the intensity centroid of that pixel.
  doubled = np.asarray(vd.resize(grid, 2 * w, 2 * h).tracks)[0].reshape(h, w, 2)
  yy, xx = np.mgrid[0:2 * h, 0:2 * w] + 0.5
  for i, j in [(2, 3), (3, 4), (1, 5)]:
    delta = np.zeros((h, w), np.float32)
    delta[i, j] = 1.0
    up = cv2.resize(delta, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR)
    centroid = np.array([(up * xx).sum(), (up * yy).sum()]) / up.sum()
    np.testing.assert_allclose(doubled[i, j], centroid, atol=1e-5)
    np.testing.assert_allclose(doubled[i, j], [2 * j + 1, 2 * i + 1], atol=1e-6)
  with pytest.raises(ValueError, match="resize: expected positive"):
    vd.resize(flow, 0, 10)


# ---------------------------------------------------------------------------------------- labels


def test_label_by_masks_matches_numpy_loop():
  rng = np.random.default_rng(9)
  width, height, n = 40, 30, 200
  uv = rng.uniform(-3, [width + 3, height + 3], size=(4, n, 2)).astype(np.float32)
  vis = rng.random((4, n)) > 0.2
  cat = rng.integers(-1, 3, size=n).astype(np.int8)
  flow = ActionFlow.create(uv, vis, cat, width=width, height=height)
  emb = rng.random((height, width)) > 0.6
  instances = rng.integers(0, 4, size=(height, width))  # 0 background, 1..3 object instances
  for objects in (instances > 0, instances):
    got = np.asarray(vd.label_by_masks(flow, emb, objects).category)
    expected = np.empty(n, np.int8)
    for k in range(n):
      u, v = uv[0, k]
      col, row = int(np.floor(u)), int(np.floor(v))
      inside = 0 <= col < width and 0 <= row < height
      if cat[k] < 0:
        expected[k] = -1
      elif not (vis[0, k] and inside):
        expected[k] = 0
      elif emb[row, col]:
        expected[k] = 1
      elif objects[row, col] > 0:
        expected[k] = 2
      else:
        expected[k] = 0
    np.testing.assert_array_equal(got, expected)
  assert set(np.unique(expected)) == {-1, 0, 1, 2}
  only_objects = np.asarray(vd.label_by_masks(flow, None, instances).category)
  assert not (only_objects == 1).any() and (only_objects == 2).any()
  with pytest.raises(ValueError, match=r"embodiment_mask expected the flow's size 30x40.*got shape \(15, 20\)"):
    vd.label_by_masks(flow, emb[::2, ::2], instances)
  with pytest.raises(ValueError, match="embodiment_mask expected dtype bool"):
    vd.label_by_masks(flow, emb.astype(np.float32), None)
