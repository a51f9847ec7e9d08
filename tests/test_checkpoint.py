"""hydra0_jax/checkpoint.py: a real train state (tiny DiT + LoRA, adamw state, EMA, typed key, grain
iterator state) round-trips through Orbax, restores into other shardings over the 8 fake CPU devices,
keeps the last N steps on the interval, survives a process killed during an async save, and the frozen
base, its fingerprint and the resume order behave as documented. References: the saved arrays
themselves, numpy float64 sums, and a fresh grain iterator."""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys

import grain
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec as P, SingleDeviceSharding

from hydra0_jax import checkpoint
from hydra0_jax import frozen as frozen_lib
from hydra0_jax import files
from hydra0_jax import resume
from hydra0_jax.models import configs, dit, lora

_DATA = grain.MapDataset.range(40).shuffle(seed=3).to_iter_dataset()


@pytest.fixture(scope="module")
def run():
  """(train state, frozen base, grain iterator advanced 5 steps): the shape of the train loop's state."""
  model = dit.DiT(configs.CONFIGS["tiny"], rngs=nnx.Rngs(0))
  lora.apply_lora(model, rank=4, rngs=nnx.Rngs(1))
  opt, opt_state = lora.make_optimizer(model, optax.adamw(1e-2))
  params = nnx.state(model)
  trainable, frozen = opt.split(params)
  leaves, treedef = jax.tree.flatten(trainable)
  keys = jax.random.split(jax.random.key(2), len(leaves))
  grads = jax.tree.unflatten(treedef, [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])
  params, opt_state = opt.update(grads, opt_state, params)  # non-zero LoRA B, adam moments, count 1
  trainable = opt.split(params)[0]
  iterator = iter(_DATA)
  for _ in range(5):
    next(iterator)
  state = {"step": jnp.asarray(7, jnp.int32), "params": trainable, "opt_state": opt_state,
           "ema": jax.tree.map(lambda x: 0.5 * x, trainable), "rng": jax.random.key(11)}
  return state, frozen, iterator


def _flat(tree):
  return [(jax.tree_util.keystr(p), x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _assert_same(restored, original):
  assert jax.tree.structure(restored) == jax.tree.structure(original)
  for (path, got), (_, want) in zip(_flat(restored), _flat(original)):
    assert got.dtype == want.dtype, path
    if jax.dtypes.issubdtype(want.dtype, jax.dtypes.prng_key):
      assert jax.random.key_impl(got) == jax.random.key_impl(want), path
      got, want = jax.random.key_data(got), jax.random.key_data(want)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want), err_msg=path)


def _fsdp(mesh, shape):
  """fsdp on the first axis the 8 devices divide, else replicated."""
  spec = [None] * len(shape)
  for axis, size in enumerate(shape):
    if size % mesh.size == 0:
      spec[axis] = "fsdp"
      break
  return NamedSharding(mesh, P(*spec))


def _abstract(tree, sharding_of):
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding_of(x.shape)),
                      jax.eval_shape(lambda: tree))


def test_round_trip_of_a_train_state(run, tmp_path):
  state, _, iterator = run
  metadata = {"config": "tiny", "mesh": {"fsdp": 1}, "versions": {"jax": jax.__version__}}
  with checkpoint.Checkpointer(tmp_path / "ck") as ckpt:
    assert ckpt.save(7, state, data_state=iterator.get_state(), metadata=metadata)
    ckpt.wait()
    assert ckpt.all_steps() == [7] and ckpt.latest_step() == 7
    restored = ckpt.restore(jax.eval_shape(lambda: state))
  assert restored.step == 7 and restored.metadata == metadata
  assert restored.state["ema"] is not None and isinstance(restored.state["params"], nnx.State)
  _assert_same(restored.state, state)
  # nnx Variables come back with their logical-axis metadata (from the template).
  b = restored.state["params"]["blocks"]["self_attn"]["q"]["lora"]["b"]
  assert isinstance(b, nnx.LoRAParam) and b.get_metadata()["out_sharding"] == ("layers", None, "heads")
  # The data state resumes the iterator where it stood.
  resumed = iter(_DATA)
  resumed.set_state(restored.data_state)
  assert [next(resumed) for _ in range(6)] == [next(iterator) for _ in range(6)]


