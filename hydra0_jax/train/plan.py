"""Memory plan of a config on a mesh that need not exist: `python -m hydra0_jax.train --config C --abstract N`.

Builds the whole train state abstractly (`jax.eval_shape`: no memory, no devices), derives its shardings
on an `AbstractMesh` of N devices with the config's mesh shape and preset (parallel.py), and reports the
bytes per device of the trainable parameters, the frozen base, the optimizer state and the EMA (architecture.md
§4 "Sharding is configuration"). This is how the paper-scale configs (configs/wan22_*.py) are checked
on a laptop before a pod is booked. Activations are not included: they depend on remat and batch.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import AbstractMesh, AxisType

from hydra0_jax import parallel
from hydra0_jax.train import config as config_lib
from hydra0_jax.train import step as step_lib


def abstract_mesh(c, num_devices: int) -> AbstractMesh:
  """The config's mesh shape (one -1 resolved) over `num_devices` abstract devices."""
  sizes = {a: int(c.mesh[a]) for a in parallel.MESH_AXES}
  free = [a for a, s in sizes.items() if s == -1]
  known = math.prod(s for s in sizes.values() if s != -1)
  if len(free) > 1 or num_devices % known:
    raise ValueError(f"mesh: expected at most one -1 and sizes dividing --abstract {num_devices}, got {sizes}")
  if free:
    sizes[free[0]] = num_devices // known
  if math.prod(sizes.values()) != num_devices:
    raise ValueError(f"mesh: expected a product of {num_devices} devices, got {sizes}")
  return AbstractMesh(tuple(sizes.values()), parallel.MESH_AXES, axis_types=(AxisType.Auto,) * len(sizes))


def memory_report(c, num_devices: int) -> dict:
  """{part: {"total_gib", "per_device_gib"}} for trainable, frozen, optimizer, ema, and the sum."""
  model = config_lib.make_world_model(c)
  optim = config_lib.make_optim(c)
  tx = step_lib.make_tx(optim)
  init_all = step_lib.make_init(model, tx, ema=optim.ema_decay is not None, frozen_dtype=c.model.frozen_dtype or None)
  state, frozen = jax.eval_shape(init_all, jax.random.key(0))
  mesh = abstract_mesh(c, num_devices)
  rules = parallel.resolve_rules(c.mesh.preset)
  parts = {"trainable": state["params"], "frozen": frozen, "optimizer": state["opt_state"]}
  if state["ema"] is not None:
    parts["ema"] = state["ema"]
  report, device_sum = {}, 0
  for name, tree in parts.items():
    total, per_device, _, _ = parallel.sharded_bytes(tree, parallel.shardings_for(tree, mesh, rules))
    report[name] = {"total_gib": total / 2**30, "per_device_gib": per_device / 2**30,
                    "parameters": int(sum(math.prod(np.shape(x)) for x in jax.tree.leaves(tree)))}
    device_sum += per_device
  report["per_device_gib"] = device_sum / 2**30
  report["mesh"] = dict(mesh.shape)
  report["preset"] = c.mesh.preset
  report["backbone"] = c.model.backbone
  report["condition"] = model.condition
  return report
