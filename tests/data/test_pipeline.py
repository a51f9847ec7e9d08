"""The grain pipeline on tiny datasets written here: shapes and dtypes, samples against `windows.load_window`
and `sampling.sample_tracks` (with dataset / camera overrides), latents against a numpy pixel shuffle and
against stored ones, numpy float64 normalisation and latent pooling, determinism, exact resume from a saved
state, mixture proportions within a binomial bound, disjoint covering host shards, the resize-and-crop
geometry, and the errors of bad configurations and data."""

from __future__ import annotations

import json
import re

import jax
import numpy as np
import pytest
from test_layout import random_quaternions

from hydra0_jax.data import layout, pipeline, windows
from hydra0_jax.flow import sampling
from hydra0_jax.flow.tracks import ActionFlow
from hydra0_jax.models.codec import PixelShuffleCodec

W, H, T_EPISODE, WINDOW = 32, 24, 27, 9  # 3 windows of 9 frames (K = 3 latent frames) per stream
LATENT = (3, 6, 8, 4)  # stored latents [k, h, w, C] per window


def make_episode(rng, episode_id, cameras, caption="push the block", embodiment="arm7"):
  streams = {}
  for camera in cameras:
    n = int(rng.integers(10, 15))
    category = np.concatenate([rng.integers(0, 3, n - 2), [-1, -1]]).astype(np.int8)
    start = rng.uniform([2, 2], [W - 2, H - 2], (n, 2))
    tracks = start[None] + np.cumsum(rng.normal(0, 1.5, (T_EPISODE, n, 2)), axis=0)
    flow = ActionFlow.create(tracks.astype(np.float32), rng.random((T_EPISODE, n)) > 0.2, category, width=W,
                             height=H)
    streams[camera] = layout.CameraData(
        K=np.array([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]]), T_CW=np.eye(4), flow=flow,
        query_points=tracks[0].astype(np.float32),
        video=rng.integers(0, 256, (T_EPISODE, H, W, 3), dtype=np.uint8),
        latents={"toy": rng.normal(size=(T_EPISODE // WINDOW,) + LATENT).astype(np.float32)})
  pose = np.concatenate([rng.normal(size=(T_EPISODE, 1, 3)), random_quaternions(rng, (T_EPISODE, 1))], -1)
  states = layout.States(qpos=rng.normal(size=(T_EPISODE, 3)), joint_targets=rng.normal(size=(T_EPISODE, 2)),
                         ee_pose=pose, gripper=rng.uniform(size=(T_EPISODE, 1)), ee_names=("ee",))
  return layout.Episode(episode_id=episode_id, embodiment_id=embodiment, task_id="push", caption=caption, fps=16.0,
                        states=states, cameras=streams)


def write_dataset(root, name, seed, episodes, cameras):
  rng = np.random.default_rng(seed)
  ids = [f"ep{i}" for i in range(episodes)]
  layout.write_manifest(root, layout.Manifest(name=name, fps=16.0, resolution=(W, H), cameras=cameras,
                                              embodiments={"arm7": "single arm"}, license="MIT",
                                              splits={"train": ids, "val": [], "test": []}))
  for i, episode_id in enumerate(ids):
    caption = "none" if i == 1 else f"push the block {i}"  # ep1 fails the caption filter
    layout.write_episode(root, make_episode(rng, episode_id, cameras, caption), lossless=True)
  windows.build_index(root, window=WINDOW, fps=16.0, filters=("caption",))
  return str(root)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
  a = write_dataset(tmp_path_factory.mktemp("a"), "alpha", 0, 4, ("front", "wrist"))  # 18 kept windows
  b = write_dataset(tmp_path_factory.mktemp("b"), "beta", 1, 3, ("front",))  # 6 kept windows
  return a, b


SMALL = sampling.SamplingConfig(part_range=(1, 4), all_range=(5, 8), dataset_probs={"beta": (0.5, 0.0, 0.0, 0.5)},
                                camera_probs={("alpha", "wrist"): (0.0, 0.0, 1.0, 0.0)})


def config(**overrides):
  fields = dict(batch_size=4, seed=3, max_tracks=10, sampling=SMALL, num_threads=2, prefetch=4)
  fields.update(overrides)
  return pipeline.PipelineConfig(**fields)


def take(iterator, count):
  return [next(iterator) for _ in range(count)]


def assert_batches_equal(first, second):
  for x, y in zip(first, second):
    assert x.keys() == y.keys()
    for field in x:
      np.testing.assert_array_equal(x[field], y[field], err_msg=field)


def pixel_shuffle_reference(video, s, g=4):
  """latent[b, k, i, j, ((f s + p) s + q) 3 + c] = video[b, frame(k, f), i s + p, j s + q, c] (codec docstring)."""
  b, t, h, w, _ = video.shape
  k = 1 + (t - 1) // g
  out = np.zeros((b, k, h // s, w // s, g * 3 * s * s), video.dtype)
  for kk in range(k):
    for f in range(g):
      frame = 0 if kk == 0 else g * kk - (g - 1) + f
      for p in range(s):
        for q in range(s):
          channel = ((f * s + p) * s + q) * 3
          out[:, kk, :, :, channel:channel + 3] = video[:, frame, p::s, q::s]
  return out


def pool_reference(tracks, visible, stride=4):
  """architecture.md §3 latent time in float64: latent 0 <- frame 0, k <- frames 4k-3 .. 4k; mean of visible ones."""
  t = tracks.shape[0]
  groups = [[0]] + [list(range(stride * k - stride + 1, stride * k + 1)) for k in range(1, 1 + (t - 1) // stride)]
  pooled = np.zeros((len(groups),) + tracks.shape[1:], np.float64)
  seen = np.zeros((len(groups), tracks.shape[1]), bool)
  for k, frames in enumerate(groups):
    count = visible[frames].sum(0)
    seen[k] = count > 0
    total = (np.where(visible[frames][..., None], tracks[frames], 0.0)).sum(0)
    pooled[k] = np.where(seen[k][:, None], total / np.maximum(count, 1)[:, None], 0.0)
  return pooled, seen


# ---------------------------------------------------------------------------------------------- batches


def test_batch_shapes_dtypes_and_latents(roots):
  codec = PixelShuffleCodec(spatial_stride=4)
  batch = next(pipeline.make_iterator([pipeline.DatasetSpec(roots[0])], config(codec=codec)))
  b, n, k = 4, 10, 3
  expected = dict(video=((b, WINDOW, H, W, 3), np.uint8), latents=((b, k, H // 4, W // 4, codec.channels), np.float32),
                  tracks=((b, WINDOW, n, 2), np.float32), tracks_norm=((b, WINDOW, n, 2), np.float32),
                  visible=((b, WINDOW, n), np.bool_), latent_tracks=((b, k, n, 2), np.float32),
                  latent_visible=((b, k, n), np.bool_), category=((b, n), np.int8), mode=((b,), np.int32),
                  num_tracks=((b,), np.int32), dataset=((b,), np.int32), window_index=((b,), np.int32),
                  record=((b,), np.int64), epoch=((b,), np.int64))
  for field, (shape, dtype) in expected.items():
    assert batch[field].shape == shape and batch[field].dtype == dtype, field
  for field in ("caption", "episode_id", "camera"):
    assert batch[field].shape == (b,) and batch[field].dtype.kind == "U", field
  reference = pixel_shuffle_reference(batch["video"].astype(np.float64) / 127.5 - 1.0, 4)
  np.testing.assert_allclose(batch["latents"], reference, atol=1e-6)
  short = min(W, H)
  np.testing.assert_allclose(batch["tracks_norm"],
                             (2.0 * batch["tracks"].astype(np.float64) - np.array([W, H])) / short, atol=1e-5)
  for i in range(b):
    pooled, seen = pool_reference(batch["tracks_norm"][i].astype(np.float64), batch["visible"][i])
    np.testing.assert_array_equal(batch["latent_visible"][i], seen)
    np.testing.assert_allclose(np.where(seen[..., None], batch["latent_tracks"][i], 0.0), pooled, atol=1e-5)
  assert set(batch["caption"]) <= {f"push the block {j}" for j in range(4)}  # ep1 ("none") was filtered


def test_samples_follow_load_window_and_sample_tracks(roots):
  specs = [pipeline.DatasetSpec(roots[0], weight=2.0), pipeline.DatasetSpec(roots[1])]
  cfg = config()
  iterator = pipeline.make_iterator(specs, cfg)
  records = [windows.read_index(root) for root in roots]
  names, modes = ("alpha", "beta"), []
  for batch in take(iterator, 6):
    for i in range(cfg.batch_size):
      d, line, epoch = int(batch["dataset"][i]), int(batch["record"][i]), int(batch["epoch"][i])
      record = records[d][line]
      assert record["keep"] and (batch["episode_id"][i], batch["camera"][i]) == (record["episode_id"], record["camera"])
      window = windows.load_window(roots[d], record).cameras[record["camera"]]
      np.testing.assert_array_equal(batch["video"][i], window.video)
      key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), d), epoch), line)
      mode, selected = sampling.sample_tracks(key, window.flow.category, part_range=(1, 4), all_range=(5, 8),
                                              probs=sampling.resolve_probs(SMALL, names[d], record["camera"]))
      chosen = np.flatnonzero(np.asarray(selected))
      assert batch["mode"][i] == int(mode) and batch["num_tracks"][i] == len(chosen)
      np.testing.assert_array_equal(batch["tracks"][i, :, :len(chosen)], np.asarray(window.flow.tracks)[:, chosen])
      np.testing.assert_array_equal(batch["visible"][i, :, :len(chosen)], np.asarray(window.flow.visible)[:, chosen])
      np.testing.assert_array_equal(batch["category"][i, :len(chosen)], np.asarray(window.flow.category)[chosen])
      assert (batch["category"][i, len(chosen):] == -1).all() and not batch["visible"][i, :, len(chosen):].any()
      modes.append((names[d], record["camera"], int(mode)))
  # The overrides route: alpha's wrist camera is object-only, beta is none or all, alpha's front the default.
  assert {m for n, c, m in modes if (n, c) == ("alpha", "wrist")} == {sampling.MODE_OBJECT}
  assert {m for n, c, m in modes if n == "beta"} <= {sampling.MODE_NONE, sampling.MODE_ALL}
  assert len({m for n, c, m in modes if (n, c) == ("alpha", "front")}) >= 2


def test_sample_key_is_the_fold_in_chain_over_the_uint32_range():
  """The jitted key (one dispatch) against eager fold-ins, at the ends of the uint32 range."""
  for args in [(0, 0, 0, 0), (3, 1, 7, 2**31 - 1), (2**31 + 5, 2, 2**31, 2**32 - 1)]:
    want = jax.random.key(args[0])
    for value in args[1:]:
      want = jax.random.fold_in(want, value)
    np.testing.assert_array_equal(jax.random.key_data(pipeline.sample_key(*args)), jax.random.key_data(want))


def test_precomputed_latents_without_video(roots):
  cfg = config(include_video=False, precomputed_latents="toy")
  batch = next(pipeline.make_iterator([pipeline.DatasetSpec(roots[1])], cfg))
  assert "video" not in batch and batch["latents"].shape == (4,) + LATENT
  for i in range(4):
    record = windows.read_index(roots[1])[int(batch["record"][i])]
    stored = layout.read_episode(roots[1], record["episode_id"], cameras=["front"], load_video=False)
    np.testing.assert_array_equal(batch["latents"][i], stored.cameras["front"].latents["toy"][record["window_index"]])


def test_resolution_resizes_and_crops(roots):
  cfg = config(resolution=(16, 16))
  batch = next(pipeline.make_iterator([pipeline.DatasetSpec(roots[1])], cfg))
  assert batch["video"].shape == (4, WINDOW, 16, 16, 3) and batch["tracks_norm"].shape == (4, WINDOW, 10, 2)
  np.testing.assert_allclose(batch["tracks_norm"], (2.0 * batch["tracks"].astype(np.float64) - 16) / 16, atol=1e-5)
  for i in range(4):
    line, epoch = int(batch["record"][i]), int(batch["epoch"][i])
    record = windows.read_index(roots[1])[line]
    window = windows.load_window(roots[1], record).cameras["front"]
    key = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), 0), epoch), line)
    _, selected = sampling.sample_tracks(key, window.flow.category, probs=SMALL.dataset_probs["beta"],
                                         part_range=(1, 4), all_range=(5, 8))
    chosen = np.flatnonzero(np.asarray(selected))
    # 32 x 24 covers 16 x 16 at scale 2/3: 21 x 16 (rounded), centre crop drops columns 0, 1 and 18 .. 20.
    expected = np.asarray(window.flow.tracks, np.float64)[:, chosen] * np.array([21 / 32, 16 / 24]) - np.array([2, 0])
    inside = (expected >= 0).all(-1) & (expected < 16).all(-1)
    np.testing.assert_allclose(batch["tracks"][i, :, :len(chosen)], expected, atol=1e-4)
    np.testing.assert_array_equal(batch["visible"][i, :, :len(chosen)],
                                  np.asarray(window.flow.visible)[:, chosen] & inside)


def test_fit_resolution_moves_tracks_with_the_image():
  rng = np.random.default_rng(4)
  centres = rng.uniform([6, 6], [W - 6, H - 6], (5, 2))
  rows, cols = np.mgrid[0:H, 0:W] + 0.5
  frames = []
  for u, v in centres:  # one smooth blob per frame, peaked at the track
    blob = np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / 8.0)
    frames.append(np.repeat((255 * blob)[..., None], 3, -1).astype(np.uint8))
  video, tracks = np.stack(frames), centres[:, None, :].astype(np.float32)
  for target in ((16, 16), (48, 48), (40, 20)):
    out, moved, visible = pipeline.fit_resolution(video, tracks, np.ones((5, 1), bool), (W, H), target)
    assert out.shape == (5, target[1], target[0], 3)
    for t in range(5):
      if visible[t, 0]:
        peak = np.unravel_index(np.argmax(out[t, ..., 0].astype(float)), out.shape[1:3])
        assert np.hypot(peak[1] + 0.5 - moved[t, 0, 0], peak[0] + 0.5 - moved[t, 0, 1]) <= 1.0, (target, t)
      inside = 0 <= moved[t, 0, 0] < target[0] and 0 <= moved[t, 0, 1] < target[1]
      assert visible[t, 0] == inside


