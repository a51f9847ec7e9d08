"""One process of the multi-process CPU run of tests/test_distributed.py (not a test module).

    JAX_PLATFORMS=cpu HYDRA0_COORDINATOR=localhost:PORT HYDRA0_NUM_PROCESSES=2 HYDRA0_PROCESS_ID=i \
        python tests/distributed_worker.py            # one of the processes (2 CPU devices each)
    python tests/distributed_worker.py --reference    # one process, one device, nothing sharded

`distributed.initialize_distributed()` starts `jax.distributed` from the HYDRA0_* variables (what
launch/local.sh sets). Over the global mesh (data=2, fsdp=2 on 4 devices, preset "fsdp") the worker
computes (a) a global reduction and a matmul with the batch fed per process by
`global_batch_from_local` and the weight fsdp-sharded, (b) two LoRA train steps of a tiny DiT with
fsdp-sharded parameters. It prints one JSON line with the replicated results. `--quick` prints only
the `initialize_distributed` summary; `--fail` makes process 1 exit with status 3 at once (both test
launch/local.sh).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys

import jax

if "--fail" in sys.argv and os.environ.get("HYDRA0_PROCESS_ID") == "1":
  sys.exit(3)
REFERENCE = "--reference" in sys.argv
jax.config.update("jax_num_cpu_devices",
                  1 if REFERENCE else int(os.environ.get("JAX_NUM_CPU_DEVICES", "2")))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402

from hydra0_jax import distributed, parallel  # noqa: E402
from hydra0_jax.diffusion import schedule  # noqa: E402
from hydra0_jax.models import dit, lora  # noqa: E402
from hydra0_jax.models.configs import DiTConfig  # noqa: E402

CONFIG = DiTConfig(in_channels=4, out_channels=4, dim=32, ffn_dim=64, num_heads=4, num_layers=1,
                   text_dim=16, text_len=8, dtype="float32", attention="xla")
PRESET = "fsdp"


def host_data():
  rng = np.random.default_rng(0)
  data = {"x": rng.standard_normal((8, 16)).astype(np.float32),
          "w": rng.standard_normal((16, 6)).astype(np.float32),
          "x0": rng.standard_normal((8, 2, 4, 4, 4)).astype(np.float32),
          "eps": rng.standard_normal((8, 2, 4, 4, 4)).astype(np.float32),
          "sigma": rng.uniform(0.05, 0.95, (8,)).astype(np.float32),
          "context": rng.standard_normal((8, 8, 16)).astype(np.float32)}

  def fill(path, var):  # random everywhere (zero-initialised head / LoRA B give zero gradients)
    if isinstance(var, lora.LoRAState):
      return var.replace(np.full(var.shape, 1.0 if str(path[-1].key) == "scale" else 0.0, np.float32))
    return var.replace(0.2 * rng.standard_normal(var.shape).astype(np.float32))

  def build():
    model = dit.DiT(CONFIG, rngs=nnx.Rngs(params=0))
    lora.apply_lora(model, rank=4)
    return nnx.state(model)

  params = jax.tree_util.tree_map_with_path(fill, jax.eval_shape(build),
                                            is_leaf=lambda x: isinstance(x, nnx.Variable))
  return data, params


def train_step(opt):
  def step(params, opt_state, batch):
    trainable, frozen = opt.split(params)

    def loss_fn(trainable):
      x_t = schedule.add_noise(batch["x0"], batch["eps"], batch["sigma"])
      v = dit.apply(CONFIG, opt.merge(trainable, frozen), x_t, schedule.sigma_to_t(batch["sigma"]),
                    batch["context"])
      return schedule.flow_matching_loss(v, batch["x0"], batch["eps"])

    loss, grads = jax.value_and_grad(loss_fn)(trainable)
    params, opt_state = opt.update(grads, opt_state, params)
    return params, opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

  return step


def to_global(tree, shardings):
  """Identical host values on every process -> global arrays (each process fills its own shards)."""
  def place(a, sharding):
    return jax.make_array_from_callback(np.shape(a), sharding, lambda idx: np.asarray(a)[idx])

  return jax.tree.map(place, tree, shardings)


def local_rows(sharding, shape) -> slice:
  """The rows of the global batch that this process's devices hold (contiguous by construction)."""
  mine = [idx for device, idx in sharding.devices_indices_map(shape).items()
          if device.process_index == jax.process_index()]
  rows = sorted({i for idx in mine for i in range(*idx[0].indices(shape[0]))})
  return slice(rows[0], rows[-1] + 1)


def main():
  summary = distributed.initialize_distributed("none" if REFERENCE else "auto")
  if "--quick" in sys.argv:  # launcher smoke test: the initialised topology only
    print(json.dumps({"summary": summary, "args": sys.argv[1:]}), flush=True)
    return
  data, params = host_data()
  opt, opt_state = lora.make_optimizer(params, optax.adamw(1e-3))
  step = train_step(opt)
  batch = {k: data[k] for k in ("x0", "eps", "sigma", "context")}
  if REFERENCE:
    matmul = jax.jit(lambda x, w: (jnp.sum(jnp.square(x @ w)), x @ w))(data["x"], data["w"])
    step = jax.jit(step)
  else:
    mesh = parallel.make_mesh({"data": 2, "fsdp": -1})
    replicated = NamedSharding(mesh, P())
    rows = local_rows(parallel.batch_sharding(mesh, PRESET, 2), data["x"].shape)
    local = {"x": data["x"][rows], **{k: v[rows] for k, v in batch.items()}}
    glob = parallel.global_batch_from_local(local, mesh, PRESET)
    w = to_global(data["w"], NamedSharding(mesh, parallel.logical_to_spec(("embed", None), PRESET)))
    matmul = jax.jit(lambda x, w: (jnp.sum(jnp.square(x @ w)), x @ w),
                     out_shardings=(replicated, replicated))(glob.pop("x"), w)
    param_shardings = parallel.shardings_for(params, mesh, PRESET)
    opt_shardings = parallel.shardings_for(opt_state, mesh, PRESET)
    params, opt_state = to_global((params, opt_state), (param_shardings, opt_shardings))
    batch = glob
    batch_shardings = jax.tree.map(lambda a: a.sharding, batch)
    step = jax.jit(step, in_shardings=(param_shardings, opt_shardings, batch_shardings),
                   out_shardings=(param_shardings, opt_shardings, replicated), donate_argnums=(0, 1))
  metrics = []
  with contextlib.nullcontext() if REFERENCE else parallel.use_rules(mesh, PRESET):  # traced inside
    for _ in range(2):
      params, opt_state, m = step(params, opt_state, batch)
      metrics.append(m)
  gather = jax.jit(lambda t: jax.tree.map(lambda a: jnp.sum(jnp.square(a)), t),
                   out_shardings=None if REFERENCE else replicated)
  checks = gather(nnx.split_state(params, lora.trainable_filter(), ...)[0])
  host = lambda a: np.asarray(a.addressable_data(0)).tolist()  # noqa: E731 (replicated: local copy)
  print(json.dumps({
      "summary": summary,
      "sharded_param": not REFERENCE and any(
          a.addressable_shards[0].data.shape != a.shape for a in jax.tree.leaves(params)),
      "total": host(matmul[0]), "y": host(matmul[1]),
      "loss": [host(m["loss"]) for m in metrics], "grad_norm": [host(m["grad_norm"]) for m in metrics],
      "param_sq": [host(a) for a in jax.tree.leaves(checks)],
  }), flush=True)


if __name__ == "__main__":
  main()
