"""parallel.py on 8 fake CPU devices: meshes, rules, shardings, a LoRA train step under every preset
against the single-device step, placement by `init_sharded`, and distributed-mode detection.

The reference of every sharded computation is the same function jitted without shardings on one device
(architecture.md §4: the sharded result must equal the unsharded one).
"""

from __future__ import annotations

import os
import pathlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec as P

from hydra0_jax import parallel
from hydra0_jax.diffusion import schedule
from hydra0_jax.models import conditioning, configs, dit, kv_cache, layers, lora
from hydra0_jax.models.configs import DiTConfig

# dim 32 / 4 heads / ffn 64 divide every test mesh, so parameters really get split; 8 tokens per sample
# (2 latent frames of 4x4, patch 1x2x2) divide the context axis of 4.
CONFIG = DiTConfig(in_channels=4, out_channels=4, dim=32, ffn_dim=64, num_heads=4, num_layers=2,
                   text_dim=16, text_len=8, dtype="float32", attention="xla")
MESHES = {"dp": {"data": 8}, "fsdp": {"data": 2, "fsdp": 4}, "fsdp_tp": {"fsdp": 4, "tensor": 2},
          "fsdp_cp": {"fsdp": 2, "context": 4}}
TABLE = pathlib.Path(__file__).with_name("parallel_shardings.txt")
BATCH, LATENT = 8, (2, 4, 4, 4)


def _lora_model_state():
  model = dit.DiT(CONFIG, rngs=nnx.Rngs(params=0))
  lora.apply_lora(model, rank=4)
  return nnx.state(model)


@pytest.fixture(scope="module")
def abstract_state():
  return jax.eval_shape(_lora_model_state)


@pytest.fixture(scope="module")
def state(abstract_state):
  """Random values everywhere (the zero-initialised head and LoRA B would make every gradient 0),
  LoRA scale 1 and merged flag 0."""
  rng = np.random.default_rng(0)

  def fill(path, var):
    name = str(path[-1].key)
    if isinstance(var, lora.LoRAState):
      value = np.full(var.shape, 1.0 if name == "scale" else 0.0, np.float32)
    else:
      value = 0.2 * rng.standard_normal(var.shape).astype(np.float32)
    return var.replace(jnp.asarray(value))

  return jax.tree_util.tree_map_with_path(fill, abstract_state,
                                          is_leaf=lambda x: isinstance(x, nnx.Variable))


def _batch():
  rng = np.random.default_rng(1)
  shape = (BATCH,) + LATENT
  return {"x0": rng.standard_normal(shape).astype(np.float32),
          "eps": rng.standard_normal(shape).astype(np.float32),
          "sigma": rng.uniform(0.05, 0.95, (BATCH,)).astype(np.float32),
          "context": rng.standard_normal((BATCH, CONFIG.text_len, CONFIG.text_dim)).astype(np.float32)}


def _make_step(opt, traces):
  def step(params, opt_state, batch):
    traces.append(1)  # runs once per trace: counts compilations
    trainable, frozen = opt.split(params)

    def loss_fn(trainable):
      x_t = schedule.add_noise(batch["x0"], batch["eps"], batch["sigma"])
      v = dit.apply(CONFIG, opt.merge(trainable, frozen), x_t, schedule.sigma_to_t(batch["sigma"]),
                    batch["context"])
      return schedule.flow_matching_loss(v, batch["x0"], batch["eps"])

    loss, grads = jax.value_and_grad(loss_fn)(trainable)
    params, opt_state = opt.update(grads, opt_state, params)
    # Adam is invariant to a constant gradient scale: the gradient norm catches a wrong reduction.
    return params, opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

  return step


@pytest.fixture(scope="module")
def reference(state):
  """Three single-device steps: [(params, metrics)] after each."""
  opt, opt_state = lora.make_optimizer(state, optax.adamw(1e-3))
  step = jax.jit(_make_step(opt, []))
  params, out, batch = state, [], _batch()
  for _ in range(3):
    params, opt_state, metrics = step(params, opt_state, batch)
    out.append(jax.device_get((params, metrics)))
  return out


# ---------------------------------------------------------------------------------------------------
# Meshes and rules


