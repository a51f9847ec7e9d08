"""The training data pipeline (grain): window index -> decoded windows -> sampled flow condition -> batches.

Paper §3 "Datasets" (the window index, the multi-corpus mixture) and §2.1 "Training-time flow sampling" /
appendix "Training-Time Track Sampling" (the per-sample mode and track subset, architecture.md §1.2). Per dataset
(`DatasetSpec`: a root and a mixture weight), the kept windows of the index (`windows.read_index`) become a
grain `MapDataset` that is sharded per host (a strided slice, before shuffling, so shards are disjoint and
cover the index), shuffled (re-shuffled every epoch) and repeated; the datasets are interleaved by weight
with `MapDataset.mix`. Each element is then

1. decoded as `windows.load_window` does (resampled to the index's fps and size);
2. resized and centre-cropped to the model resolution when it differs (tracks follow, and leave the
   visible set where they leave the crop);
3. given its flow condition: `sampling.sample_tracks` with the (dataset, camera) probabilities of
   `sampling.resolve_probs`, under a typed key derived only from (seed, dataset, epoch, index line), so
   a sample does not depend on the host count, the thread schedule or where the run was resumed; the
   selected tracks are packed into a fixed maximum N (category -1 and invisible beyond them);

and batches get the model-side arrays: normalised tracks (architecture.md §3), their latent-frame pooling
(`motion.pool_to_latent`, the input of the splat) and latents, encoded through a `models.codec.Codec` or
read from `<camera>/latents/<codec>.npy`. The iterator is grain's: `get_state()` / `set_state()` resume it
exactly (the state is the next element index; everything downstream is a function of it).

Batch (B = batch_size, T frames, N = max_tracks, K = 1 + (T - 1) / 4 latent frames):
  video uint8 [B, T, H, W, 3] (include_video; model input is video / 127.5 - 1; `Rows` of [T, H, W, 3] with
  stack_video False), latents float32
  [B, K, h, w, C] (codec or precomputed_latents), tracks float32 [B, T, N, 2] pixels of the output video,
  tracks_norm [B, T, N, 2], visible bool [B, T, N], latent_tracks [B, K, N, 2], latent_visible [B, K, N],
  category int8 [B, N], mode / num_tracks int32 [B], actions float32 [B, T, action_dim] (with action_dim),
  target_actions / target_states float32 [B, T, D] with bool masks target_action_mask / target_state_mask
  (with robot_targets: the world action model's per-frame targets, data/targets.py), and for logging and error reports caption,
  episode_id, camera (str [B]), dataset, window_index int32 [B], record, epoch int64 [B].
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
from typing import Any, Sequence

import cv2
import grain
import jax
import numpy as np

from hydra0_jax import files
from hydra0_jax.data import layout, targets, windows
from hydra0_jax.data.actions import frame_actions
from hydra0_jax.files import is_int, is_real
from hydra0_jax.flow import sampling
from hydra0_jax.flow.motion import pool_to_latent
from hydra0_jax.flow.tracks import PADDING, to_normalized
from hydra0_jax.models.codec import num_latent_frames
from hydra0_jax.parallel import Rows


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
  """One dataset of the mixture. `name` keys `SamplingConfig` overrides (default: the manifest's name);
  `split` None takes every window; `keep_only` drops windows the index's filters rejected."""
  root: str
  weight: float = 1.0
  name: str | None = None
  index: str = windows.INDEX
  split: str | None = "train"
  cameras: tuple[str, ...] | None = None
  keep_only: bool = True


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  """`resolution` (W, H) of the model input, None: the index's. `codec` encodes the video into latents;
  `precomputed_latents` names the codec whose stored latents are read instead (not both). Shards default
  to `jax.process_index()` of `jax.process_count()`. `num_epochs` None repeats forever. `action_dim` adds
the per-frame native actions (`data.actions.frame_actions`, 10 per end effector) zero-padded to
that width, for the native-action baseline. `cache_bytes` keeps up to that many bytes of decoded windows in
memory (first come, first kept), so later epochs of a small corpus skip the video decode. `robot_targets`
adds the world action model's per-frame action and state targets with their masks (data/targets.py).
`num_threads` / `prefetch`: grain's reader threads and the samples they read ahead; `batch_prefetch`:
collated batches kept ready by a background thread (0: collate when the consumer asks), so the
training loop's thread only dispatches steps. `stack_video` False leaves the batch's video as its `Rows`
(one array per sample), which `parallel.global_batch_from_local` moves to the devices row by row and stacks
there: the host then never writes the batch's ~220 MB of video a second time (no codec in the pipeline)."""
  batch_size: int = 8
  seed: int = 0
  max_tracks: int = 1024
  resolution: tuple[int, int] | None = None
  sampling: sampling.SamplingConfig = sampling.SamplingConfig()
  temporal_stride: int = 4
  codec: Any = None
  precomputed_latents: str | None = None
  include_video: bool = True
  action_dim: int | None = None
  robot_targets: targets.RobotTargets | None = None
  cache_bytes: int = 0
  num_epochs: int | None = None
  shuffle: bool = True
  drop_remainder: bool = True
  shard_index: int | None = None
  shard_count: int | None = None
  num_threads: int = 2
  prefetch: int = 16
  batch_prefetch: int = 2
  stack_video: bool = True


@functools.cache
def _host_device():
  """The CPU device, None when JAX was started without one (`JAX_PLATFORMS` without cpu)."""
  try:
    return jax.devices("cpu")[0]
  except RuntimeError:
    return None


def on_host():
  """Context in which the pipeline's own JAX work runs on the CPU (the sample keys, the track sampling, the
  latent pooling of the tracks). On an accelerator host that work would otherwise go to the default
  device from the reader threads, queue behind the training step there, and hold each thread until the
  step finished. jax.random is the same on every backend, so the samples do not change."""
  device = _host_device()
  return jax.default_device(device) if device is not None else contextlib.nullcontext()


def sample_key(seed: int, dataset: int, epoch: int, record: int) -> jax.Array:
  """The typed key of one sample: (seed, dataset position in the mixture, epoch, line in the index)."""
  return _sample_key(*map(np.uint32, (seed, dataset, epoch, record)))  # one dtype: one compile


@jax.jit
def _sample_key(seed, dataset, epoch, record):
  # One dispatch instead of four: eagerly, the key and its three fold-ins cost about 2.7 ms of Python a
  # sample on a reader thread, jitted 20 us, the same key bits (docs/perf.md, "The input pipeline").
  key = jax.random.key(seed)
  for value in (dataset, epoch, record):
    key = jax.random.fold_in(key, value)
  return key


def _check_int(name: str, value, low: int) -> int:
  if not is_int(value) or value < low:
    raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
  return int(value)


def check_config(config: PipelineConfig) -> tuple[int, int]:
  """Validates the configuration; returns the resolved (shard_index, shard_count)."""
  _check_int("PipelineConfig.batch_size", config.batch_size, 1)
  _check_int("PipelineConfig.seed", config.seed, 0)
  _check_int("PipelineConfig.temporal_stride", config.temporal_stride, 1)
  _check_int("PipelineConfig.num_threads", config.num_threads, 0)
  _check_int("PipelineConfig.prefetch", config.prefetch, 1)
  _check_int("PipelineConfig.batch_prefetch", config.batch_prefetch, 0)
  if config.num_epochs is not None:
    _check_int("PipelineConfig.num_epochs", config.num_epochs, 1)
  if config.action_dim is not None:
    _check_int("PipelineConfig.action_dim", config.action_dim, 1)
  _check_int("PipelineConfig.cache_bytes", config.cache_bytes, 0)
  if config.robot_targets is not None and not isinstance(config.robot_targets, targets.RobotTargets):
    raise ValueError(f"PipelineConfig.robot_targets: expected None or a data.targets.RobotTargets, got "
                     f"{type(config.robot_targets).__name__}")
  if not isinstance(config.sampling, sampling.SamplingConfig):
    raise ValueError(f"PipelineConfig.sampling: expected a SamplingConfig, got {type(config.sampling).__name__}")
  most = max(config.sampling.part_range[1], config.sampling.all_range[1])
  if _check_int("PipelineConfig.max_tracks", config.max_tracks, 1) < most:
    raise ValueError(f"PipelineConfig.max_tracks: expected >= the largest sampled count {most} "
                     f"(SamplingConfig part_range / all_range), got {config.max_tracks}")
  if config.resolution is not None:
    if len(config.resolution) != 2 or any(_check_int("PipelineConfig.resolution", x, 2) % 2
                                          for x in config.resolution):
      raise ValueError(f"PipelineConfig.resolution: expected (W, H) even positive integers, got {config.resolution!r}")
  if config.codec is not None and config.precomputed_latents is not None:
    raise ValueError("PipelineConfig: expected at most one of codec and precomputed_latents, got both")
  if config.codec is not None and not all(hasattr(config.codec, a) for a in ("encode", "temporal_stride")):
    raise ValueError(f"PipelineConfig.codec: expected a models.codec.Codec, got {type(config.codec).__name__}")
  if config.precomputed_latents is not None and not layout.NAME_PATTERN.match(str(config.precomputed_latents)):
    raise ValueError(f"PipelineConfig.precomputed_latents: expected a codec name, got {config.precomputed_latents!r}")
  if not config.stack_video and config.codec is not None:
    raise ValueError("PipelineConfig.stack_video: expected True with a codec in the pipeline (it encodes the stacked "
                     "video on the host), got False")
  if not (config.include_video or config.codec is not None or config.precomputed_latents is not None):
    raise ValueError("PipelineConfig: expected include_video, a codec or precomputed_latents, got none of them")
  index = jax.process_index() if config.shard_index is None else config.shard_index
  count = jax.process_count() if config.shard_count is None else config.shard_count
  _check_int("PipelineConfig.shard_count", count, 1)
  if _check_int("PipelineConfig.shard_index", index, 0) >= count:
    raise ValueError(f"PipelineConfig.shard_index: expected in [0, {count}), got {index}")
  return int(index), int(count)


def load_records(spec: DatasetSpec) -> list[tuple[int, dict]]:
  """(line in the index, record) of the windows the spec takes, in index order."""
  records = windows.read_index(spec.root, spec.index)
  return [(line, r) for line, r in enumerate(records)
          if (not spec.keep_only or r["keep"]) and (spec.split is None or r["split"] == spec.split)
          and (spec.cameras is None or r["camera"] in spec.cameras)]


# ------------------------------------------------------------------------------------------ one sample


def crop_transform(size: tuple[int, int], target: tuple[int, int]):
  """(resized (W', H'), offset (ox, oy)) of resize-to-cover then centre crop from size (w, h) to target."""
  (w, h), (tw, th) = size, target
  scale = max(tw / w, th / h)
  resized = (max(tw, int(round(w * scale))), max(th, int(round(h * scale))))
  return resized, ((resized[0] - tw) // 2, (resized[1] - th) // 2)


def fit_resolution(video, tracks, visible, size: tuple[int, int], target: tuple[int, int]):
  """Resize-to-cover (aspect kept, cv2 INTER_AREA when shrinking as the index's resampling, else
  INTER_CUBIC) and centre crop from size (w, h) to target (W, H). video [T, h, w, 3] uint8 or None;
  tracks [T, N, 2] pixels scale by (W'/w, H'/h) and shift by the crop offset (corner-origin pixels,
  architecture.md §3); a track leaving the crop is invisible there. Returns (video, tracks, visible)."""
  (resized, (ox, oy)), (tw, th) = crop_transform(size, target), target
  tracks = (np.asarray(tracks, np.float32) * np.array([resized[0] / size[0], resized[1] / size[1]], np.float32)
            - np.array([ox, oy], np.float32))
  inside = (tracks[..., 0] >= 0) & (tracks[..., 0] < tw) & (tracks[..., 1] >= 0) & (tracks[..., 1] < th)
  if video is not None:
    shrink = resized[0] <= size[0] and resized[1] <= size[1]
    method = cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
    video = np.stack([cv2.resize(frame, resized, interpolation=method)[oy:oy + th, ox:ox + tw] for frame in video])
  return video, tracks, np.asarray(visible, bool) & inside


def _precomputed(spec: DatasetSpec, record: dict, codec: str) -> np.ndarray:
  path = os.path.join(layout.episode_dir(spec.root, record["episode_id"]), record["camera"], "latents",
                      f"{codec}.npy")
  if not os.path.isfile(path):
    raise ValueError(f"{path}: file: expected the precomputed latents of codec {codec!r}, got no such file")
  with files.NPY_LOCK:  # the header parse is not thread-safe on Python 3.11 (files.py)
    latents = np.load(path, mmap_mode="r", allow_pickle=False)
  k = num_latent_frames(record["length"])
  if latents.ndim == 5:  # one encoding per window, in the camera's window order
    if record["window_index"] >= latents.shape[0]:
      raise ValueError(f"{path}: latents: expected [num_windows > {record['window_index']}, k, h, w, C], "
                       f"got shape {latents.shape}")
    latents = latents[record["window_index"]]
  elif latents.ndim == 4:  # one encoding of the stored stream: only a window that is that stream fits
    info = layout.read_episode_info(spec.root, record["episode_id"])
    camera = info["cameras"][record["camera"]]
    whole = (record["start"] == 0 and record["source_stop"] == info["num_frames"] == record["length"]
             and math.isclose(record["fps"], info["fps"])
             and (record["width"], record["height"]) == (camera["width"], camera["height"]))
    if not whole:
      raise ValueError(f"{path}: latents: expected [num_windows, k, h, w, C] (the window is not the whole "
                       f"stored stream), got shape {latents.shape}")
  else:
    raise ValueError(f"{path}: latents: expected [k, h, w, C] or [num_windows, k, h, w, C], got {latents.shape}")
  if latents.shape[0] != k:
    raise ValueError(f"{path}: latents: expected {k} latent frames for a {record['length']}-frame window, "
                     f"got shape {latents.shape}")
  return np.asarray(latents, np.float32)


class WindowCache:
  """Decoded windows by (dataset, index line), up to `capacity` bytes (first come, first kept; a window
  is immutable, so threads may share it; two threads loading one window at once just both decode it)."""

  def __init__(self, capacity: int):
    self.capacity, self.used, self._items = int(capacity), 0, {}

  def get(self, key, load):
    item = self._items.get(key)
    if item is None:
      item = load()
      size = sum(np.asarray(x).nbytes for data in item.cameras.values()
                 for x in (data.video, data.flow.tracks, data.flow.visible) if x is not None)
      if self.used + size <= self.capacity:
        self._items[key] = item
        self.used += size
    return item


def load_sample(spec: DatasetSpec, name: str, dataset: int, line: int, record: dict, epoch: int,
                config: PipelineConfig, cache: WindowCache | None = None) -> dict[str, Any]:
  """One element: the decoded, fitted window with its sampled, padded flow condition (module docstring)."""
  where = (f"{spec.root}: episode {record['episode_id']!r} camera {record['camera']!r} window "
           f"{record['window_index']} (index line {line})")
  try:
    with on_host():
      return _load_sample(spec, name, dataset, line, record, epoch, config, cache)
  except ValueError as err:
    raise ValueError(f"{where}: {err}") from err


def _load_sample(spec: DatasetSpec, name: str, dataset: int, line: int, record: dict, epoch: int,
                 config: PipelineConfig, cache: WindowCache | None) -> dict[str, Any]:
  need_video = config.include_video or config.codec is not None
  load = lambda: _host_flows(windows.load_window(spec.root, record, load_video=need_video,  # noqa: E731
                                                 load_extras=False))
  window = load() if cache is None else cache.get((dataset, line), load)
  data = window.cameras[record["camera"]]
  video, tracks, visible = data.video, np.asarray(data.flow.tracks), np.asarray(data.flow.visible)
  size = data.size
  if config.resolution is not None and tuple(config.resolution) != size:
    if config.precomputed_latents is not None:
      raise ValueError(f"resolution: expected the index's size {size} with precomputed latents (they belong "
                       f"to the stored frames), got {tuple(config.resolution)}")
    video, tracks, visible = fit_resolution(video, tracks, visible, size, tuple(config.resolution))
    size = tuple(config.resolution)
  category = np.asarray(data.flow.category)
  mode, selected = sampling.sample_tracks(
      sample_key(config.seed, dataset, epoch, line), category,
      probs=sampling.resolve_probs(config.sampling, name, record["camera"]),
      part_range=config.sampling.part_range, all_range=config.sampling.all_range)
  chosen = np.flatnonzero(np.asarray(selected))
  if len(chosen) > config.max_tracks:
    raise ValueError(f"tracks: expected at most max_tracks = {config.max_tracks} selected, got {len(chosen)}")
  n, t = config.max_tracks, tracks.shape[0]
  packed_tracks = np.zeros((t, n, 2), np.float32)
  packed_tracks[:, :len(chosen)] = tracks[:, chosen]
  packed_visible = np.zeros((t, n), bool)
  packed_visible[:, :len(chosen)] = visible[:, chosen]
  packed_category = np.full(n, PADDING, np.int8)
  packed_category[:len(chosen)] = category[chosen]
  sample = dict(tracks=packed_tracks, visible=packed_visible, category=packed_category, mode=int(mode),
                num_tracks=len(chosen), size=size, caption=window.caption, episode_id=record["episode_id"],
                camera=record["camera"], dataset=dataset, window_index=record["window_index"], record=line,
                epoch=epoch)
  if config.include_video or config.codec is not None:
    sample["video"] = np.asarray(video, np.uint8)
  if config.precomputed_latents is not None:
    sample["latents"] = _precomputed(spec, record, config.precomputed_latents)
  if config.action_dim is not None:
    sample["actions"] = _padded_actions(window.states, config.action_dim)
  if config.robot_targets is not None:
    sample.update(targets.target_arrays(window.states, config.robot_targets))
  return sample


def _host_flows(window):
  """The window with each camera's tracks as numpy arrays: `ActionFlow` holds JAX arrays, and turning those
  into numpy again for every sample of a cached window cost a reader thread ~0.6 ms (a cached sample took
  4.5 -> 3.9 ms on 2 CPU cores)."""
  cameras = {}
  for name, data in window.cameras.items():
    flow = data.flow.replace(tracks=np.asarray(data.flow.tracks), visible=np.asarray(data.flow.visible),
                             category=np.asarray(data.flow.category))
    cameras[name] = dataclasses.replace(data, flow=flow)
  return dataclasses.replace(window, cameras=cameras)


def _padded_actions(states: layout.States, width: int) -> np.ndarray:
  """Per-frame native actions `[T, width]`: `frame_actions` of the window's end effectors, zero-padded
  (an embodiment with fewer end effectors than the widest of the mixture)."""
  actions = frame_actions(states.ee_pose, states.gripper)
  if actions.shape[1] > width:
    raise ValueError(f"actions: expected at most action_dim = {width} (10 per end effector), got "
                     f"{actions.shape[1]} for {np.shape(states.ee_pose)[1]} end effectors")
  return np.pad(actions, ((0, 0), (0, width - actions.shape[1])))


# ------------------------------------------------------------------------------------------ batching


@functools.partial(jax.jit, static_argnames=("width", "height", "stride"))
def _condition(tracks, visible, width: int, height: int, stride: int):
  """Normalised tracks and their latent-frame pooling for a batch [B, T, N, ...] (architecture.md §3)."""
  tracks_norm = to_normalized(tracks, width, height)
  latent_tracks, latent_visible = jax.vmap(lambda x, v: pool_to_latent(x, v, stride))(tracks_norm, visible)
  return tracks_norm, latent_tracks, latent_visible


TARGET_FIELDS = ("target_actions", "target_action_mask", "target_states", "target_state_mask")


def _check_same(samples: Sequence[dict], field: str) -> None:
  shapes = {np.shape(s[field]) for s in samples}
  if len(shapes) > 1:
    seen = {np.shape(s[field]): s["episode_id"] for s in samples}
    raise ValueError(f"batch: {field}: expected one shape per batch, got "
                     + ", ".join(f"{shape} (episode {e!r})" for shape, e in seen.items()))


def _stack_same(samples: Sequence[dict], field: str) -> np.ndarray:
  _check_same(samples, field)
  return np.stack([s[field] for s in samples])


def collate(samples: Sequence[dict], config: PipelineConfig, encode=None) -> dict[str, np.ndarray]:
  """Stacks samples into the fixed-shape batch of the module docstring; `encode` is the jitted codec."""
  sizes = {s["size"] for s in samples}
  if len(sizes) > 1:
    raise ValueError(f"batch: size: expected one video size per batch (set PipelineConfig.resolution), got "
                     f"{sorted(sizes)} (episodes {sorted({s['episode_id'] for s in samples})})")
  (width, height), = sizes
  tracks, visible = _stack_same(samples, "tracks"), _stack_same(samples, "visible")
  if (tracks.shape[1] - 1) % config.temporal_stride:
    raise ValueError(f"batch: tracks: expected T = 1 + {config.temporal_stride} (K - 1) frames, got T = "
                     f"{tracks.shape[1]} (episodes {sorted({s['episode_id'] for s in samples})})")
  with on_host():
    tracks_norm, latent_tracks, latent_visible = jax.device_get(
        _condition(tracks, visible, width=width, height=height, stride=config.temporal_stride))
  batch = dict(tracks=tracks, tracks_norm=tracks_norm, visible=visible, latent_tracks=latent_tracks,
               latent_visible=latent_visible, category=_stack_same(samples, "category"))
  for field, dtype in (("mode", np.int32), ("num_tracks", np.int32), ("dataset", np.int32),
                       ("window_index", np.int32), ("record", np.int64), ("epoch", np.int64)):
    batch[field] = np.asarray([s[field] for s in samples], dtype)
  for field in ("caption", "episode_id", "camera"):
    batch[field] = np.asarray([s[field] for s in samples], str)
  if "video" in samples[0] and not config.stack_video:
    _check_same(samples, "video")
    batch["video"] = Rows([s["video"] for s in samples])
  elif "video" in samples[0]:
    video = _stack_same(samples, "video")
    if config.codec is not None:
      batch["latents"] = np.asarray(jax.device_get(encode(video.astype(np.float32) / 127.5 - 1.0)), np.float32)
    if config.include_video:
      batch["video"] = video
  if "latents" in samples[0]:
    batch["latents"] = _stack_same(samples, "latents")
  for field in ("actions",) + TARGET_FIELDS:
    if field in samples[0]:
      batch[field] = _stack_same(samples, field)
  return batch


# ------------------------------------------------------------------------------------------ the dataset


def _stream_seed(seed: int, dataset: int) -> int:
  """The shuffle seed of one dataset: independent streams per dataset from one config seed."""
  return int(np.random.SeedSequence([seed, dataset]).generate_state(1)[0])


def _with_epoch(per_epoch: int, index: int, item):
  return item + (index // per_epoch,)


def build(specs: Sequence[DatasetSpec], config: PipelineConfig) -> grain.IterDataset:
  """The batched grain dataset over the weighted mixture of `specs`; `iter()` gives a grain iterator
  with `get_state()` / `set_state()`."""
  shard_index, shard_count = check_config(config)
  if isinstance(specs, DatasetSpec) or not specs:
    raise ValueError(f"specs: expected a non-empty sequence of DatasetSpec, got {specs!r}")
  parts, weights, names = [], [], []
  for dataset, spec in enumerate(specs):
    if not isinstance(spec, DatasetSpec):
      raise ValueError(f"specs[{dataset}]: expected a DatasetSpec, got {type(spec).__name__}")
    if not is_real(spec.weight) or not (
        math.isfinite(spec.weight) and spec.weight > 0):
      raise ValueError(f"specs[{dataset}].weight: expected a finite number > 0, got {spec.weight!r}")
    names.append(spec.name if spec.name is not None else layout.read_manifest(spec.root).name)
    items = [(dataset, line, record) for line, record in load_records(spec)]
    source = grain.MapDataset.source(items).slice(slice(shard_index, None, shard_count))
    if len(source) == 0:
      raise ValueError(f"{spec.root}: windows: expected at least one window for shard {shard_index} of "
                       f"{shard_count} (split {spec.split!r}, cameras {spec.cameras}), got {len(items)} in all")
    per_epoch = len(source)
    if config.shuffle:
      source = source.shuffle(seed=_stream_seed(config.seed, dataset))
    parts.append(source.repeat(config.num_epochs).map_with_index(functools.partial(_with_epoch, per_epoch)))
    weights.append(float(spec.weight))
  mixed = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights)
  cache = WindowCache(config.cache_bytes) if config.cache_bytes else None
  mixed = mixed.map(lambda item: load_sample(specs[item[0]], names[item[0]], item[0], item[1], item[2], item[3],
                                             config, cache))
  encode = None if config.codec is None else jax.jit(config.codec.encode)
  read = grain.ReadOptions(num_threads=config.num_threads, prefetch_buffer_size=config.prefetch)
  batched = mixed.to_iter_dataset(read).batch(config.batch_size, drop_remainder=config.drop_remainder,
                                              batch_fn=functools.partial(collate, config=config, encode=encode))
  if not config.batch_prefetch:
    return batched
  # Collated on a background thread; grain records the reader's state with every buffered batch, so
  # get_state() is that of the last batch handed out (a resume neither skips nor repeats one).
  return grain.experimental.ThreadPrefetchIterDataset(batched, prefetch_buffer_size=config.batch_prefetch)


def make_iterator(specs: Sequence[DatasetSpec], config: PipelineConfig, state: dict | None = None):
  """`iter(build(specs, config))`, resumed from a saved `get_state()` when `state` is given."""
  iterator = iter(build(specs, config))
  if state is not None:
    iterator.set_state(state)
  return iterator