# ------------------------------------------------------------------------------- determinism and resume


def test_same_seed_same_batches_other_seed_differs(roots):
  specs = [pipeline.DatasetSpec(roots[0]), pipeline.DatasetSpec(roots[1])]
  first = take(pipeline.make_iterator(specs, config()), 4)
  assert_batches_equal(first, take(pipeline.make_iterator(specs, config(num_threads=0)), 4))
  # Collated on the consumer's thread (no batch prefetch): the same batches.
  assert_batches_equal(first, take(pipeline.make_iterator(specs, config(num_threads=0, batch_prefetch=0)), 4))
  other = take(pipeline.make_iterator(specs, config(seed=4)), 4)
  assert any(not np.array_equal(x["record"], y["record"]) or not np.array_equal(x["mode"], y["mode"])
             for x, y in zip(first, other))


def test_resume_from_saved_state(roots):
  # With the default batch prefetch the reader runs ahead of what was handed out; the saved state is
  # that of the last batch taken.
  specs = [pipeline.DatasetSpec(roots[0], weight=3.0), pipeline.DatasetSpec(roots[1])]
  uninterrupted = pipeline.make_iterator(specs, config())
  take(uninterrupted, 3)
  state = json.loads(json.dumps(uninterrupted.get_state()))  # it survives a JSON checkpoint
  expected = take(uninterrupted, 4)  # crosses into the second epoch of both datasets
  assert_batches_equal(expected, take(pipeline.make_iterator(specs, config(), state=state), 4))
  assert max(int(b["epoch"].max()) for b in expected) >= 1