def test_make_mesh_resolves_and_orders_axes():
  mesh = parallel.make_mesh({"fsdp": -1, "tensor": 2})
  assert mesh.axis_names == parallel.MESH_AXES
  assert dict(mesh.shape) == {"data": 1, "fsdp": 4, "tensor": 2, "context": 1}
  assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)
  assert sorted(d.id for d in mesh.devices.flat) == sorted(d.id for d in jax.devices())
  small = parallel.make_mesh(ml_collections.ConfigDict({"data": 2, "context": 2}))  # the first 4 devices
  assert small.devices.size == 4 and dict(small.shape) == {"data": 2, "fsdp": 1, "tensor": 1, "context": 2}


@pytest.mark.parametrize("shape, match", [
    ({"model": 2}, "unknown"), ({"data": -1, "fsdp": -1}, "at most one"), ({"data": 3}, "dividing"),
    ({"data": 3, "fsdp": -1}, "shape.fsdp"), ({"data": 16}, "dividing the device count 8"),
    ({"tensor": 0}, "shape.tensor"), ({"data": 2.0}, "shape.data"),
])
def test_make_mesh_errors(shape, match):
  with pytest.raises(ValueError, match=match):
    parallel.make_mesh(shape)


def _model_names(abstract_state) -> set:
  adapters = [jax.eval_shape(lambda: nnx.state(cls(CONFIG, spec, rngs=nnx.Rngs(0))))
              for cls, spec in ((conditioning.SideInputAdapter, conditioning.SideInput(channels=4)),
                                (conditioning.ActionAdapter, conditioning.NativeAction()))]
  names = set(parallel.TOKEN_AXES) | {n for axes in kv_cache.CACHE_AXES.values() for n in axes}
  for tree in [abstract_state] + adapters:
    for var in jax.tree.leaves(tree, is_leaf=lambda x: isinstance(x, nnx.Variable)):
      names |= set(var.get_metadata()["out_sharding"])
  return names - {None}


def test_every_model_name_has_a_rule_in_every_preset(abstract_state):
  names = _model_names(abstract_state)
  assert names <= set(parallel.LOGICAL_AXES), names - set(parallel.LOGICAL_AXES)
  for preset, rules in parallel.PRESETS.items():
    assert set(dict(rules)) == set(parallel.LOGICAL_AXES), preset
    for name in names:
      parallel.logical_to_spec((name,), preset)  # no error


def test_logical_to_spec_and_errors():
  assert parallel.logical_to_spec(("layers", "embed", "heads"), "fsdp_tp") == P(None, "fsdp", "tensor")
  assert (parallel.logical_to_spec(("batch", "tokens", None), "fsdp_cp")
          == P(("data", "fsdp"), "context", None))
  with pytest.raises(ValueError, match="'fsdp' is used by both 'batch' and 'embed'"):
    parallel.logical_to_spec(("batch", "embed"), "fsdp")
  with pytest.raises(ValueError, match="'width'"):
    parallel.logical_to_spec(("width",), "dp")
  with pytest.raises(ValueError, match="preset"):
    parallel.resolve_rules("zero3")
  with pytest.raises(ValueError, match="rules.embed"):
    parallel.resolve_rules((("embed", "model"),))
  with pytest.raises(ValueError, match="two rules"):
    parallel.resolve_rules((("embed", "fsdp"), ("embed", None)))


def test_spec_for_shape_replicates_dimensions_that_do_not_divide():
  mesh = parallel.make_mesh(MESHES["fsdp_tp"])
  names = ("layers", "embed", "heads")
  for shape in [(2, 32, 64), (2, 6, 64), (2, 32, 3), (3, 2, 1)]:
    expected = [axis if size % dict(mesh.shape).get(axis, 1) == 0 else None
                for size, axis in zip(shape, (None, "fsdp", "tensor"))]
    assert parallel.spec_for_shape(names, shape, mesh, "fsdp_tp") == P(*expected)
  with pytest.raises(ValueError, match="expected 2 names, one per dimension of shape \\(2, 32\\), got 3"):
    parallel.spec_for_shape(names, (2, 32), mesh, "fsdp_tp")


