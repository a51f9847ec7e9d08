"""The one `jax.distributed` initialisation of a multi-process job (launch/README.md): the mode is detected
from the environment (SLURM, a TPU pod, or the explicit HYDRA0_COORDINATOR / HYDRA0_NUM_PROCESSES /
HYDRA0_PROCESS_ID variables the local launcher sets) or named, and every process calls it once before any
JAX computation."""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax
import numpy as np

DISTRIBUTED_MODES = ("auto", "none", "slurm", "tpu", "explicit")
_EXPLICIT_ENV = ("HYDRA0_COORDINATOR", "HYDRA0_NUM_PROCESSES", "HYDRA0_PROCESS_ID")


def _int_env(name: str, value) -> int:
  try:
    return int(value)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: expected an integer, got {value!r}") from None


def _device_ids(value) -> list[int] | None:
  if value is None or value == "":
    return None
  if isinstance(value, str):
    return [_int_env("HYDRA0_LOCAL_DEVICE_IDS", v) for v in value.split(",")]
  return [int(value)] if isinstance(value, (int, np.integer)) else [int(v) for v in value]


def _detect_mode(env: Mapping[str, str]) -> str:
  """auto: HYDRA0_DISTRIBUTED, then explicit HYDRA0_* variables, SLURM (several tasks), a multi-host
  TPU slice (TPU_WORKER_HOSTNAMES), else one process."""
  forced = env.get("HYDRA0_DISTRIBUTED")
  if forced:
    if forced not in DISTRIBUTED_MODES or forced == "auto":
      raise ValueError(f"HYDRA0_DISTRIBUTED: expected one of {DISTRIBUTED_MODES[1:]}, got {forced!r}")
    return forced
  if any(env.get(k) for k in _EXPLICIT_ENV):
    return "explicit"
  if env.get("SLURM_JOB_ID") and _int_env("SLURM_NTASKS", env.get("SLURM_NTASKS", "1")) > 1:
    return "slurm"
  if len([h for h in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if h.strip()]) > 1:
    return "tpu"
  return "none"


def _explicit_args(env, coordinator, num_processes, process_id) -> dict:
  given = dict(zip(_EXPLICIT_ENV, (coordinator, num_processes, process_id)))
  given = {k: env.get(k) if v is None else v for k, v in given.items()}
  missing = [k for k, v in given.items() if v in (None, "")]
  if missing:
    raise ValueError(f"explicit distributed init: expected {_EXPLICIT_ENV} (or the coordinator= / "
                     f"num_processes= / process_id= arguments) all set, missing {missing}")
  coord = str(given["HYDRA0_COORDINATOR"])
  if ":" not in coord:
    raise ValueError(f"HYDRA0_COORDINATOR: expected host:port, got {coord!r}")
  n = _int_env("HYDRA0_NUM_PROCESSES", given["HYDRA0_NUM_PROCESSES"])
  pid = _int_env("HYDRA0_PROCESS_ID", given["HYDRA0_PROCESS_ID"])
  if n < 1 or not 0 <= pid < n:
    raise ValueError(f"HYDRA0_PROCESS_ID: expected 0 <= id < HYDRA0_NUM_PROCESSES={n}, got {pid}")
  return dict(coordinator_address=coord, num_processes=n, process_id=pid)


def _slurm_args(env, coordinator, num_processes, process_id, ids) -> dict:
  if "SLURM_JOB_ID" not in env:
    raise ValueError("mode='slurm': expected a SLURM job step (SLURM_JOB_ID unset)")
  n = _int_env("SLURM_NTASKS", num_processes or env.get("SLURM_NTASKS"))
  nodes, gpus = env.get("SLURM_JOB_NUM_NODES", env.get("SLURM_NNODES")), env.get("SLURM_GPUS_ON_NODE")
  if ids is None and nodes and gpus and int(nodes) == n:
    ids = list(range(int(gpus)))  # one process per node drives all its GPUs
  pid = _int_env("SLURM_PROCID", env.get("SLURM_PROCID") if process_id is None else process_id)
  return dict(coordinator_address=coordinator or env.get("HYDRA0_COORDINATOR") or None, num_processes=n,
              process_id=pid, local_device_ids=ids)


def initialize_distributed(mode: str = "auto", *, coordinator: str | None = None,
                           num_processes: int | None = None, process_id: int | None = None,
                           local_device_ids=None) -> dict:
  """Start `jax.distributed` (the only call site in the package); returns a summary for logging.

  mode: "none" (one process), "explicit" (coordinator / num_processes / process_id from the arguments
    or HYDRA0_COORDINATOR, HYDRA0_NUM_PROCESSES, HYDRA0_PROCESS_ID), "slurm" (SLURM_NTASKS /
    SLURM_PROCID; coordinator from HYDRA0_COORDINATOR or jax's SLURM detection), "tpu" (jax's Cloud
    TPU detection) or "auto" (HYDRA0_DISTRIBUTED if set, else the first of explicit / slurm / tpu
    whose environment is present, else none).
  local_device_ids: devices of this process (or HYDRA0_LOCAL_DEVICE_IDS "0,1,..."). Under SLURM jax
    otherwise picks only device SLURM_LOCALID (one process per GPU); with one task per node and no ids
    given, the node's SLURM_GPUS_ON_NODE devices are passed.
  Must run before anything touches a JAX backend. Calling it again is a no-op.
  Returns {mode, process_index, process_count, local_devices, global_devices, platform}.
  """
  if mode not in DISTRIBUTED_MODES:
    raise ValueError(f"mode: expected one of {DISTRIBUTED_MODES}, got {mode!r}")
  env = os.environ
  resolved = _detect_mode(env) if mode == "auto" else mode
  if resolved != "none" and not jax.distributed.is_initialized():
    ids = _device_ids(env.get("HYDRA0_LOCAL_DEVICE_IDS") if local_device_ids is None else local_device_ids)
    if resolved == "explicit":
      kwargs = dict(_explicit_args(env, coordinator, num_processes, process_id), local_device_ids=ids)
    elif resolved == "slurm":
      kwargs = _slurm_args(env, coordinator, num_processes, process_id, ids)
    else:  # tpu: jax reads the slice topology from the TPU metadata
      kwargs = dict(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                    local_device_ids=ids)
    jax.distributed.initialize(**kwargs)
  return {"mode": resolved, "process_index": jax.process_index(), "process_count": jax.process_count(),
          "local_devices": jax.local_device_count(), "global_devices": jax.device_count(),
          "platform": jax.default_backend()}