def test_window_cache_gives_the_same_batches_and_skips_decoding(roots, monkeypatch):
  specs = [pipeline.DatasetSpec(roots[1])]  # 6 windows: two epochs in 3 batches of 4
  expected = take(pipeline.make_iterator(specs, config(num_threads=0)), 3)
  calls = []  # counted without the batch prefetch (it reads ahead of what is taken)
  original = windows.load_window
  monkeypatch.setattr(windows, "load_window", lambda *a, **k: calls.append(a[1]["window_index"]) or original(*a, **k))
  got = take(pipeline.make_iterator(specs, config(num_threads=0, cache_bytes=2**30, batch_prefetch=0)), 3)
  assert_batches_equal(expected, got)
  assert len(calls) == 6  # every window decoded once, the second epoch served from memory
  calls.clear()
  take(pipeline.make_iterator(specs, config(num_threads=0, cache_bytes=1, batch_prefetch=0)), 3)
  assert len(calls) == 12  # a cache too small for one window keeps nothing
  # The video left as its rows (stack_video False): the same batches once stacked, the rows the cached arrays.
  rows = take(pipeline.make_iterator(specs, config(num_threads=0, cache_bytes=2**30, stack_video=False)), 3)
  for batch in rows:
    assert isinstance(batch["video"], pipeline.Rows) and batch["video"].shape == (4, WINDOW, H, W, 3)
    batch["video"] = np.asarray(batch["video"])
  assert_batches_equal(expected, rows)