def test_constrain_is_a_no_op_without_rules_and_constrains_with_them(state):
  x = jnp.ones((8, 8, 32))
  fn = lambda x: parallel.constrain(x, parallel.TOKEN_AXES)  # noqa: E731
  # A fresh function per trace: jit / make_jaxpr cache traces by function, not by the active rules.
  forward = lambda: lambda x: dit.apply(CONFIG, state, x, jnp.zeros(1), jnp.zeros((1, 8, 16)))  # noqa: E731
  latents = jnp.zeros((1,) + LATENT)
  assert "sharding_constraint" not in str(jax.make_jaxpr(fn)(x))
  assert "sharding_constraint" not in str(jax.make_jaxpr(forward())(latents))
  mesh = parallel.make_mesh(MESHES["fsdp_cp"])
  with parallel.use_rules(mesh, "fsdp_cp"):
    out = jax.jit(lambda x: fn(x))(x)
    assert "sharding_constraint" in str(jax.make_jaxpr(forward())(latents))  # the DiT block-scan hooks
  assert out.sharding.is_equivalent_to(NamedSharding(mesh, P(("data", "fsdp"), "context", None)), 3)
  assert parallel._ACTIVE.get() is None


# ---------------------------------------------------------------------------------------------------
# Shardings, train step, placement


def _param_specs(abstract_state, preset) -> dict[str, str]:
  shardings = parallel.shardings_for(abstract_state, parallel.make_mesh(MESHES[preset]), preset)
  # tuple(spec), not str(spec): PartitionSpec's repr differs across jax versions.
  return {".".join(map(str, path)): repr(tuple(var.get_value().spec))
          for path, var in nnx.to_flat_state(shardings)}


def test_param_shardings_match_the_checked_in_table(abstract_state):
  """Regenerate after a deliberate change of the rules: HYDRA0_REGEN_SHARDINGS=1 python -m pytest -q
  tests/test_parallel.py -k table (then review the diff of tests/parallel_shardings.txt)."""
  rows = [f"{preset} {path} {spec}" for preset in parallel.PRESETS
          for path, spec in sorted(_param_specs(abstract_state, preset).items())]
  if os.environ.get("HYDRA0_REGEN_SHARDINGS") == "1":
    header = ["# Parameter shardings of the test model of tests/test_parallel.py (DiT dim 32, 4 heads,",
              "# ffn 64, 2 layers, LoRA rank 4) under each preset on its test mesh: " +
              "; ".join(f"{p} {m}" for p, m in MESHES.items()) + ".",
              "# Regenerate: HYDRA0_REGEN_SHARDINGS=1 python -m pytest -q tests/test_parallel.py -k table",
              "# preset path PartitionSpec-entries"]
    TABLE.write_text("\n".join(header + rows) + "\n")
  expected = [line for line in TABLE.read_text().splitlines() if line and not line.startswith("#")]
  assert rows == expected


def test_optimizer_state_shardings_mirror_the_params(abstract_state):
  mesh = parallel.make_mesh(MESHES["fsdp_tp"])
  opt_abstract = jax.eval_shape(lambda s: lora.make_optimizer(s, optax.adamw(1e-3))[1], abstract_state)
  shardings = parallel.shardings_for(opt_abstract, mesh, "fsdp_tp")
  adam = shardings[0]
  trainable = nnx.split_state(parallel.shardings_for(abstract_state, mesh, "fsdp_tp"),
                              lora.trainable_filter(), ...)[0]
  assert jax.tree.leaves(adam.mu) == jax.tree.leaves(trainable) == jax.tree.leaves(adam.nu)
  assert adam.count.spec == P()
  assert any(s.spec != P(None, None, None) for s in jax.tree.leaves(adam.mu))