def test_none_leaves_and_missing_optional_items(tmp_path):
  state = {"x": jnp.arange(3.0), "ema": None}
  with checkpoint.Checkpointer(tmp_path, async_save=False) as ckpt:
    ckpt.save(0, state)
    restored = ckpt.restore({"x": jax.ShapeDtypeStruct((3,), jnp.float32), "ema": None})
  assert restored.state["ema"] is None and restored.data_state is None and restored.metadata is None
  np.testing.assert_array_equal(restored.state["x"], np.arange(3.0))


def test_restore_into_other_shardings(run, tmp_path):
  state, _, _ = run
  mesh = jax.make_mesh((8,), ("fsdp",))
  state = {**state, "keys": jax.random.split(jax.random.key(5), 8)}  # a key array to shard too
  sharded = _abstract(state, lambda shape: _fsdp(mesh, shape))
  one_device = _abstract(state, lambda shape: SingleDeviceSharding(jax.devices()[0]))
  with checkpoint.Checkpointer(tmp_path / "ck") as ckpt:
    ckpt.save(1, state)  # from one device ...
    ckpt.wait()
    wide = ckpt.restore(sharded).state  # ... onto 8
    ckpt.save(2, wide)  # and back
    ckpt.wait()
    narrow = ckpt.restore(one_device, step=2).state
  _assert_same(wide, state)
  _assert_same(narrow, state)
  split = 0
  for (path, got), (_, want) in zip(_flat(wide), _flat(sharded)):
    assert got.sharding == want.sharding, path
    split += got.sharding.spec != P()
  assert split >= 10  # most kernels and adam moments really are split over the devices
  assert all(x.sharding.device_set == {jax.devices()[0]} for _, x in _flat(narrow))


def test_keep_and_interval(tmp_path):
  small = lambda s: {"x": jnp.full((2,), float(s))}  # noqa: E731
  with checkpoint.Checkpointer(tmp_path, keep=2, interval=3, async_save=False) as ckpt:
    written = [s for s in range(1, 11) if ckpt.save(s, small(s))]
    assert written == [s for s in range(1, 11) if s % 3 == 0]  # not the first step unless on it
    assert ckpt.all_steps() == written[-2:]
    assert ckpt.save(10, small(10), force=True)  # off the interval: forced
    assert ckpt.all_steps() == [written[-1], 10]
    assert not ckpt.save(9, small(9))  # not above the latest step: skipped
    with pytest.raises(ValueError, match=r"step: expected a step not saved yet .*got 10"):
      ckpt.save(10, small(10), force=True)
    np.testing.assert_array_equal(ckpt.restore(small(0)).state["x"], [10.0, 10.0])
  assert sorted(os.listdir(tmp_path)) == sorted(str(s) for s in [written[-1], 10])


@pytest.mark.parametrize("async_save", [True, False])
def test_async_save_is_durable_after_wait(tmp_path, async_save):
  want = np.random.default_rng(0).standard_normal((1 << 21,), np.float32)
  big = {"x": jnp.asarray(want)}
  ckpt = checkpoint.Checkpointer(tmp_path, async_save=async_save)
  assert ckpt.save(3, big)
  big["x"].delete()  # as a donating train step would: save() has copied the arrays off the device
  if not async_save:  # a synchronous save is committed when save returns
    assert checkpoint.Checkpointer(tmp_path, read_only=True).all_steps() == [3]
  ckpt.wait()
  assert os.listdir(tmp_path) == ["3"]  # committed: renamed into place, no temporary left
  assert checkpoint.Checkpointer(tmp_path, read_only=True).all_steps() == [3]
  abstract = {"x": jax.ShapeDtypeStruct(want.shape, want.dtype)}
  np.testing.assert_array_equal(ckpt.restore(abstract).state["x"], want)
  ckpt.close()


