"""The training loop's device prefetch (train/data.py DevicePrefetch): order, resumable state, errors."""

from __future__ import annotations

import threading
import time

import pytest

from hydra0_jax.train.data import DevicePrefetch


class Counting:
  """A pipeline stand-in: yields 0, 1, ...; its state is the number of items handed out; fails at `fail_at`."""

  def __init__(self, start=0, stop=None, fail_at=None):
    self.position, self.stop, self.fail_at = start, stop, fail_at
    self.thread_names = set()

  def __next__(self):
    self.thread_names.add(threading.current_thread().name)
    if self.fail_at is not None and self.position == self.fail_at:
      raise ValueError(f"episode {self.position}: video: expected 81 frames, got 80")
    if self.stop is not None and self.position == self.stop:
      raise StopIteration
    self.position += 1
    return self.position - 1

  def get_state(self):
    return {"position": self.position}


def test_batches_come_in_order_and_the_state_is_that_of_the_last_one_handed_out():
  source = Counting()
  prefetch = DevicePrefetch(source, lambda b: ("on device", b), size=2)
  try:
    assert prefetch.get_state() == {"position": 0}
    got = [next(prefetch) for _ in range(5)]
    assert got == [("on device", i) for i in range(5)]
    time.sleep(0.2)  # the thread runs ahead by up to size + 1 batches
    assert source.position > 5
    # a checkpoint now records 5 consumed batches, not the prefetched ones: a resume starts at batch 5
    assert prefetch.get_state() == {"position": 5}
    assert "device-prefetch" in source.thread_names and threading.current_thread().name not in source.thread_names
  finally:
    prefetch.close()
  assert not prefetch._thread.is_alive()  # noqa: SLF001


def test_a_pipeline_error_reaches_the_loop_after_the_batches_before_it():
  prefetch = DevicePrefetch(Counting(fail_at=3), lambda b: b, size=2)
  try:
    assert [next(prefetch) for _ in range(3)] == [0, 1, 2]
    for _ in range(2):  # raised again on every later call
      with pytest.raises(ValueError, match="episode 3: video: expected 81 frames, got 80"):
        next(prefetch)
    assert prefetch.get_state() == {"position": 3}
  finally:
    prefetch.close()


def test_a_finite_pipeline_ends_with_stop_iteration_and_size_is_checked():
  prefetch = DevicePrefetch(Counting(stop=2), lambda b: b, size=1)
  try:
    assert list(prefetch) == [0, 1]
  finally:
    prefetch.close()
  with pytest.raises(ValueError, match="data.device_prefetch"):
    DevicePrefetch(Counting(), lambda b: b, size=0)


def test_without_prefetch_the_inputs_are_made_on_the_callers_thread_with_the_same_state():
  from hydra0_jax.train.data import step_inputs

  source = Counting()
  inline = step_inputs(source, lambda b: ("on device", b), 0)
  assert [next(inline) for _ in range(3)] == [("on device", i) for i in range(3)]
  assert inline.get_state() == {"position": 3} and source.thread_names == {threading.current_thread().name}
  inline.close()
  threaded = step_inputs(Counting(), lambda b: b, 2)
  assert isinstance(threaded, DevicePrefetch)
  threaded.close()