@pytest.mark.parametrize("preset", list(MESHES))
def test_train_step_under_preset_equals_single_device(preset, state, reference):
  mesh = parallel.make_mesh(MESHES[preset])
  opt, opt_state = lora.make_optimizer(state, optax.adamw(1e-3))
  param_shardings = parallel.shardings_for(state, mesh, preset)
  opt_shardings = parallel.shardings_for(opt_state, mesh, preset)
  batch = _batch()
  batch_shardings = {k: parallel.batch_sharding(mesh, preset, v.ndim) for k, v in batch.items()}
  replicated = NamedSharding(mesh, P())
  # From host copies: a placement that keeps a buffer of `state` would let donation delete it.
  params, opt_state, batch = jax.device_put(jax.device_get((state, opt_state, batch)),
                                            (param_shardings, opt_shardings, batch_shardings))
  traces = []
  with parallel.use_rules(mesh, preset):
    step = jax.jit(_make_step(opt, traces), in_shardings=(param_shardings, opt_shardings, batch_shardings),
                   out_shardings=(param_shardings, opt_shardings, replicated), donate_argnums=(0, 1))
    compiled_text = step.lower(params, opt_state, batch).compile().as_text()
    for i in range(3):
      params, opt_state, metrics = step(params, opt_state, batch)
      ref_params, ref_metrics = reference[i]
      for name in ("loss", "grad_norm"):
        np.testing.assert_allclose(float(metrics[name]), float(ref_metrics[name]), rtol=2e-5, err_msg=name)
      for (path, got), want in zip(nnx.to_flat_state(params), jax.tree.leaves(ref_params)):
        np.testing.assert_allclose(np.asarray(got.get_value()), want, rtol=1e-5, atol=2e-5,
                                   err_msg=str(path))
  assert len(traces) == 1  # traced once: no recompilation over 3 steps
  if hasattr(step, "_cache_size"):  # jax's own count of compiled executables (private API)
    assert step._cache_size() == 1
  leaves = jax.tree.leaves(params)
  assert all(a.sharding.is_equivalent_to(s, a.ndim)
             for a, s in zip(leaves, jax.tree.leaves(param_shardings)))
  split = [a for a in leaves if a.addressable_shards[0].data.shape != a.shape]
  if preset == "dp":  # parameters replicated; the batch is split over all 8 devices
    assert not split and batch["x0"].addressable_shards[0].data.shape[0] == 1
  else:
    assert split, "no parameter is sharded"
  if preset == "fsdp_tp":
    q = params["blocks"]["self_attn"]["q"]["kernel"].get_value()
    assert q.addressable_shards[0].data.shape == (2, 32 // 4, 32 // 2)
  if preset == "fsdp_cp":  # block activations [B/fsdp, L/context, D] = [4, 2, 32] per device
    assert "f32[4,2,32]" in compiled_text


def test_init_sharded_places_every_leaf():
  def init(key):
    module = layers.Dense(32, 64, axes=("embed", "mlp"), rngs=nnx.Rngs(params=key))
    lora.apply_lora(module, rank=4, targets=(r"",), rngs=nnx.Rngs(params=jax.random.fold_in(key, 1)))
    params = nnx.state(module)
    return params, lora.make_optimizer(params, optax.adamw(1e-3))[1]

  key = jax.random.key(3)
  mesh = parallel.make_mesh(MESHES["fsdp_tp"])
  abstract, shardings = parallel.abstract_with_shardings(init, key, mesh=mesh, rules="fsdp_tp")
  placed = parallel.init_sharded(init, key, mesh=mesh, rules="fsdp_tp")
  expected = jax.jit(init)(key)
  for got, want, sharding, ab in zip(jax.tree.leaves(placed), jax.tree.leaves(expected),
                                     jax.tree.leaves(shardings), jax.tree.leaves(abstract)):
    assert got.sharding == sharding == ab.sharding
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  assert placed[0]["kernel"].get_value().sharding.spec == P("fsdp", "tensor")


def test_batch_helpers_and_describe(state):
  mesh = parallel.make_mesh(MESHES["fsdp_cp"])
  assert parallel.data_parallel_size(mesh) == 2
  assert parallel.batch_sharding(mesh, "fsdp_cp", 5, sequence_axis=1).spec == P(("data", "fsdp"), "context",
                                                                                None, None, None)
  local = _batch()
  glob = parallel.global_batch_from_local(local, mesh, "fsdp_cp")
  for k, v in local.items():
    np.testing.assert_array_equal(np.asarray(glob[k]), v)  # one process: the local batch is global
    assert glob[k].addressable_shards[0].data.shape[0] == BATCH // 2
  with pytest.raises(ValueError, match=r"local_batch\['x'\].*data-parallel size 2, got shape \(3, 2\)"):
    parallel.global_batch_from_local({"x": np.zeros((3, 2))}, mesh, "fsdp_cp")
  with pytest.raises(ValueError, match="sequence_axis"):
    parallel.batch_sharding(mesh, "fsdp_cp", 2, sequence_axis=2)

  shardings = parallel.shardings_for(state, mesh, "fsdp_cp")
  leaves, specs = jax.tree.leaves(state), jax.tree.leaves(shardings)
  total = sum(a.size * 4 for a in leaves)
  per_device = sum(np.prod(s.shard_shape(a.shape)) * 4 for a, s in zip(leaves, specs))
  assert per_device < total
  text = parallel.describe(mesh, shardings, state)
  assert f"{total / 2 ** 20:.3f} MiB total, {per_device / 2 ** 20:.3f} MiB per device" in text
  with pytest.raises(ValueError, match="opt_shardings"):
    parallel.describe(mesh, shardings, state, opt_state=state)


@pytest.mark.parametrize("preset", ["dp", "fsdp_tp", "fsdp_cp"])
def test_rows_reach_each_device_as_the_stacked_array_would(preset, monkeypatch):
  """A field given as its rows (pipeline.Rows) is placed like the stacked array: every device holds the same
  shard, values bit-equal, stacked on the device (one stack per device); a sequence-split field takes the
  stacked path; np.asarray stacks."""
  stacks = []
  stack = parallel._stack_rows
  monkeypatch.setattr(parallel, "_stack_rows", lambda rows: stacks.append(len(rows)) or stack(rows))
  mesh = parallel.make_mesh(MESHES[preset])
  rng = np.random.default_rng(2)
  rows = [rng.integers(0, 255, (4, 3, 5), dtype=np.uint8) for _ in range(BATCH)]
  want = np.stack(rows)
  np.testing.assert_array_equal(np.asarray(parallel.Rows(rows)), want)
  for seq in (None, 1):
    got = parallel.global_batch_from_local({"v": parallel.Rows(rows)}, mesh, preset, sequence_axis=seq)["v"]
    ref = parallel.global_batch_from_local({"v": want}, mesh, preset, sequence_axis=seq)["v"]
    assert got.sharding == ref.sharding and got.shape == ref.shape and got.dtype == np.uint8
    split = preset == "fsdp_cp" and seq == 1
    assert stacks == ([] if split else [BATCH // parallel.data_parallel_size(mesh, preset)] * len(mesh.devices.flat))
    stacks.clear()
    for a, b in zip(got.addressable_shards, ref.addressable_shards):
      assert a.device == b.device and a.index == b.index
      np.testing.assert_array_equal(np.asarray(a.data), np.asarray(b.data))
  with pytest.raises(ValueError, match="one shape and dtype"):
    parallel.Rows([rows[0], rows[1][:2]])


def test_paper_scale_memory_on_an_abstract_mesh():
  """Per-device bytes of Wan2.1-1.3B under fsdp=64 without 64 devices, against numpy arithmetic."""
  mesh = jax.sharding.AbstractMesh((2, 64, 1, 1), parallel.MESH_AXES,
                                   axis_types=(jax.sharding.AxisType.Auto,) * 4)
  abstract = dit.abstract_params(configs.CONFIGS["wan2.1-1.3b"])
  shardings = parallel.shardings_for(abstract, mesh, "fsdp")
  total = per_device = 0
  for (_, var), sharding in zip(nnx.to_flat_state(abstract), jax.tree.leaves(shardings)):
    shape, names = var.get_value().shape, var.get_metadata()["out_sharding"]
    split = [64 if n in ("embed", "text_embed") and s % 64 == 0 else 1 for n, s in zip(names, shape)]
    total += 4 * np.prod(shape)
    per_device += 4 * np.prod([s // k for s, k in zip(shape, split)])
    assert sharding.shard_shape(shape) == tuple(s // k for s, k in zip(shape, split))
  assert per_device < total / 32  # embed / text_embed cover nearly all of the model
  assert (f"{total / 2 ** 30:.3f} GiB total, {per_device / 2 ** 30:.3f} GiB per device"
          in parallel.describe(mesh, shardings, abstract))


def test_shardings_for_names_the_bad_leaf():
  bad = nnx.State({"w": nnx.Param(jax.ShapeDtypeStruct((4, 4), jnp.float32), out_sharding=("embed",),
                                  eager_sharding=False)})
  with pytest.raises(ValueError, match=r"\['w'\].*expected 2 names"):
    parallel.shardings_for(bad, parallel.make_mesh(MESHES["fsdp"]), "fsdp")