def test_errors_name_the_directory_step_and_leaf(tmp_path):
  missing = tmp_path / "nowhere"
  with pytest.raises(ValueError, match=f"{re.escape(str(missing))}: checkpoint: .*no such directory"):
    checkpoint.Checkpointer(missing, read_only=True).restore({"x": jnp.zeros(2)})
  assert not missing.exists()  # read-only creates nothing
  empty = re.escape(str(tmp_path / "empty"))
  with pytest.raises(ValueError, match=f"{empty}: checkpoint: .*empty directory"):
    checkpoint.Checkpointer(tmp_path / "empty").restore({"x": jnp.zeros(2)})
  state = {"a": {"b": jnp.arange(4.0)}, "c": jnp.asarray(1, jnp.int32)}
  ckpt = checkpoint.Checkpointer(tmp_path / "ck", async_save=False)
  ckpt.save(1, state)
  ckpt.save(2, state)
  with pytest.raises(ValueError, match=r"ck: step: expected one of the saved steps \[1, 2\], got 5"):
    ckpt.restore(state, step=5)
  sds = jax.ShapeDtypeStruct
  bad = {
      "'a/extra'": {"a": {"b": sds((4,), jnp.float32), "extra": sds((1,), jnp.float32)}, "c": state["c"]},
      "'c'.*lacks it": {"a": {"b": sds((4,), jnp.float32)}},
      r"'a/b'.*shape \(5,\).*shape \(4,\)": {"a": {"b": sds((5,), jnp.float32)}, "c": state["c"]},
      r"'a/b'.*float16.*float32": {"a": {"b": sds((4,), jnp.float16)}, "c": state["c"]},
  }
  for message, abstract in bad.items():
    with pytest.raises(ValueError, match=f"ck{os.sep}2: leaf {message}"):
      ckpt.restore(abstract)
  for kwargs, message in [({"data_state": {"f": object()}}, "data_state: value: expected JSON"),
                          ({"metadata": ["x"]}, "metadata: type: expected a JSON object")]:
    with pytest.raises(ValueError, match=message):
      ckpt.save(3, state, **kwargs)
  for step in (-1, 1.5, True):
    with pytest.raises(ValueError, match="step: "):
      ckpt.save(step, state)
  with pytest.raises(ValueError, match="state: leaves: expected a pytree with at least one array"):
    ckpt.save(3, {"ema": None})
  with pytest.raises(ValueError, match="save: expected a writable Checkpointer"):
    checkpoint.Checkpointer(tmp_path / "ck", read_only=True).save(3, state)
  for kwargs in ({"keep": 0}, {"interval": 0}, {"interval": None}):
    with pytest.raises(ValueError, match=f"Checkpointer: {next(iter(kwargs))}: expected a positive"):
      checkpoint.Checkpointer(tmp_path / "other", **kwargs)


def _stats64(x):
  """numpy float64 reference of the fingerprint's sums."""
  x = np.atleast_1d(np.asarray(x, np.float64))
  w = np.arange(x.shape[-1]) % 7 - 3
  return [np.abs(x).sum(), x.sum(), (x * x).sum(), (x * w).sum()]


