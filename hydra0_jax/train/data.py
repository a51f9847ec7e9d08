"""The training data: the corpus on disk (generated if missing), its window index, and device batches.

Paper §3 (the corpora and their windows) through the layout and pipeline of `hydra0_jax.data`:
`ensure_corpus` generates the built-in MuJoCo corpus at the first root when it has no manifest
(`data.generate_preset`, process 0 only, then every process waits for it) and builds the window index
of every root when missing or built with other settings; `train_iterator` is the weighted mixture of the
training splits; `model_inputs` turns a host batch into the arrays the jitted step takes (the text
encoded on the host, strings kept aside for logs and error reports).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax
import numpy as np

from hydra0_jax.data import layout, pipeline, windows
from hydra0_jax.files import read_json

# Arrays of a pipeline batch that the step consumes (the rest is host-side bookkeeping).
DEVICE_FIELDS = ("video", "latents", "latent_tracks", "latent_visible", "actions", "mode", "dataset", "category",
                 "target_actions", "target_action_mask", "target_states", "target_state_mask")
HOST_FIELDS = ("episode_id", "camera", "caption", "window_index", "record", "epoch")


def _index_settings(d) -> dict:
  return dict(window=int(d.window), fps=float(d.fps), filters=tuple(d.filters), floor_px=float(d.floor_px),
              static_tracks=str(d.static_tracks))


def _index_matches(root: str, settings: dict) -> bool:
  meta_path = os.path.join(root, windows.INDEX + ".meta.json")
  if not os.path.exists(os.path.join(root, windows.INDEX + ".jsonl")) or not os.path.exists(meta_path):
    return False
  meta = read_json(meta_path)
  return (meta.get("window") == settings["window"] and float(meta.get("fps", -1)) == settings["fps"]
          and meta.get("size") is None and tuple(meta.get("filters", ())) == settings["filters"]
          and float(meta.get("floor_px", -1)) == settings["floor_px"]
          and meta.get("static_tracks", "all") == settings["static_tracks"])


def ensure_corpus(c, *, log=print) -> None:
  """Generates (or completes) the built-in corpus at `data.roots[0]` when `data.generate_preset` is set,
  and (re)builds the window index of every root whose index is missing or was cut differently."""
  d = c.data
  roots = list(d.roots)
  if not roots:
    raise ValueError("data.roots: expected at least one dataset root, got ()")
  if len(tuple(d.weights)) != len(roots):
    raise ValueError(f"data.weights: expected one weight per root ({len(roots)}), got {tuple(d.weights)}")
  if jax.process_index() == 0:
    written = []
    if d.generate_preset:
      have = len(layout.list_episodes(roots[0])) if os.path.isdir(roots[0]) else 0
      if have < int(d.generate_episodes):
        from hydra0_jax.data.synth import generate  # noqa: PLC0415

        log(f"generating the built-in '{d.generate_preset}' corpus at {roots[0]}: {d.generate_episodes} "
            f"episodes ({have} there)")
        written = generate.generate(roots[0], d.generate_preset, int(d.generate_episodes), seed=int(c.seed),
                                    workers=int(d.generate_workers), wrist=bool(d.generate_wrist),
                                    progress=bool(c.train.progress))
    for i, root in enumerate(roots):
      if not os.path.exists(os.path.join(root, "manifest.json")):
        raise ValueError(f"data.roots[{i}]: {root}: expected a dataset directory with manifest.json, found "
                         f"none (set data.generate_preset to generate the built-in corpus)")
      settings = _index_settings(d)
      if (i == 0 and written) or not _index_matches(root, settings):
        log(f"building the window index of {root} ({d.window}-frame windows at {d.fps} fps)")
        records = windows.build_index(root, **settings)
        log(f"  {sum(r['keep'] for r in records)} of {len(records)} windows pass the filters {settings['filters']}")
  _barrier("ensure_corpus")


def _barrier(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # noqa: PLC0415

    multihost_utils.sync_global_devices(name)


def specs(c, split: str | None) -> list[pipeline.DatasetSpec]:
  cameras = tuple(c.data.cameras) or None
  return [pipeline.DatasetSpec(root=r, weight=float(w), split=split, cameras=cameras)
          for r, w in zip(c.data.roots, c.data.weights)]


def model_inputs(batch: Mapping[str, np.ndarray], text_encoder) -> tuple[dict, dict]:
  """(device arrays of the step, host info) from a pipeline batch; the caption becomes `context`."""
  arrays = {k: batch[k] if isinstance(batch[k], pipeline.Rows) else np.asarray(batch[k])
            for k in DEVICE_FIELDS if k in batch}
  arrays["context"] = text_encoder.encode([str(s) for s in batch["caption"]])
  info = {k: np.asarray(batch[k]) for k in HOST_FIELDS if k in batch}
  return arrays, info


def local_batch_size(global_batch: int) -> int:
  count = jax.process_count()
  if global_batch % count:
    raise ValueError(f"data.batch_size: expected a multiple of the process count {count}, got {global_batch}")
  return global_batch // count


class _Raised:
  """An exception of the prefetch thread, re-raised by the consumer (the pipeline's file / field errors)."""

  def __init__(self, error: BaseException):
    self.error = error


class DevicePrefetch:
  """The next `size` steps' inputs already on the device: a background thread takes each collated batch from
  `iterator`, turns it into device arrays with `to_device(batch)` (the captions through the text encoder,
  the transfer onto the mesh) and queues them, so the transfer of batch n+1 runs while the step of batch n
  does. The training loop otherwise does both on its own thread between two steps, and the card waits: a
  `small_flow` batch is 230 MB of uint8 video (docs/perf.md, 2026-12-25).

  `get_state()` is the pipeline's state after the last batch handed out (recorded by the thread with each
  batch), so a checkpoint neither skips nor repeats a batch that was prefetched but not trained on.
  """

  def __init__(self, iterator, to_device, size: int = 2):
    if size < 1:
      raise ValueError(f"data.device_prefetch: expected an integer >= 1 (0 turns it off), got {size}")
    import queue  # noqa: PLC0415
    import threading  # noqa: PLC0415

    self._iterator, self._to_device = iterator, to_device
    self._queue = queue.Queue(maxsize=size)
    self._full = queue.Full
    self._stop = threading.Event()
    self._state = iterator.get_state()
    self._thread = threading.Thread(target=self._run, name="device-prefetch", daemon=True)
    self._thread.start()

  def _put(self, item) -> bool:
    while not self._stop.is_set():
      try:
        self._queue.put(item, timeout=0.1)
        return True
      except self._full:
        continue
    return False

  def _run(self) -> None:
    try:
      while not self._stop.is_set():
        batch = next(self._iterator)
        state = self._iterator.get_state()
        if not self._put((self._to_device(batch), state)):
          return
    except BaseException as err:  # noqa: BLE001 - StopIteration and the pipeline's errors reach the consumer
      self._put(_Raised(err))

  def __iter__(self):
    return self

  def __next__(self):
    item = self._queue.get()
    if isinstance(item, _Raised):
      self._queue.put(item)  # every later call raises it too
      raise item.error
    out, self._state = item
    return out

  def get_state(self):
    return self._state

  def close(self) -> None:
    self._stop.set()
    while not self._queue.empty():
      self._queue.get_nowait()
    self._thread.join(timeout=10)


class _Inline:
  """`data.device_prefetch = 0`: each step's inputs are made on the loop's thread when it asks for them."""

  def __init__(self, iterator, to_device):
    self._iterator, self._to_device = iterator, to_device

  def __next__(self):
    return self._to_device(next(self._iterator))

  def get_state(self):
    return self._iterator.get_state()

  def close(self) -> None:
    """Nothing runs in the background."""


def step_inputs(iterator, to_device, prefetch: int):
  """The training loop's inputs: `next()` gives `to_device(batch)`, `get_state()` the pipeline state after the
  last one handed out, `close()` stops any background work; `prefetch` > 0 batches ahead on a thread
  (`DevicePrefetch`), 0 on the caller's thread."""
  return DevicePrefetch(iterator, to_device, prefetch) if prefetch else _Inline(iterator, to_device)
