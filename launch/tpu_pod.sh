#!/usr/bin/env bash
# The training job on every worker of a Cloud TPU VM slice at once (one process per host).
#
#   TPU_NAME=my-v5p-64 TPU_ZONE=us-east5-a TPU_PROJECT=my-project \
#     launch/tpu_pod.sh --config configs/NAME.py [--config.key=value ...]
#
# Runs `python -m hydra0_jax.train ARGS` in REMOTE_DIR on all workers through
# `gcloud compute tpus tpu-vm ssh --worker=all`, with HYDRA0_DISTRIBUTED=tpu: jax finds the
# coordinator, the process count and this worker's index from the TPU metadata. The checkout and its
# environment must already be on every worker (see launch/README.md).
#
# Variables: TPU_NAME, TPU_ZONE, TPU_PROJECT (required); REMOTE_DIR (checkout on the workers, relative
# to the home directory, default hydra0_jax); REMOTE_SETUP (shell run first there, e.g.
# ". .venv/bin/activate"); DRY_RUN=1 prints the gcloud command instead of running it.
set -euo pipefail

: "${TPU_NAME:?set TPU_NAME to the TPU VM (slice) name}"
: "${TPU_ZONE:?set TPU_ZONE to the zone of the TPU, e.g. us-central2-b}"
: "${TPU_PROJECT:?set TPU_PROJECT to the Google Cloud project of the TPU}"
REMOTE_DIR="${REMOTE_DIR:-hydra0_jax}"
REMOTE_SETUP="${REMOTE_SETUP:-}"

remote="cd $(printf '%q' "$REMOTE_DIR") && ${REMOTE_SETUP:+$REMOTE_SETUP && }HYDRA0_DISTRIBUTED=tpu"
remote+=" python -m hydra0_jax.train"
if (($#)); then
  remote+=" $(printf '%q ' "$@")"
fi
cmd=(gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone="$TPU_ZONE" --project="$TPU_PROJECT" --worker=all
     --command="$remote")
if [[ "${DRY_RUN:-0}" == 1 ]]; then
  printf '%q ' "${cmd[@]}"
  echo
  exit 0
fi
exec "${cmd[@]}"
