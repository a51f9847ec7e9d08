#!/usr/bin/env bash
# One process of launch/slurm_gpu.sbatch (srun runs this once per task): the HYDRA0_* variables of
# hydra0_jax.distributed.initialize_distributed from SLURM's, then the train CLI with the job's arguments.
#
# PROCS_PER=gpu: this process drives one GPU (HYDRA0_LOCAL_DEVICE_IDS=SLURM_LOCALID, or 0 when SLURM
# already restricted CUDA_VISIBLE_DEVICES to one GPU); PROCS_PER=host: all GPUS_PER_NODE GPUs of the node.
# HYDRA0_ENTRY replaces the command (default "python -m hydra0_jax.train").
set -euo pipefail

: "${SLURM_PROCID:?run this through srun in launch/slurm_gpu.sbatch (SLURM_PROCID is not set)}"
: "${SLURM_NTASKS:?run this through srun in launch/slurm_gpu.sbatch (SLURM_NTASKS is not set)}"
: "${SLURM_LOCALID:?run this through srun in launch/slurm_gpu.sbatch (SLURM_LOCALID is not set)}"
: "${HYDRA0_COORDINATOR:?set HYDRA0_COORDINATOR to host:port of the first node (slurm_gpu.sbatch does)}"
PROCS_PER="${PROCS_PER:-gpu}"

case "$PROCS_PER" in
  gpu)
    if [[ "${CUDA_VISIBLE_DEVICES:-}" =~ ^[^,]+$ ]]; then
      ids=0
    else
      ids="$SLURM_LOCALID"
    fi ;;
  host)
    : "${GPUS_PER_NODE:?set GPUS_PER_NODE to the GPUs of a node (SLURM_GPUS_ON_NODE is not set)}"
    ids="$(seq -s, 0 $((GPUS_PER_NODE - 1)))" ;;
  *)
    echo "slurm_run.sh: PROCS_PER: expected gpu or host, got '$PROCS_PER'" >&2
    exit 2 ;;
esac

export HYDRA0_DISTRIBUTED=explicit HYDRA0_NUM_PROCESSES="$SLURM_NTASKS" HYDRA0_PROCESS_ID="$SLURM_PROCID"
export HYDRA0_LOCAL_DEVICE_IDS="$ids"
read -r -a ENTRY <<< "${HYDRA0_ENTRY:-python -m hydra0_jax.train}"
exec "${ENTRY[@]}" "$@"