# ---------------------------------------------------------------------------------- mixture and shards


def test_mixture_weights_give_the_proportions(roots):
  specs = [pipeline.DatasetSpec(roots[0], weight=3.0), pipeline.DatasetSpec(roots[1], weight=1.0)]
  cfg = config(batch_size=8, include_video=False, precomputed_latents="toy", num_threads=2)
  datasets = np.concatenate([b["dataset"] for b in take(pipeline.make_iterator(specs, cfg), 20)])
  share, n = float(np.mean(datasets == 0)), len(datasets)
  assert abs(share - 0.75) <= 4 * np.sqrt(0.75 * 0.25 / n), share  # 4 binomial standard deviations


def test_shards_are_disjoint_and_cover_the_index(roots):
  spec = pipeline.DatasetSpec(roots[0])
  everything = {line for line, _ in pipeline.load_records(spec)}
  assert len(everything) == 18
  seen = []
  for shard in range(2):
    cfg = config(batch_size=1, num_epochs=1, drop_remainder=False, shard_index=shard, shard_count=2,
                 include_video=False, precomputed_latents="toy")
    seen.append([int(b["record"][0]) for b in pipeline.make_iterator([spec], cfg)])
  assert set(seen[0]).isdisjoint(seen[1]) and set(seen[0]) | set(seen[1]) == everything
  assert sorted(map(len, seen)) == [9, 9] and all(len(s) == len(set(s)) for s in seen)
  default = [int(b["record"][0]) for b in pipeline.make_iterator(  # jax.process_index() 0 of 1: everything
      [spec], config(batch_size=1, num_epochs=1, drop_remainder=False, include_video=False, precomputed_latents="toy"))]
  assert sorted(default) == sorted(everything)


