"""Multi-process JAX on CPU (two processes x two devices through `jax.distributed` and gloo
collectives), the launch scripts in launch/, and `distributed.initialize_distributed`'s mode detection in
one process (jax.distributed faked).

The sharded computation of tests/distributed_worker.py (batch fed per process by
`parallel.global_batch_from_local`, fsdp-sharded weights and LoRA train steps over the 4-device global
mesh) must print, in both processes, what one process computes unsharded on one device.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import stat
import subprocess
import sys

import jax
import numpy as np
import pytest

from hydra0_jax import distributed

REPO = pathlib.Path(__file__).resolve().parents[1]
WORKER = "tests/distributed_worker.py"
SCRIPTS = ("local.sh", "slurm_gpu.sbatch", "slurm_run.sh", "tpu_pod.sh", "gpu_world_model.sh", "gpu_demo_model.sh",
           "gpu_causal_stages.sh", "offline_site.sh")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _clean_env(**extra) -> dict:
  env = {k: v for k, v in os.environ.items()
         if not k.startswith(("HYDRA0_", "SLURM_", "TPU_", "JAX_", "XLA_"))}
  return {**env, "JAX_PLATFORMS": "cpu", **extra}


def _last_json(text: str) -> dict:
  lines = [line for line in text.splitlines() if line.startswith("{")]
  assert lines, f"no JSON line in the output:\n{text[-3000:]}"
  return json.loads(lines[-1])


def test_two_processes_match_one_unsharded_process():
  port = _free_port()

  def run(args, env):
    return subprocess.Popen([sys.executable, WORKER, *args], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

  procs = [run([], _clean_env(HYDRA0_COORDINATOR=f"localhost:{port}", HYDRA0_NUM_PROCESSES="2",
                              HYDRA0_PROCESS_ID=str(i), JAX_NUM_CPU_DEVICES="2")) for i in range(2)]
  procs.append(run(["--reference"], _clean_env()))
  outputs = []
  try:
    for proc in procs:
      out, _ = proc.communicate(timeout=240)
      assert proc.returncode == 0, out[-3000:]
      outputs.append(_last_json(out))
  finally:
    for proc in procs:
      proc.kill()
  *workers, reference = outputs
  assert reference["summary"]["process_count"] == 1 and reference["summary"]["global_devices"] == 1
  for i, got in enumerate(workers):
    assert got["summary"] == {"mode": "explicit", "process_index": i, "process_count": 2,
                              "local_devices": 2, "global_devices": 4, "platform": "cpu"}
    assert got["sharded_param"]
    for key in ("total", "y", "loss", "grad_norm", "param_sq"):
      np.testing.assert_allclose(np.asarray(got[key]), np.asarray(reference[key]), rtol=2e-5, atol=1e-6,
                                 err_msg=f"process {i}: {key}")
  assert workers[0] == {**workers[1], "summary": workers[0]["summary"]}  # bit-identical across processes


@pytest.mark.parametrize("script", SCRIPTS)
def test_launch_scripts_parse(script):
  subprocess.run(["bash", "-n", str(REPO / "launch" / script)], check=True)


def test_local_sh_needs_n():
  for args, message in (([], "usage: launch/local.sh N"), (["two"], "N: expected a positive integer")):
    out = subprocess.run(["bash", "launch/local.sh", *args], cwd=REPO, capture_output=True, text=True,
                         env=_clean_env())
    assert out.returncode != 0 and message in out.stderr, out.stderr


def test_local_sh_runs_n_processes_and_stops_them_when_one_fails(tmp_path):
  env = _clean_env(HYDRA0_ENTRY=f"{sys.executable} {WORKER}", CPU_DEVICES="2", LOG_DIR=str(tmp_path / "ok"))
  out = subprocess.run(["bash", "launch/local.sh", "2", "--quick", "--config", "configs/x.py"], cwd=REPO,
                       capture_output=True, text=True, env=env, timeout=240)
  assert out.returncode == 0, out.stderr
  for i in range(2):
    got = _last_json((tmp_path / "ok" / f"process_{i}.log").read_text())
    assert got["summary"]["process_index"] == i and got["summary"]["global_devices"] == 4
    assert got["args"] == ["--quick", "--config", "configs/x.py"]
  # Process 1 exits with 3 at once; process 0 would wait for it in jax.distributed.initialize.
  env["LOG_DIR"] = str(tmp_path / "fail")
  out = subprocess.run(["bash", "launch/local.sh", "2", "--fail"], cwd=REPO, capture_output=True, text=True,
                       env=env, timeout=120)
  assert out.returncode == 3, out.stderr
  assert "process 1 exited with status 3" in out.stderr and "stopping the others" in out.stderr


def test_local_sh_splits_devices_over_processes(tmp_path):
  probe = 'echo "$HYDRA0_PROCESS_ID/$HYDRA0_NUM_PROCESSES $HYDRA0_COORDINATOR $HYDRA0_LOCAL_DEVICE_IDS"'
  for extra, expected in (({"DEVICES_PER_PROCESS": "2"}, ["0,1", "2,3"]),
                          ({"CUDA_VISIBLE_DEVICES": "4,5,6,7,8,9"}, ["0,1,2", "3,4,5"]),
                          ({"JAX_PLATFORMS": "cpu", "CUDA_VISIBLE_DEVICES": "4,5"}, [None, None])):
    env = {**_clean_env(HYDRA0_ENTRY="bash -c", LOG_DIR=str(tmp_path), PORT="4321"), **extra}
    if "JAX_PLATFORMS" not in extra:
      env.pop("JAX_PLATFORMS")
    subprocess.run(["bash", "launch/local.sh", "2", probe], cwd=REPO, env=env, check=True, capture_output=True)
    for i, ids in enumerate(expected):
      fields = (tmp_path / f"process_{i}.log").read_text().split()
      assert fields[:2] == [f"{i}/2", "localhost:4321"] and fields[2:] == ([] if ids is None else [ids])
  env = {**_clean_env(HYDRA0_ENTRY="bash -c", LOG_DIR=str(tmp_path)), "CUDA_VISIBLE_DEVICES": "0,1,2,3,4,5"}
  env.pop("JAX_PLATFORMS")
  out = subprocess.run(["bash", "launch/local.sh", "4", probe], cwd=REPO, capture_output=True, text=True, env=env)
  assert out.returncode == 2 and "6 GPUs do not split evenly over N=4" in out.stderr


def test_tpu_pod_sh(tmp_path):
  out = subprocess.run(["bash", "launch/tpu_pod.sh"], cwd=REPO, capture_output=True, text=True,
                       env=_clean_env())
  assert out.returncode != 0 and "set TPU_NAME" in out.stderr
  env = _clean_env(TPU_NAME="pod", TPU_ZONE="zone-a", TPU_PROJECT="proj", DRY_RUN="1",
                   REMOTE_SETUP=". .venv/bin/activate")
  out = subprocess.run(["bash", "launch/tpu_pod.sh", "--config", "configs/a b.py"], cwd=REPO, env=env,
                       capture_output=True, text=True, check=True)
  # Re-parse the printed command as the shell would and check what each worker runs.
  argv = subprocess.run(["bash", "-c", f"printf '%s\\n' {out.stdout}"], capture_output=True, text=True,
                        check=True).stdout.splitlines()
  assert argv[:6] == ["gcloud", "compute", "tpus", "tpu-vm", "ssh", "pod"]
  assert {"--zone=zone-a", "--project=proj", "--worker=all"} <= set(argv)
  remote = next(a for a in argv if a.startswith("--command=")).removeprefix("--command=")
  assert remote.startswith("cd hydra0_jax && . .venv/bin/activate && HYDRA0_DISTRIBUTED=tpu python -m "
                           "hydra0_jax.train")
  echo = subprocess.run(["bash", "-c", remote.split("hydra0_jax.train", 1)[1].join(["printf '%s\\n'", ""])],
                        capture_output=True, text=True, check=True).stdout.splitlines()
  assert echo == ["--config", "configs/a b.py"]


def _stub(path: pathlib.Path, body: str):
  path.write_text("#!/usr/bin/env bash\n" + body)
  path.chmod(path.stat().st_mode | stat.S_IEXEC)


def test_slurm_scripts_with_stub_scontrol_and_srun(tmp_path):
  sbatch = str(REPO / "launch" / "slurm_gpu.sbatch")
  out = subprocess.run(["bash", sbatch], cwd=REPO, capture_output=True, text=True, env=_clean_env())
  assert out.returncode != 0 and "SLURM_JOB_ID" in out.stderr
  _stub(tmp_path / "scontrol", "echo gpu-node-007; echo gpu-node-008\n")
  # srun stub: run the command as task 1 of 4 (local id 1), like the second GPU of the first node.
  _stub(tmp_path / "srun", 'shift; SLURM_PROCID=1 SLURM_LOCALID=1 SLURM_NTASKS=4 "$@"\n')
  probe = ('echo "$HYDRA0_DISTRIBUTED $HYDRA0_COORDINATOR $HYDRA0_PROCESS_ID/$HYDRA0_NUM_PROCESSES '
           '$HYDRA0_LOCAL_DEVICE_IDS"')
  env = _clean_env(PATH=f"{tmp_path}:{os.environ['PATH']}", SLURM_JOB_ID="12345",
                   SLURM_JOB_NODELIST="gpu-node-[007-008]", SLURM_SUBMIT_DIR=str(REPO),
                   SLURM_GPUS_ON_NODE="2", SLURM_NTASKS_PER_NODE="2", HYDRA0_ENTRY="bash -c")

  def run(**extra):  # cwd elsewhere: sbatch runs a copy of the script from its spool directory
    return subprocess.run(["bash", sbatch, probe], cwd=tmp_path, capture_output=True, text=True,
                          env={**env, **extra})

  out = run()
  assert out.returncode == 0, out.stderr
  assert out.stdout.split() == ["explicit", f"gpu-node-007:{20000 + 12345 % 20000}", "1/4", "1"]
  out = run(CUDA_VISIBLE_DEVICES="5")  # SLURM bound the task to one GPU: it is local device 0
  assert out.stdout.split()[-1] == "0", out.stderr
  out = run(PROCS_PER="host")
  assert out.returncode != 0 and "expected --ntasks-per-node=1, got 2" in out.stderr
  out = run(PROCS_PER="host", SLURM_NTASKS_PER_NODE="1")
  assert out.stdout.split()[-1] == "0,1", out.stderr


# ---------------------------------------------------------------------------------------------------
# Distributed-mode detection in one process (distributed.initialize_distributed; jax.distributed faked)

_DIST_ENV = ("HYDRA0_DISTRIBUTED", "HYDRA0_COORDINATOR", "HYDRA0_NUM_PROCESSES", "HYDRA0_PROCESS_ID",
             "HYDRA0_LOCAL_DEVICE_IDS", "SLURM_JOB_ID", "SLURM_NTASKS", "SLURM_PROCID",
             "SLURM_JOB_NUM_NODES", "SLURM_NNODES", "SLURM_GPUS_ON_NODE", "TPU_WORKER_HOSTNAMES")


@pytest.fixture
def fake_init(monkeypatch):
  for name in _DIST_ENV:
    monkeypatch.delenv(name, raising=False)
  calls = []
  monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
  monkeypatch.setattr(jax.distributed, "is_initialized", lambda: False)
  return calls


@pytest.mark.parametrize("env, mode, expected", [
    ({}, "none", None),
    ({"HYDRA0_COORDINATOR": "h:1234", "HYDRA0_NUM_PROCESSES": "4", "HYDRA0_PROCESS_ID": "3"}, "explicit",
     dict(coordinator_address="h:1234", num_processes=4, process_id=3, local_device_ids=None)),
    ({"HYDRA0_COORDINATOR": "h:1", "HYDRA0_NUM_PROCESSES": "2", "HYDRA0_PROCESS_ID": "0",
      "HYDRA0_LOCAL_DEVICE_IDS": "2,3"}, "explicit",
     dict(coordinator_address="h:1", num_processes=2, process_id=0, local_device_ids=[2, 3])),
    ({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "16", "SLURM_PROCID": "5"}, "slurm",
     dict(coordinator_address=None, num_processes=16, process_id=5, local_device_ids=None)),
    ({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "2", "SLURM_PROCID": "1", "SLURM_JOB_NUM_NODES": "2",
      "SLURM_GPUS_ON_NODE": "4"}, "slurm",
     dict(coordinator_address=None, num_processes=2, process_id=1, local_device_ids=[0, 1, 2, 3])),
    ({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1", "SLURM_PROCID": "0"}, "none", None),
    ({"TPU_WORKER_HOSTNAMES": "w0,w1,w2,w3"}, "tpu",
     dict(coordinator_address=None, num_processes=None, process_id=None, local_device_ids=None)),
    ({"HYDRA0_DISTRIBUTED": "none", "TPU_WORKER_HOSTNAMES": "w0,w1"}, "none", None),
])
def test_initialize_distributed_auto_detection(fake_init, monkeypatch, env, mode, expected):
  for name, value in env.items():
    monkeypatch.setenv(name, value)
  summary = distributed.initialize_distributed()
  assert summary["mode"] == mode
  assert fake_init == ([] if expected is None else [expected])
  assert summary["process_count"] == jax.process_count() and summary["global_devices"] == jax.device_count()


def test_initialize_distributed_explicit_arguments_win(fake_init, monkeypatch):
  monkeypatch.setenv("HYDRA0_COORDINATOR", "env:1")
  distributed.initialize_distributed("explicit", coordinator="arg:2", num_processes=2, process_id=1,
                                  local_device_ids=0)
  assert fake_init == [dict(coordinator_address="arg:2", num_processes=2, process_id=1,
                            local_device_ids=[0])]


@pytest.mark.parametrize("mode, env, match", [
    ("auto", {"HYDRA0_COORDINATOR": "h:1"}, r"missing \['HYDRA0_NUM_PROCESSES', 'HYDRA0_PROCESS_ID'\]"),
    ("explicit", {"HYDRA0_COORDINATOR": "h:1", "HYDRA0_NUM_PROCESSES": "2"},
     r"missing \['HYDRA0_PROCESS_ID'\]"),
    ("explicit", {"HYDRA0_COORDINATOR": "h", "HYDRA0_NUM_PROCESSES": "2", "HYDRA0_PROCESS_ID": "0"},
     "host:port"),
    ("explicit", {"HYDRA0_COORDINATOR": "h:1", "HYDRA0_NUM_PROCESSES": "2", "HYDRA0_PROCESS_ID": "2"},
     "HYDRA0_PROCESS_ID: expected 0 <= id < HYDRA0_NUM_PROCESSES=2"),
    ("explicit", {"HYDRA0_COORDINATOR": "h:1", "HYDRA0_NUM_PROCESSES": "two", "HYDRA0_PROCESS_ID": "0"},
     "HYDRA0_NUM_PROCESSES: expected an integer"),
    ("auto", {"HYDRA0_DISTRIBUTED": "mpi"}, "HYDRA0_DISTRIBUTED"),
    ("slurm", {}, "SLURM_JOB_ID"),
    ("cluster", {}, "mode"),
])
def test_initialize_distributed_errors(fake_init, monkeypatch, mode, env, match):
  for name, value in env.items():
    monkeypatch.setenv(name, value)
  with pytest.raises(ValueError, match=match):
    distributed.initialize_distributed(mode)
  assert fake_init == []


def test_initialize_distributed_twice_is_a_no_op(fake_init, monkeypatch):
  monkeypatch.setattr(jax.distributed, "is_initialized", lambda: True)
  monkeypatch.setenv("HYDRA0_DISTRIBUTED", "tpu")
  assert distributed.initialize_distributed()["mode"] == "tpu" and fake_init == []
