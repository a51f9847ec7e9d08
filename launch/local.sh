#!/usr/bin/env bash
# N processes of the training job on this machine, joined through jax.distributed on localhost.
#
#   launch/local.sh N --config configs/NAME.py [--config.key=value ...]
#
# Process i gets HYDRA0_COORDINATOR=localhost:PORT, HYDRA0_NUM_PROCESSES=N, HYDRA0_PROCESS_ID=i (read by
# hydra0_jax.distributed.initialize_distributed) and writes LOG_DIR/process_i.log. If one process fails,
# the others are stopped and the script exits with its status. See launch/README.md.
#
# Variables (all optional):
#   PORT             coordinator port (default: a free port)
#   LOG_DIR          per-process logs (default runs/launch_local)
#   DEVICES_PER_PROCESS  k: process i drives local devices i*k .. i*k+k-1 (HYDRA0_LOCAL_DEVICE_IDS);
#                    default: the GPUs (CUDA_VISIBLE_DEVICES or nvidia-smi -L) split evenly over the N
#                    processes, or, without GPUs or with JAX_PLATFORMS=cpu, no restriction
#   CPU_DEVICES      with JAX_PLATFORMS=cpu: CPU devices per process (sets JAX_NUM_CPU_DEVICES)
#   HYDRA0_ENTRY     the command each process runs (default "python -m hydra0_jax.train")
set -euo pipefail

N="${1:?usage: launch/local.sh N [train args...]  (N: the number of local processes)}"
shift
if ! [[ "$N" =~ ^[1-9][0-9]*$ ]]; then
  echo "launch/local.sh: N: expected a positive integer, got '$N'" >&2
  exit 2
fi
free_port='import socket; s = socket.socket(); s.bind(("localhost", 0)); print(s.getsockname()[1])'
PORT="${PORT:-$(python3 -c "$free_port")}"
LOG_DIR="${LOG_DIR:-runs/launch_local}"
DEVICES_PER_PROCESS="${DEVICES_PER_PROCESS:-auto}"
if [[ "$DEVICES_PER_PROCESS" == auto ]]; then
  DEVICES_PER_PROCESS=""
  gpus=0
  if [[ "${JAX_PLATFORMS:-}" != cpu ]]; then
    if [[ -n "${CUDA_VISIBLE_DEVICES:-}" ]]; then
      gpus="$(tr ',' '\n' <<< "$CUDA_VISIBLE_DEVICES" | grep -c .)"
    elif command -v nvidia-smi > /dev/null; then
      gpus="$(nvidia-smi -L 2> /dev/null | grep -c '^GPU' || true)"
    fi
  fi
  if ((gpus > 0)); then
    if ((gpus % N)); then
      echo "launch/local.sh: $gpus GPUs do not split evenly over N=$N processes; set DEVICES_PER_PROCESS" >&2
      exit 2
    fi
    DEVICES_PER_PROCESS=$((gpus / N))
  fi
fi
if [[ -n "$DEVICES_PER_PROCESS" && ! "$DEVICES_PER_PROCESS" =~ ^[1-9][0-9]*$ ]]; then
  echo "launch/local.sh: DEVICES_PER_PROCESS: expected a positive integer, got '$DEVICES_PER_PROCESS'" >&2
  exit 2
fi
read -r -a ENTRY <<< "${HYDRA0_ENTRY:-python -m hydra0_jax.train}"
mkdir -p "$LOG_DIR"

pids=()
stop_all() {
  for pid in "${pids[@]}"; do
    kill "$pid" 2> /dev/null || true
  done
}
trap 'stop_all; exit 130' INT TERM

for ((i = 0; i < N; i++)); do
  (
    export HYDRA0_DISTRIBUTED=explicit HYDRA0_COORDINATOR="localhost:$PORT" HYDRA0_NUM_PROCESSES="$N"
    export HYDRA0_PROCESS_ID="$i"
    if [[ -n "$DEVICES_PER_PROCESS" ]]; then
      first=$((i * DEVICES_PER_PROCESS))
      HYDRA0_LOCAL_DEVICE_IDS="$(seq -s, "$first" $((first + DEVICES_PER_PROCESS - 1)))"
      export HYDRA0_LOCAL_DEVICE_IDS
    fi
    if [[ -n "${CPU_DEVICES:-}" ]]; then
      export JAX_NUM_CPU_DEVICES="$CPU_DEVICES"
    fi
    exec "${ENTRY[@]}" "$@"
  ) > "$LOG_DIR/process_$i.log" 2>&1 &
  pids+=($!)
done
echo "launch/local.sh: $N processes on localhost:$PORT, logs in $LOG_DIR/process_*.log" >&2

# Wait for all; the first failure stops the rest. (Polling, not `wait -n`: bash 4 has no `wait -n PID`.)
declare -A index_of
for ((i = 0; i < N; i++)); do
  index_of[${pids[$i]}]=$i
done
running=("${pids[@]}")
while ((${#running[@]})); do
  still=()
  for pid in "${running[@]}"; do
    if kill -0 "$pid" 2> /dev/null; then
      still+=("$pid")
      continue
    fi
    code=0
    wait "$pid" || code=$?
    if [[ "$code" != 0 ]]; then
      i="${index_of[$pid]}"
      echo "launch/local.sh: process $i exited with status $code ($LOG_DIR/process_$i.log);" \
        "stopping the others" >&2
      stop_all
      wait 2> /dev/null || true
      exit "$code"
    fi
  done
  running=("${still[@]+"${still[@]}"}")
  if ((${#running[@]})); then
    sleep 0.5
  fi
done
echo "launch/local.sh: all $N processes finished" >&2