# ---------------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize("overrides, message", [
    (dict(max_tracks=7), "max_tracks: expected >= the largest sampled count 8"),
    (dict(batch_size=0), "batch_size: expected an integer >= 1, got 0"),
    (dict(codec=PixelShuffleCodec(4), precomputed_latents="toy"), "at most one of codec and precomputed_latents"),
    (dict(include_video=False), "expected include_video, a codec or precomputed_latents"),
    (dict(codec=PixelShuffleCodec(4), stack_video=False), "stack_video: expected True with a codec"),
    (dict(shard_index=2, shard_count=2), "shard_index: expected in [0, 2), got 2"),
    (dict(resolution=(15, 16)), "resolution: expected (W, H) even positive integers"),
])
def test_bad_config(roots, overrides, message):
  with pytest.raises(ValueError, match=re.escape(message)):
    pipeline.build([pipeline.DatasetSpec(roots[1])], config(**overrides))


def test_bad_specs_and_data(roots, tmp_path):
  with pytest.raises(ValueError, match=r"specs\[0\].weight: expected a finite number > 0, got 0"):
    pipeline.build([pipeline.DatasetSpec(roots[1], weight=0)], config())
  with pytest.raises(ValueError, match="specs: expected a non-empty sequence"):
    pipeline.build([], config())
  with pytest.raises(ValueError, match="expected at least one window for shard 0 of 1 \\(split 'val'"):
    pipeline.build([pipeline.DatasetSpec(roots[1], split="val")], config())
  with pytest.raises(ValueError, match=r"latents/other.npy: file: expected the precomputed latents"):
    next(pipeline.make_iterator([pipeline.DatasetSpec(roots[1])], config(precomputed_latents="other")))
  with pytest.raises(ValueError, match=r"episode 'ep\d' camera 'front' .*resolution: expected the index's size"):
    next(pipeline.make_iterator([pipeline.DatasetSpec(roots[1])], config(precomputed_latents="toy",
                                                                          resolution=(16, 16))))