def test_frozen_base_and_fingerprint(run, tmp_path):
  _, frozen, _ = run
  target = checkpoint.frozen_dir(tmp_path)
  os.makedirs(tmp_path / ".frozen.partial")  # left by a killed save_frozen: replaced
  fp = frozen_lib.save_frozen(target, frozen)
  assert sorted(os.listdir(tmp_path)) == ["frozen"]  # no stale .frozen.partial left
  assert sorted(os.listdir(target)) == ["fingerprint.json", "params"]
  ref = {"/".join(map(str, path)): v.get_value() for path, v in nnx.to_flat_state(frozen)}
  assert {e["path"]: (tuple(e["shape"]), e["dtype"]) for e in fp["leaves"]} == {
      p: (x.shape, str(x.dtype)) for p, x in ref.items()}
  assert set(fp["checksums"]) == set(ref)  # every leaf summed
  for path, sums in fp["checksums"].items():
    np.testing.assert_allclose(sums, _stats64(ref[path]), rtol=1e-5, atol=1e-4)
  # A fingerprint of the earlier form (the 4 largest leaves) is checked on those; a checksum the other side
  # lacks is an error, not a pass.
  old = frozen_lib.fingerprint(frozen, checked_leaves=4)
  assert len(old["checksums"]) == 4
  frozen_lib.check_fingerprint(old, fp, "here")
  with pytest.raises(ValueError, match=r"here: leaf '.*' checksum: expected a checksum of it \(expected has one\), "
                                       r"got none in the fingerprint"):
    frozen_lib.check_fingerprint(fp, old, "here")

  mesh = jax.make_mesh((8,), ("fsdp",))
  restored = frozen_lib.restore_frozen(target, _abstract(frozen, lambda s: _fsdp(mesh, s)), expect=fp)
  _assert_same(restored, frozen)
  assert isinstance(restored, nnx.State)

  # Saving the same base again keeps the copy; another base is refused.
  stamp = os.stat(os.path.join(target, "fingerprint.json")).st_mtime_ns
  assert frozen_lib.save_frozen(target, frozen) == fp
  assert os.stat(os.path.join(target, "fingerprint.json")).st_mtime_ns == stamp
  other = jax.tree.map(lambda x: x + 0.01 if jnp.issubdtype(x.dtype, jnp.floating) else x, frozen)
  with pytest.raises(ValueError, match=f"{re.escape(target)}: leaf .* checksum: .*different weights"):
    frozen_lib.save_frozen(target, other)
  with pytest.raises(ValueError, match=f"{re.escape(target)}: leaf .* checksum: .*resumed run's backbone"):
    frozen_lib.restore_frozen(target, jax.eval_shape(lambda: frozen), expect=frozen_lib.fingerprint(other))
  # One small leaf changed (the smallest float leaf, not one of the 4 largest the fingerprint used to sum).
  floats = [p for p, x in ref.items() if np.issubdtype(x.dtype, np.floating)]
  smallest = min(floats, key=lambda p: ref[p].size)
  nudged = nnx.from_flat_state({path: (v.replace(v.get_value() + 0.01) if "/".join(map(str, path)) == smallest else v)
                                for path, v in nnx.to_flat_state(frozen)})
  with pytest.raises(ValueError, match=f"{re.escape(target)}: leaf '{re.escape(smallest)}' checksum: .*different"):
    frozen_lib.save_frozen(target, nudged)
  # Another architecture: the first differing leaf, both shapes.
  wider = dit.abstract_params(dataclasses.replace(configs.CONFIGS["tiny"], ffn_dim=40))
  with pytest.raises(ValueError, match=rf"{re.escape(target)}: leaf 'blocks/ffn/fc1/\w+': .*40.*32"):
    frozen_lib.restore_frozen(target, nnx.filter_state(wider, nnx.Param))
  # Weights that do not match their own fingerprint (corrupt files) are refused after the read.
  tampered = str(tmp_path / "tampered")
  shutil.copytree(target, tampered)
  record = files.read_json(os.path.join(tampered, "fingerprint.json"))
  first = next(p for p, sums in record["checksums"].items() if sums[0] > 0)  # not an all-zero leaf
  record["checksums"][first][1] += 0.5 * record["checksums"][first][0]
  files.write_json(os.path.join(tampered, "fingerprint.json"), record)
  with pytest.raises(ValueError, match=f"{re.escape(tampered)}: leaf '{first}' checksum: .*fingerprint.json"):
    frozen_lib.restore_frozen(tampered, jax.eval_shape(lambda: frozen))
  with pytest.raises(ValueError, match="fingerprint.json: expected a frozen checkpoint"):
    frozen_lib.restore_frozen(tmp_path, jax.eval_shape(lambda: frozen))
  with pytest.raises(ValueError, match="fingerprint.json: expected a frozen checkpoint"):
    frozen_lib.save_frozen(tmp_path, frozen)  # an existing directory that is not a frozen copy


def test_resume_plan_order(tmp_path):
  small = {"x": jnp.zeros(2)}
  other = tmp_path / "other"
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(other), async_save=False) as ckpt:
    ckpt.save(4, small)
    ckpt.save(8, small)
  frozen_lib.save_frozen(checkpoint.frozen_dir(other), small)
  diffusers = tmp_path / "wan"
  os.makedirs(diffusers)
  (diffusers / "config.json").write_text("{}")
  work = tmp_path / "run"
  os.makedirs(os.path.join(checkpoint.checkpoint_dir(work), "3.orbax-checkpoint-tmp"))  # uncommitted

  other_ck = checkpoint.checkpoint_dir(other)
  plan = resume.resume_plan(work)
  assert plan == ("scratch", None, None) and plan.format is None and plan.frozen is None
  plan = resume.resume_plan(work, pretrained=diffusers)
  assert plan == ("pretrained", str(diffusers), None) and plan.format == "diffusers"
  for given in (checkpoint.frozen_dir(other), other):  # a frozen/ dir, or the workdir holding it
    plan = resume.resume_plan(work, pretrained=given)
    assert plan == ("pretrained", checkpoint.frozen_dir(other), None) and plan.format == "frozen"
  for given, step in ((other_ck, 8), (other, 8), (os.path.join(other_ck, "4"), 4)):
    plan = resume.resume_plan(work, resume=given, pretrained=diffusers)  # (b) before (c)
    assert plan == ("resume", other_ck, step) and plan.format == "orbax"
    assert plan.frozen == checkpoint.frozen_dir(other)
    # (b') a new stage from that run's parameters: after resume, before pretrained
    plan = resume.resume_plan(work, init_from=given, pretrained=diffusers)
    assert plan == ("init", other_ck, step) and plan.format == "orbax" and plan.frozen == checkpoint.frozen_dir(other)
    assert resume.resume_plan(work, resume=given, init_from=given).source == "resume"
  with pytest.raises(ValueError, match=r"init_from.*a checkpoint directory with a committed step"):
    resume.resume_plan(work, init_from=diffusers)
  with checkpoint.Checkpointer(checkpoint.checkpoint_dir(work), async_save=False) as ckpt:
    ckpt.save(2, small)
  plan = resume.resume_plan(work, resume=other_ck, pretrained=diffusers)  # (a) before all
  assert plan == ("workdir", checkpoint.checkpoint_dir(work), 2) and plan.frozen is None

  steps = r"step: expected one of the committed steps \[4, 8\], got 5"
  with pytest.raises(ValueError, match=f"{re.escape(other_ck)}: {steps}"):
    resume.resume_plan(tmp_path / "new", resume=os.path.join(other_ck, "5"))
  with pytest.raises(ValueError, match=f"resume: {re.escape(str(diffusers))}: expected a checkpoint dir"):
    resume.resume_plan(tmp_path / "new", resume=diffusers)
  nope = re.escape(str(tmp_path / "nope"))
  with pytest.raises(ValueError, match=f"pretrained: {nope}: expected .*no such path"):
    resume.resume_plan(tmp_path / "new", pretrained=tmp_path / "nope")


