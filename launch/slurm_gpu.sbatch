#!/usr/bin/env bash
#SBATCH --job-name=hydra0-train
#SBATCH --nodes=2
#SBATCH --gpus-per-node=8
#SBATCH --ntasks-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
# The training job on a SLURM GPU cluster: one process per GPU (default) or one per node.
#
#   sbatch launch/slurm_gpu.sbatch --config configs/NAME.py [--config.key=value ...]
#   sbatch --nodes=4 --ntasks-per-node=1 --export=ALL,PROCS_PER=host launch/slurm_gpu.sbatch --config ...
#
# The coordinator is the first node of SLURM_JOB_NODELIST (scontrol show hostnames); srun starts
# launch/slurm_run.sh once per task, which sets the HYDRA0_* variables of
# hydra0_jax.distributed.initialize_distributed and runs the train CLI. See launch/README.md.
#
# Variables: PROCS_PER (gpu | host, default gpu), PORT (coordinator port, default from the job id),
# REPO (the checkout, default the submit directory), GPUS_PER_NODE (default SLURM_GPUS_ON_NODE).
set -euo pipefail

: "${SLURM_JOB_ID:?submit this with sbatch (SLURM_JOB_ID is not set)}"
: "${SLURM_JOB_NODELIST:?submit this with sbatch (SLURM_JOB_NODELIST is not set)}"
REPO="${REPO:-${SLURM_SUBMIT_DIR:?set REPO to the hydra0_jax checkout (SLURM_SUBMIT_DIR is not set)}}"
PROCS_PER="${PROCS_PER:-gpu}"
PORT="${PORT:-$((20000 + SLURM_JOB_ID % 20000))}"
GPUS_PER_NODE="${GPUS_PER_NODE:-${SLURM_GPUS_ON_NODE:-}}"

tasks_per_node="${SLURM_NTASKS_PER_NODE:-}"
case "$PROCS_PER" in
  gpu)
    if [[ -n "$tasks_per_node" && -n "$GPUS_PER_NODE" && "$tasks_per_node" != "$GPUS_PER_NODE" ]]; then
      echo "slurm_gpu.sbatch: PROCS_PER=gpu: expected --ntasks-per-node = GPUs per node ($GPUS_PER_NODE)," \
        "got $tasks_per_node" >&2
      exit 2
    fi ;;
  host)
    if [[ -n "$tasks_per_node" && "$tasks_per_node" != 1 ]]; then
      echo "slurm_gpu.sbatch: PROCS_PER=host: expected --ntasks-per-node=1, got $tasks_per_node" >&2
      exit 2
    fi ;;
  *)
    echo "slurm_gpu.sbatch: PROCS_PER: expected gpu or host, got '$PROCS_PER'" >&2
    exit 2 ;;
esac

# Not `| head -n 1`: under pipefail, scontrol's SIGPIPE after the first line would fail the job.
hosts="$(scontrol show hostnames "$SLURM_JOB_NODELIST")"
coordinator_host="${hosts%%$'\n'*}"
: "${coordinator_host:?scontrol returned no host for SLURM_JOB_NODELIST=$SLURM_JOB_NODELIST}"
export HYDRA0_COORDINATOR="$coordinator_host:$PORT" PROCS_PER GPUS_PER_NODE
cd "$REPO"
echo "slurm_gpu.sbatch: job $SLURM_JOB_ID, ${SLURM_NTASKS:-?} processes (one per $PROCS_PER)," \
  "coordinator $HYDRA0_COORDINATOR" >&2
# --kill-on-bad-exit: one failed process ends the step instead of leaving the others blocked.
srun --kill-on-bad-exit=1 bash launch/slurm_run.sh "$@"