_KILLED_SAVE = r"""
import os, signal, sys
import jax.numpy as jnp, numpy as np
from hydra0_jax import checkpoint
from hydra0_jax import files
directory, size = sys.argv[1], int(sys.argv[2])
ckpt = checkpoint.Checkpointer(directory, async_save=True)
ckpt.save(1, {"w": jnp.full((4,), 1.0), "big": jnp.zeros((size,), jnp.float32)}, data_state={"at": 1})
ckpt.wait()
big = jnp.asarray(np.random.default_rng(0).standard_normal(size, dtype=np.float32))
ckpt.save(2, {"w": jnp.full((4,), 2.0), "big": big}, data_state={"at": 2})
os.kill(os.getpid(), signal.SIGKILL)  # mid-write: the async save of step 2 is still running
"""


def test_a_killed_async_save_leaves_the_previous_step(tmp_path):
  size = 1 << 24  # 64 MiB: the write takes a while after save() returns
  env = {**os.environ, "JAX_PLATFORMS": "cpu"}
  child = subprocess.run([sys.executable, "-c", _KILLED_SAVE, str(tmp_path), str(size)], env=env,
                         capture_output=True, text=True, timeout=120)
  assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
  reader = checkpoint.Checkpointer(tmp_path, read_only=True)
  latest = reader.latest_step()
  assert latest in (1, 2)  # 2 only if the kill came after the commit
  abstract = {"w": jax.ShapeDtypeStruct((4,), jnp.float32), "big": jax.ShapeDtypeStruct((size,), jnp.float32)}
  restored = reader.restore(abstract)
  assert restored.step == latest and restored.data_state == {"at": latest}
  np.testing.assert_array_equal(restored.state["w"], np.full(4, float(latest)))
  if latest == 2:
    want = np.random.default_rng(0).standard_normal(size, dtype=np.float32)
    np.testing.assert_array_equal(restored.state["big"], want)
  # A writer opening the directory clears the leftover temporary and carries on.
  with checkpoint.Checkpointer(tmp_path) as writer:
    assert writer.save(3, {"w": jnp.full((4,), 3.0), "big": jnp.ones((size,), jnp.float32)})
    writer.wait()
    assert writer.all_steps() == sorted({1, latest, 3})
  assert sorted(os.listdir(tmp_path)) == sorted(str(s) for s in {1, latest, 3})


def test_a_read_only_reader_prints_no_orbax_notes(tmp_path, caplog):
  """Restoring for sampling opens a read-only manager; Orbax's notes that it is read-only are dropped
  (they printed three warnings on every `generate`), other absl warnings still pass."""
  import logging  # noqa: PLC0415

  with checkpoint.Checkpointer(tmp_path, async_save=False) as writer:
    writer.save(1, {"x": jnp.ones(2)}, force=True)
  with caplog.at_level(logging.INFO, logger="absl"):
    with checkpoint.Checkpointer(tmp_path, read_only=True) as reader:
      assert reader.all_steps() == [1]
    logging.getLogger("absl").warning("another note")
  warned = [r.getMessage() for r in caplog.records if r.name == "absl" and r.levelno >= logging.WARNING]
  assert warned == ["another note"], warned
